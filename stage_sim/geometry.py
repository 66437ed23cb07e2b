"""theta_p -> rib layout, watertight trimesh solid (mass, inertia, STL) and the conforming shell mesh.

The cross + frame + diagonals layout family (layouts.CrossDiagonalLayout). Stage frame
(docs/architecture.md): origin at the centre of the base's bottom face, z up; ribs on top of the base,
magnet arrays bonded under the four corners (z in [-t_m, 0]).

The shell mesh conforms to every rib line and to both diagonals with quadrilaterals only:
a tensor grid with the same symmetric coordinates in x and y has the diagonals through its nodes; each
grid cell is split 2 x 2, except the cells a diagonal crosses, which are split along that diagonal into
two triangles of three quadrilaterals each (edge midpoints and centroid). Ribs are vertical shell strips
extruded from base-mesh edges. theta_p only moves node heights and changes shell thicknesses, so the
mesh topology (and the FE matrix pattern) is the same for every design: frequencies are smooth in theta_p.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .instruments import footprints

BASE, MAGNET, RIB, DIAGONAL = 0, 1, 2, 3
SOLID_MIN_HEIGHT = 1e-6  # m: thinner diagonal ribs are left out of the boolean solid (not a volume; < 3 mg)
PART_NAMES = {BASE: "base", MAGNET: "base+magnet", RIB: "rib", DIAGONAL: "diagonal"}


@dataclass(frozen=True)
class ShellMesh:
    nodes: np.ndarray  # (N, 3) shell reference-surface points (m)
    quads: np.ndarray  # (E, 4) node indices, counter-clockwise seen from the element normal
    part: np.ndarray  # (E,) BASE / MAGNET / RIB / DIAGONAL
    base_nodes: np.ndarray  # (N,) bool: node lies on the base mid-surface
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
    pos = sorted(r for r in required if 0.0 <= r <= half)
    coarse_h = 2.0 * design.mesh.element_size
    lines = [0.0]
    for a, b in zip(pos[:-1], pos[1:]):
        if b - a < 1e-9:
            continue
        n = max(1, math.ceil((b - a) / coarse_h - 1e-9))
        lines.extend(a + (b - a) * np.arange(1, n + 1) / n)
    lines = np.array(lines)
    grading = []
    for side in (-1, 1):
        k = np.argmin(np.abs(lines - edge))
        if 0 <= k + side < len(lines):
            step = lines[k + side] - edge
            grading.append(edge + 0.25 * step)
    lines = np.sort(np.concatenate([lines, grading]))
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
    """Conforming quadrilateral shell mesh of base, ribs and diagonals (see module docstring)."""
    g, m = design.geometry, design.mesh
    half = design.layout.size / 2
    c = grid_lines(design)
    n = len(c) - 1
    f = np.empty(2 * n + 1)
    f[0::2], f[1::2] = c, 0.5 * (c[:-1] + c[1:])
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
    n_base = len(base_xy)
    quads = np.array(quads, dtype=np.int64)
    cxy = base_xy[quads].mean(1)
    in_magnet = np.zeros(len(quads), bool)
    for lo, hi in footprints(design):
        in_magnet |= np.all((cxy > lo) & (cxy < hi), axis=1)
    parts = [np.where(in_magnet, MAGNET, BASE)]

    # Rib lines as sequences of fine-grid base nodes.
    rib_pos = sorted({half, *design.layout.rib_lines} | {-half, *(-r for r in design.layout.rib_lines)})
    line_index = {round(v, 12): k for k, v in enumerate(f)}
    ortho_lines = []
    for p in rib_pos:
        k = line_index[round(p, 12)]
        ortho_lines.append(fid[:, k])  # along x at y = p
        ortho_lines.append(fid[k, :])  # along y at x = p
    diag_lines = [fid[np.arange(nf), np.arange(nf)], fid[np.arange(nf), np.arange(nf)[::-1]]]

    levels = rib_levels(g, m.diagonal_layers, m.upper_layers)
    n_lower = m.diagonal_layers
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

    rib_quads, rib_part = [], []
    for lines, top, part in ((ortho_lines, len(levels) - 1, RIB), (diag_lines, n_lower, DIAGONAL)):
        for line in lines:
            for a, b in zip(line[:-1], line[1:]):
                for lev in range(top):
                    rib_quads.append((col(a, lev), col(b, lev), col(b, lev + 1), col(a, lev + 1)))
                    rib_part.append(part)
    extra = np.array(extra_nodes, dtype=np.int64).reshape(-1, 2)
    nodes = np.zeros((n_base + len(extra), 3))
    nodes[:n_base, :2] = base_xy
    nodes[:n_base, 2] = levels[0]
    nodes[n_base:, :2] = base_xy[extra[:, 0]]
    nodes[n_base:, 2] = levels[extra[:, 1]]
    base_nodes = np.zeros(len(nodes), bool)
    base_nodes[:n_base] = True

    size = design.layout.size
    n_ortho = len(rib_pos)  # lines per direction
    rib_lengths = {RIB: 2 * n_ortho * size, DIAGONAL: 2 * math.sqrt(2) * size}
    return ShellMesh(nodes=nodes, quads=np.concatenate([quads, np.array(rib_quads, dtype=np.int64)]),
                     part=np.concatenate(parts + [np.array(rib_part, dtype=np.int64)]),
                     base_nodes=base_nodes, rib_lengths=rib_lengths,
                     crossings=_crossing_areas(design, rib_pos))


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


def build_solid(design):
    """Watertight solids (trimesh, manifold3d booleans): (aluminium structure, magnet arrays)."""
    import trimesh

    g = design.geometry
    half, t = design.layout.size / 2, g.base_thickness
    parts = [_box([-half, -half, 0.0], [half, half, t])]
    top = t + g.rib_height
    w = g.rib_width
    for p in sorted({*design.layout.rib_lines, *(-r for r in design.layout.rib_lines)}):
        parts.append(_box([-half, p - w / 2, t], [half, p + w / 2, top]))
        parts.append(_box([p - w / 2, -half, t], [p + w / 2, half, top]))
    for s in (-1, 1):  # frame, flush with the stage edges
        parts.append(_box([-half, s * half - w / 2 - s * w / 2, t], [half, s * half + w / 2 - s * w / 2, top]))
        parts.append(_box([s * half - w / 2 - s * w / 2, -half, t], [s * half + w / 2 - s * w / 2, half, top]))
    if g.diagonal_height > SOLID_MIN_HEIGHT:
        clip = _box([-half, -half, t - 1e-3], [half, half, t + g.diagonal_height])
        length = design.layout.size * math.sqrt(2) + 2 * g.diagonal_width
        for angle in (math.pi / 4, -math.pi / 4):
            bar = trimesh.creation.box(extents=[length, g.diagonal_width, g.diagonal_height])
            bar.apply_transform(trimesh.transformations.rotation_matrix(angle, [0, 0, 1]))
            bar.apply_translation([0, 0, t + g.diagonal_height / 2])
            parts.append(trimesh.boolean.intersection([bar, clip], engine="manifold"))
    structure = trimesh.boolean.union(parts, engine="manifold")
    tm = design.magnets.thickness
    magnets = trimesh.util.concatenate([_box([lo[0], lo[1], -tm], [hi[0], hi[1], 0.0])
                                        for lo, hi in footprints(design)])
    return structure, magnets


def build_stage(design):
    """Solid model and shell mesh of a design, from its layout family (public API)."""
    import trimesh

    structure, magnets = design.layout.solid(design)
    rho_s, rho_m = design.stage_material.density, design.magnet_material.density
    m_s, m_m = structure.volume * rho_s, magnets.volume * rho_m
    com = (structure.center_mass * m_s + magnets.center_mass * m_m) / (m_s + m_m)
    inertia = np.zeros((3, 3))
    for body, mass in ((structure, m_s), (magnets, m_m)):
        d = body.center_mass - com  # parallel-axis theorem
        inertia += body.moment_inertia * mass / body.volume + mass * (d @ d * np.eye(3) - np.outer(d, d))
    solid = trimesh.boolean.union([structure, magnets], engine="manifold")
    return Stage(design=design, solid=solid, structure_mass=m_s, magnet_mass=m_m, center_of_mass=com,
                 inertia=inertia, shell_mesh=design.layout.shell_mesh(design))
