"""theta_p -> rib layout, watertight trimesh solid (mass, inertia, STL) and the conforming shell mesh.

The builders of the layout families (stage_sim.layouts): `build_shell_mesh` and `build_solid` ask the
design's layout for its own. Stage frame (docs/architecture.md): origin at the centre of the base's
bottom face, z up; ribs on top of the base, magnet arrays bonded under the four corners (z in [-t_m, 0]).

Cross + frame + diagonals (layouts.CrossDiagonalLayout): the shell mesh conforms to every rib line and
to both diagonals with quadrilaterals only:
a tensor grid with the same symmetric coordinates in x and y has the diagonals through its nodes; each
grid cell is split 2 x 2, except the cells a diagonal crosses, which are split along that diagonal into
two triangles of three quadrilaterals each (edge midpoints and centroid). Ribs are vertical shell strips
extruded from base-mesh edges. theta_p only moves node heights and changes shell thicknesses, so the
mesh topology (and the FE matrix pattern) is the same for every design: frequencies are smooth in theta_p.

Orthogonal rib grid (layouts.OrthogonalGridLayout): a tensor grid of rectangles through every rib line,
magnet edge and the frame in x and y separately, the ribs extruded from it the same way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .instruments import footprints

BASE, MAGNET, RIB, DIAGONAL = 0, 1, 2, 3
SOLID_MIN_HEIGHT = 1e-6  # m: thinner diagonal ribs are left out of the boolean solid (not a volume; < 3 mg)
PART_NAMES = {BASE: "base", MAGNET: "base+magnet", RIB: "rib", DIAGONAL: "diagonal"}
# viewer colour (RGB in 0..1) of each part tag; a layout family uses the tags it lists in its PARTS
PART_COLOURS = {BASE: (0.72, 0.74, 0.78), MAGNET: (0.78, 0.16, 0.12), RIB: (0.22, 0.42, 0.78),
                DIAGONAL: (0.96, 0.56, 0.05)}


@dataclass(frozen=True)
class ShellMesh:
    nodes: np.ndarray  # (N, 3) shell reference-surface points (m)
    quads: np.ndarray  # (E, 4) node indices, counter-clockwise seen from the element normal
    part: np.ndarray  # (E,) BASE / MAGNET / RIB / DIAGONAL
    base_nodes: np.ndarray  # (N,) bool: node lies on the base mid-surface
    rib: np.ndarray  # (E,) rib of each element: its index in layout.rib_segments(geometry); -1 off the ribs
    rib_lengths: dict = field(default_factory=dict)  # total centre-line length per rib part (m)
    crossings: dict = field(default_factory=dict)  # footprint overlap areas at rib junctions (m^2)

    @property
    def base_quads(self):
        return np.flatnonzero(self.part <= MAGNET)


@dataclass(frozen=True)
class Stage:
    design: object
    solid: object  # trimesh.Trimesh, aluminium structure and magnets united (STL export)
    structure_mass: float  # kg, from the solid's exact volume
    magnet_mass: float
    center_of_mass: np.ndarray  # (3,) m
    inertia: np.ndarray  # (3, 3) kg m^2 about the centre of mass
    shell_mesh: ShellMesh

    @property
    def mass(self):
        return self.structure_mass + self.magnet_mass


def split_lines(positions, h):
    """Sorted coordinates (m) through every given position, each interval split evenly into pieces <= h."""
    pos = sorted(positions)
    lines = [pos[0]]
    for a, b in zip(pos[:-1], pos[1:]):
        if b - a < 1e-9:
            continue
        n = max(1, math.ceil((b - a) / h - 1e-9))
        lines.extend(a + (b - a) * np.arange(1, n + 1) / n)
    return np.array(lines)


def grading_lines(lines, edge):
    """Extra coordinates a quarter of the neighbouring interval either side of `edge` (one of `lines`)."""
    k = np.argmin(np.abs(lines - edge))
    return [edge + 0.25 * (lines[k + side] - edge) for side in (-1, 1) if 0 <= k + side < len(lines)]


def refine(c):
    """Coordinates c with every interval's midpoint inserted (the 2 x 2 split of each coarse cell)."""
    f = np.empty(2 * len(c) - 1)
    f[0::2], f[1::2] = c, 0.5 * (c[:-1] + c[1:])
    return f


def grid_lines(design):
    """Coarse grid coordinates (same in x and y, symmetric): every rib line, magnet edge and the frame.

    Intervals are split evenly to at most 2 x element_size; one extra line on each side of the magnet
    arrays' inner edges, a quarter coarse cell away, grades the mesh where the thin base meets the
    stiff bonded block (a re-entrant corner of the stiffness: the twist frequency converges at
    rate ~0.8 in h without it and ~1.5 with it, tests/test_fem.py).
    """
    half = design.layout.size / 2
    fp = np.abs(footprints(design))  # edges of every magnet footprint, folded into the first quadrant
    edge = float(fp.min())  # the arrays' edge nearest the centre: where the thin base meets a block
    required = {0.0, half, *(float(v) for v in fp.ravel())}
    required.update(design.layout.rib_lines)
    lines = split_lines([r for r in required if 0.0 <= r <= half], 2.0 * design.mesh.element_size)
    lines = np.sort(np.concatenate([lines, grading_lines(lines, edge)]))
    return np.concatenate([-lines[:0:-1], lines])


def rib_levels(geometry, diagonal_layers, upper_layers):
    """Heights (m) of the rib node levels above z = 0, level 0 being the base mid-surface.

    The first `diagonal_layers` levels end at the diagonal-rib top, shared by all ribs so that diagonal
    and orthogonal ribs share nodes where they cross; the rest reach the orthogonal-rib top.
    """
    t = geometry.base_thickness
    z0, zd, zt = t / 2, t + geometry.diagonal_height, t + geometry.rib_height
    lower = z0 + (zd - z0) * np.arange(0, diagonal_layers + 1) / diagonal_layers
    upper = zd + (zt - zd) * np.arange(1, upper_layers + 1) / upper_layers
    return np.concatenate([lower, upper])


def build_shell_mesh(design):
    """The design's shell mesh, from its layout family (public API)."""
    return design.layout.shell_mesh(design)


def build_solid(design):
    """The design's (aluminium structure, magnet arrays) solids, from its layout family (public API)."""
    return design.layout.solid(design)


def magnet_parts(design, base_xy, quads):
    """(E,) part tag of base quads: MAGNET where the quad's centroid lies on a magnet footprint, else BASE."""
    cxy = base_xy[quads].mean(1)
    in_magnet = np.zeros(len(quads), bool)
    for lo, hi in footprints(design):
        in_magnet |= np.all((cxy > lo) & (cxy < hi), axis=1)
    return np.where(in_magnet, MAGNET, BASE)


def extruded_shell(design, base_xy, base_quads, levels, rib_lines, rib_lengths, crossings):
    """ShellMesh of a base mesh and its ribs: each rib line (a sequence of base-node indices) is extruded
    into vertical shell strips through the node heights `levels` (m, levels[0] = base mid-surface).

    rib_lines: [(lines, top level, part tag, rib ids)], rib ids[i] the index of lines[i] in the layout's
    rib_segments (-1: not one of them); rib nodes of one base node and level are shared by every
    rib through it (crossing ribs are connected). rib_lengths / crossings: the mass corrections
    (fem.assembly.part_sections)."""
    n_base = len(base_xy)
    column = {}  # (base node, level) -> node id
    extra_nodes = []

    def col(b, lev):
        if lev == 0:
            return b
        key = (b, lev)
        if key not in column:
            column[key] = n_base + len(extra_nodes)
            extra_nodes.append((b, lev))
        return column[key]

    rib_quads, rib_part, rib_id = [], [], []
    for lines, top, part, ids in rib_lines:
        for line, rib in zip(lines, ids):
            for a, b in zip(line[:-1], line[1:]):
                for lev in range(top):
                    rib_quads.append((col(a, lev), col(b, lev), col(b, lev + 1), col(a, lev + 1)))
                    rib_part.append(part)
                    rib_id.append(rib)
    extra = np.array(extra_nodes, dtype=np.int64).reshape(-1, 2)
    nodes = np.zeros((n_base + len(extra), 3))
    nodes[:n_base, :2] = base_xy
    nodes[:n_base, 2] = levels[0]
    nodes[n_base:, :2] = base_xy[extra[:, 0]]
    nodes[n_base:, 2] = levels[extra[:, 1]]
    base_nodes = np.zeros(len(nodes), bool)
    base_nodes[:n_base] = True
    base_quads = np.asarray(base_quads, dtype=np.int64)
    rib_quads = np.array(rib_quads, dtype=np.int64).reshape(-1, 4)
    return ShellMesh(nodes=nodes, quads=np.concatenate([base_quads, rib_quads]),
                     part=np.concatenate([magnet_parts(design, base_xy, base_quads),
                                          np.array(rib_part, dtype=np.int64)]),
                     base_nodes=base_nodes, rib=np.concatenate([np.full(len(base_quads), -1, np.int64),
                                                                np.array(rib_id, dtype=np.int64)]),
                     rib_lengths=rib_lengths, crossings=crossings)


def cross_diagonal_mesh(design):
    """Conforming quadrilateral shell mesh of base, ribs and diagonals (see module docstring)."""
    g, m = design.geometry, design.mesh
    half = design.layout.size / 2
    c = grid_lines(design)
    n = len(c) - 1
    f = refine(c)
    nf = len(f)
    fid = np.arange(nf * nf).reshape(nf, nf)  # fid[i, j] -> node at (f[i], f[j])
    xy = [np.stack(np.meshgrid(f, f, indexing="ij"), -1).reshape(-1, 2)]
    n_nodes = nf * nf
    quads = []

    def centroid_node(a, b, cc):
        nonlocal n_nodes
        pts = np.array([xy[0][a], xy[0][b], xy[0][cc]])
        xy.append(pts.mean(0)[None])
        n_nodes += 1
        return n_nodes - 1

    for i in range(n):
        for j in range(n):
            I, J = 2 * i, 2 * j
            n00, n10, n11, n01 = fid[I, J], fid[I + 2, J], fid[I + 2, J + 2], fid[I, J + 2]
            mid = {(0, 1): fid[I + 1, J], (1, 2): fid[I + 2, J + 1], (2, 3): fid[I + 1, J + 2],
                   (3, 0): fid[I, J + 1]}
            center = fid[I + 1, J + 1]
            corners = [n00, n10, n11, n01]
            if i == j:  # diagonal y = x runs n00 -> n11
                tris = [(n00, n10, n11), (n11, n01, n00)]
            elif i == n - 1 - j:  # diagonal y = -x runs n10 -> n01
                tris = [(n10, n11, n01), (n01, n00, n10)]
            else:
                quads.extend([(n00, mid[(0, 1)], center, mid[(3, 0)]),
                              (mid[(0, 1)], n10, mid[(1, 2)], center),
                              (center, mid[(1, 2)], n11, mid[(2, 3)]),
                              (mid[(3, 0)], center, mid[(2, 3)], n01)])
                continue
            edge_mid = {}
            for k in range(4):
                a, b = corners[k], corners[(k + 1) % 4]
                edge_mid[(a, b)] = edge_mid[(b, a)] = mid[(k, (k + 1) % 4) if k < 3 else (3, 0)]
            for a, b, cc in tris:  # hypotenuse cc -> a passes through the cell centre
                gnode = centroid_node(a, b, cc)
                mab, mbc = edge_mid[(a, b)], edge_mid[(b, cc)]
                quads.extend([(a, mab, gnode, center), (mab, b, mbc, gnode), (gnode, mbc, cc, center)])
    base_xy = np.concatenate(xy)

    # Rib lines as sequences of fine-grid base nodes.
    rib_pos = sorted({half, *design.layout.rib_lines} | {-half, *(-r for r in design.layout.rib_lines)})
    line_index = {round(v, 12): k for k, v in enumerate(f)}
    # ids in the order of layouts.CrossDiagonalLayout.rib_segments: along y at each x, along x at each y,
    # then the two diagonals (y = x, y = -x) if they are there
    n_ortho = len(rib_pos)  # lines per direction
    ortho_lines, ortho_ids = [], []
    for i, p in enumerate(rib_pos):
        k = line_index[round(p, 12)]
        ortho_lines += [fid[:, k], fid[k, :]]  # along x at y = p, along y at x = p
        ortho_ids += [n_ortho + i, i]
    diag_lines = [fid[np.arange(nf), np.arange(nf)], fid[np.arange(nf), np.arange(nf)[::-1]]]
    diag_ids = [2 * n_ortho, 2 * n_ortho + 1] if g.diagonal_height > 0 else [-1, -1]
    levels = rib_levels(g, m.diagonal_layers, m.upper_layers)
    size = design.layout.size
    rib_lengths = {RIB: 2 * n_ortho * size, DIAGONAL: 2 * math.sqrt(2) * size}
    return extruded_shell(design, base_xy, quads, levels,
                          [(ortho_lines, len(levels) - 1, RIB, ortho_ids),
                           (diag_lines, m.diagonal_layers, DIAGONAL, diag_ids)],
                          rib_lengths, _crossing_areas(design, rib_pos))


def grid_axis(positions, half, element_size, edges):
    """Fine mesh coordinates (m) along one axis of the rib grid: through the frame (+-half), every
    position, graded a quarter coarse cell either side of every magnet edge in `edges` (as grid_lines),
    coarse cells <= 2 x element_size, each split in two."""
    c = split_lines([-half, half, *positions, *edges], 2.0 * element_size)
    grading = [v for e in edges for v in grading_lines(c, e)]
    return refine(np.unique(np.concatenate([c, grading])))


def orthogonal_grid_mesh(design):
    """Shell mesh of the orthogonal rib grid (layouts.OrthogonalGridLayout): a tensor grid of rectangles
    (x and y coordinates from grid_axis) and the ribs along y at x = -half, rib_x..., +half and along x
    at y = -half, rib_y..., +half, each with diagonal_layers + upper_layers evenly spaced layers from the
    base mid-surface to the rib top (the family has no diagonal-rib level)."""
    lay, g, m = design.layout, design.geometry, design.mesh
    half = lay.size / 2
    fp = footprints(design)
    axes = []
    for k, ribs in enumerate((lay.rib_x, lay.rib_y)):
        edges = sorted({float(v) for v in fp[:, :, k].ravel() if abs(v) < half - 1e-9})
        axes.append(grid_axis(ribs, half, m.element_size, edges))
    fx, fy = axes
    fid = np.arange(len(fx) * len(fy)).reshape(len(fx), len(fy))  # fid[i, j] -> node at (fx[i], fy[j])
    base_xy = np.stack(np.meshgrid(fx, fy, indexing="ij"), -1).reshape(-1, 2)
    quads = np.column_stack([fid[:-1, :-1].ravel(), fid[1:, :-1].ravel(), fid[1:, 1:].ravel(),
                             fid[:-1, 1:].ravel()])  # counter-clockwise seen from +z
    ix = {round(v, 12): i for i, v in enumerate(fx)}
    iy = {round(v, 12): j for j, v in enumerate(fy)}
    xs, ys = (-half, *lay.rib_x, half), (-half, *lay.rib_y, half)
    lines = [fid[ix[round(p, 12)], :] for p in xs] + [fid[:, iy[round(p, 12)]] for p in ys]
    n_layers = m.diagonal_layers + m.upper_layers
    t = g.base_thickness
    levels = t / 2 + (t / 2 + g.rib_height) * np.arange(n_layers + 1) / n_layers
    # every rib line spans the stage; each x-line crosses each y-line in a w x w square counted twice
    return extruded_shell(design, base_xy, quads, levels, [(lines, n_layers, RIB, range(len(lines)))],
                          {RIB: (len(xs) + len(ys)) * lay.size}, {RIB: len(xs) * len(ys) * g.rib_width**2})


def _crossing_areas(design, rib_pos):
    """Footprint overlap areas (m^2) that the rib shells count twice, by the part that owns them.

    Orthogonal ribs cross each other (and end on the frame) in squares w x w; a diagonal of width w_d
    crosses an orthogonal rib at 45 degrees in a rhombus of area sqrt(2) w w_d, the two diagonals
    cross at the centre in w_d^2, and each diagonal end is cut by the stage corner (w_d^2 / 2 lost).
    Inclusion-exclusion to the triple overlaps; the quadruple overlap at the centre (when a rib line
    passes through it) is ignored: O(w^2 w_d), well inside the 0.5 % mass check of the tests.
    """
    g = design.geometry
    w, wd = g.rib_width, g.diagonal_width
    n_lines = len(rib_pos)
    ortho = n_lines * n_lines * w * w
    # Each diagonal passes through the n_lines points (p, p) where an x-line and a y-line cross:
    # pairs (diagonal, x-line) and (diagonal, y-line) overlap in rhombi, and the triple overlap (the
    # part of the w x w square inside the diagonal strip) is added back once.
    d = wd / math.sqrt(2)
    triple = w * w - max(w - d, 0.0) ** 2
    diag = 2 * n_lines * (2 * math.sqrt(2) * w * wd - triple)
    diag += wd * wd  # the two diagonals cross at the centre
    diag += 4 * wd * wd / 4  # each of the four diagonal ends is cut by a stage corner
    return {RIB: ortho, DIAGONAL: diag}


# ----------------------------------------------------------------------------------------------
# solid model
# ----------------------------------------------------------------------------------------------
def _box(lo, hi):
    import trimesh

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2))


def rib_boxes(half, t, top, w, xs, ys):
    """Boxes of the ribs along y at x in xs and along x at y in ys (width w, from z = t to top), and of
    the frame ribs, flush with the stage edges."""
    boxes = [_box([p - w / 2, -half, t], [p + w / 2, half, top]) for p in xs]
    boxes += [_box([-half, p - w / 2, t], [half, p + w / 2, top]) for p in ys]
    for s in (-1, 1):
        edge = sorted((s * half, s * (half - w)))
        boxes.append(_box([-half, edge[0], t], [half, edge[1], top]))
        boxes.append(_box([edge[0], -half, t], [edge[1], half, top]))
    return boxes


def magnet_solid(design):
    """The bonded magnet arrays under the base (z in [-t_m, 0]) as one trimesh."""
    import trimesh

    tm = design.magnets.thickness
    return trimesh.util.concatenate([_box([lo[0], lo[1], -tm], [hi[0], hi[1], 0.0]) for lo, hi in footprints(design)])


def cross_diagonal_solid(design):
    """Watertight solids (trimesh, manifold3d booleans): (aluminium structure, magnet arrays)."""
    import trimesh

    g = design.geometry
    half, t = design.layout.size / 2, g.base_thickness
    lines = sorted({*design.layout.rib_lines, *(-r for r in design.layout.rib_lines)})
    parts = [_box([-half, -half, 0.0], [half, half, t]),
             *rib_boxes(half, t, t + g.rib_height, g.rib_width, lines, lines)]
    if g.diagonal_height > SOLID_MIN_HEIGHT:
        clip = _box([-half, -half, t - 1e-3], [half, half, t + g.diagonal_height])
        length = design.layout.size * math.sqrt(2) + 2 * g.diagonal_width
        for angle in (math.pi / 4, -math.pi / 4):
            bar = trimesh.creation.box(extents=[length, g.diagonal_width, g.diagonal_height])
            bar.apply_transform(trimesh.transformations.rotation_matrix(angle, [0, 0, 1]))
            bar.apply_translation([0, 0, t + g.diagonal_height / 2])
            parts.append(trimesh.boolean.intersection([bar, clip], engine="manifold"))
    return trimesh.boolean.union(parts, engine="manifold"), magnet_solid(design)


def orthogonal_grid_solid(design):
    """Watertight solids of the orthogonal rib grid: (aluminium structure, magnet arrays)."""
    import trimesh

    lay, g = design.layout, design.geometry
    half, t = lay.size / 2, g.base_thickness
    parts = [_box([-half, -half, 0.0], [half, half, t]),
             *rib_boxes(half, t, t + g.rib_height, g.rib_width, lay.rib_x, lay.rib_y)]
    return trimesh.boolean.union(parts, engine="manifold"), magnet_solid(design)


def build_stage(design):
    """Solid model and shell mesh of a design, from its layout family (public API)."""
    import trimesh

    structure, magnets = build_solid(design)
    rho_s, rho_m = design.stage_material.density, design.magnet_material.density
    m_s, m_m = structure.volume * rho_s, magnets.volume * rho_m
    com = (structure.center_mass * m_s + magnets.center_mass * m_m) / (m_s + m_m)
    inertia = np.zeros((3, 3))
    for body, mass in ((structure, m_s), (magnets, m_m)):
        d = body.center_mass - com  # parallel-axis theorem
        inertia += body.moment_inertia * mass / body.volume + mass * (d @ d * np.eye(3) - np.outer(d, d))
    solid = trimesh.boolean.union([structure, magnets], engine="manifold")
    return Stage(design=design, solid=solid, structure_mass=m_s, magnet_mass=m_m, center_of_mass=com,
                 inertia=inertia, shell_mesh=build_shell_mesh(design))
