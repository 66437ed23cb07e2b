"""Rib-layout families: the seam between a design file and its structure.

A family is a schema dataclass registered with `@layout_family("name")` and selected by the design
file's `[layout] family`. It carries the fixed layout (stage size, rib positions), names its geometry
class (`Geometry`: the optimized parameters theta_p with their hard limits), checks a geometry
against the layout, and builds the shell mesh and the boolean solid. The FE model, the optimizers, the
plant and the viewer use only this interface (docs/architecture.md, "Add a layout family").
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from .errors import ModelError
from .geometry import (BASE, DIAGONAL, MAGNET, RIB, cross_diagonal_mesh, cross_diagonal_solid, orthogonal_grid_mesh,
                       orthogonal_grid_solid)
from .schema import param, register_kind

MIN_RIB_WIDTH = 1.0e-3  # m, waterjet manufacturability (paper sec. 3A)
MIN_BASE_THICKNESS = 0.635e-3  # m, paper sec. 3A
DIAGONAL_HEIGHT_MARGIN = 1.0e-3  # m, diagonal ribs stay this much below the orthogonal ribs (shared nodes)
# The rib grid's base may be thicker than the cross-diagonal family's 6 mm: without diagonal ribs a plate
# this side of 20 mm (1/15 of the 300 mm stage, still a Reissner-Mindlin plate) is what stiffens the
# twist, so that a grid baseline can meet a 250 Hz bound at all (README "Layout families").
GRID_MAX_BASE_THICKNESS = 20.0e-3  # m


class Layout:
    """Base of the layout families (polymorphic in the schema by the `family` key)."""

    KINDS: ClassVar[dict] = {}
    KIND_KEY: ClassVar[str] = "family"
    family: ClassVar[str]
    Geometry: ClassVar[type]
    PARTS: ClassVar[tuple[int, ...]]  # part tags of its shell mesh (geometry.BASE, MAGNET, RIB, ...)


def layout_family(name: str):
    """Class decorator registering a layout family under `name`."""
    return register_kind(Layout, name)


class Parameters:
    """Mixin of the theta_p dataclasses: names, vectors and the declared hard limits."""

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def limits(cls) -> dict[str, tuple[float, float]]:
        """{name: (lower, upper)} hard limits of every parameter (m), from the declarations."""
        return {f.name: (f.metadata["spec"].lo, f.metadata["spec"].hi) for f in fields(cls)}

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in self.names()])

    @classmethod
    def from_vector(cls, v):
        return cls(*[float(x) for x in v])


@dataclass(frozen=True)
class CrossDiagonalGeometry(Parameters):
    """theta_p of the cross + frame + diagonals family (README "Geometry family")."""

    # parameter -> (the parameter bounding it from above, margin): diagonal_height <= rib_height - 1 mm
    DEPENDENT: ClassVar[dict] = {"diagonal_height": ("rib_height", DIAGONAL_HEIGHT_MARGIN)}

    base_thickness: float = param("base plate thickness", "m", MIN_BASE_THICKNESS, 6.0e-3)
    rib_height: float = param("height of the orthogonal and frame ribs above the base", "m", 3.0e-3, 60.0e-3)
    rib_width: float = param("width of the orthogonal and frame ribs", "m", MIN_RIB_WIDTH, 8.0e-3)
    diagonal_height: float = param("height of the corner-to-corner ribs above the base; 0 removes them", "m",
                                   0.0, 60.0e-3 - DIAGONAL_HEIGHT_MARGIN)
    diagonal_width: float = param("width of the diagonal ribs", "m", MIN_RIB_WIDTH, 8.0e-3)


@layout_family("cross_diagonal")
@dataclass(frozen=True)
class CrossDiagonalLayout(Layout):
    """Orthogonal ribs at +-rib_lines in x and y, a frame rib along the edges, two diagonal ribs."""

    Geometry: ClassVar[type] = CrossDiagonalGeometry
    PARTS: ClassVar[tuple[int, ...]] = (BASE, MAGNET, RIB, DIAGONAL)
    size: float = param("side length of the square stage", "m", 0.0, 2.0, lo_open=True)
    rib_lines: tuple[float, ...] = param("interior rib positions |x| = |y| (mirrored); frame ribs at the edges",
                                         "m", 0.0, 1.0)

    def check(self, file, key):
        for i, r in enumerate(self.rib_lines):
            if r >= self.size / 2:
                raise ModelError(file, f"{key}.rib_lines[{i}]", r, f"must lie inside the stage: < {self.size / 2:g} m")
        if len(set(self.rib_lines)) != len(self.rib_lines):
            raise ModelError(file, f"{key}.rib_lines", list(self.rib_lines), "positions must be distinct")

    def check_geometry(self, g: CrossDiagonalGeometry, file) -> None:
        """Cross-parameter rules: diagonals below the ribs, every rib fits between centre and frame."""
        if g.diagonal_height > 0 and g.diagonal_height > g.rib_height - DIAGONAL_HEIGHT_MARGIN:
            raise ModelError(file, "geometry.diagonal_height", g.diagonal_height,
                             f"must be <= rib_height - {DIAGONAL_HEIGHT_MARGIN:g} m "
                             f"= {g.rib_height - DIAGONAL_HEIGHT_MARGIN:g} m")
        half, w = self.size / 2, g.rib_width
        for i, r in enumerate(sorted(self.rib_lines)):
            if r + w / 2 > half - w / 2 or 0 < r < w:
                raise ModelError(file, f"layout.rib_lines[{i}]", r,
                                 f"rib of width {w:g} m must fit between the centre and the frame: allowed [0] "
                                 f"or [{w:g}, {half - w:g}] m")

    def rib_segments(self, geometry):
        """[(start (x, y), end (x, y), part)] rib centre lines (m); the diagonals only if present."""
        half = self.size / 2
        lines = sorted({half, *self.rib_lines, *(-r for r in self.rib_lines), -half})
        out = _orthogonal_segments(half, lines, lines)
        if geometry.diagonal_height > 0:
            out += [((-half, -half), (half, half), DIAGONAL), ((-half, half), (half, -half), DIAGONAL)]
        return out

    def shell_mesh(self, design):
        return cross_diagonal_mesh(design)

    def solid(self, design):
        return cross_diagonal_solid(design)


def _orthogonal_segments(half, xs, ys):
    """Rib centre lines along y at every x in xs and along x at every y in ys (m), tagged RIB."""
    return ([((x, -half), (x, half), RIB) for x in xs] + [((-half, y), (half, y), RIB) for y in ys])


@dataclass(frozen=True)
class OrthogonalGridGeometry(Parameters):
    """theta_p of the orthogonal rib grid: base plate and one rib section for every rib and the frame."""

    base_thickness: float = param("base plate thickness", "m", MIN_BASE_THICKNESS, GRID_MAX_BASE_THICKNESS)
    rib_height: float = param("height of the ribs and the frame above the base", "m", 3.0e-3, 60.0e-3)
    rib_width: float = param("width of the ribs and the frame", "m", MIN_RIB_WIDTH, 8.0e-3)


@layout_family("orthogonal_grid")
@dataclass(frozen=True)
class OrthogonalGridLayout(Layout):
    """Ribs along y at x = rib_x, along x at y = rib_y (any positions, no diagonals), a frame rib along
    the edges. Ribs may cross the magnet footprints: they stand on the base, the arrays are bonded below."""

    Geometry: ClassVar[type] = OrthogonalGridGeometry
    PARTS: ClassVar[tuple[int, ...]] = (BASE, MAGNET, RIB)
    size: float = param("side length of the square stage", "m", 0.0, 2.0, lo_open=True)
    rib_x: tuple[float, ...] = param("x positions of the interior ribs running along y, increasing; frame ribs "
                                     "at the edges", "m", -1.0, 1.0)
    rib_y: tuple[float, ...] = param("y positions of the interior ribs running along x, increasing; frame ribs "
                                     "at the edges", "m", -1.0, 1.0)

    @property
    def rib_lines(self) -> tuple[float, ...]:
        """Interior rib positions |x| and |y| folded into the first quadrant, increasing (m)."""
        return tuple(sorted({abs(v) for v in (*self.rib_x, *self.rib_y)}))

    def check(self, file, key):
        half = self.size / 2
        for name in ("rib_x", "rib_y"):
            values = getattr(self, name)
            for i, v in enumerate(values):
                if not -half < v < half:
                    raise ModelError(file, f"{key}.{name}[{i}]", v,
                                     f"must lie inside the stage: ({-half:g}, {half:g}) m")
                if i and v <= values[i - 1]:
                    raise ModelError(file, f"{key}.{name}[{i}]", v,
                                     f"positions must increase strictly: > {name}[{i - 1}] = {values[i - 1]:g} m")

    def check_geometry(self, g: OrthogonalGridGeometry, file) -> None:
        """Every rib of width w clears the frame (its centre within half - 1.5 w of the stage centre) and
        its neighbours (centres at least w apart): no two ribs overlap (the mass corrections assume it)."""
        half, w = self.size / 2, g.rib_width
        for name in ("rib_x", "rib_y"):
            values = getattr(self, name)
            for i, v in enumerate(values):
                lo = max(-half + 1.5 * w, values[i - 1] + w if i else -np.inf)
                hi = min(half - 1.5 * w, values[i + 1] - w if i + 1 < len(values) else np.inf)
                if not lo - 1e-12 <= v <= hi + 1e-12:
                    raise ModelError(file, f"layout.{name}[{i}]", v,
                                     f"a rib of width {w:g} m must clear the frame and its neighbours: "
                                     f"allowed [{lo:g}, {hi:g}] m")

    def rib_segments(self, geometry):
        """[(start (x, y), end (x, y), part)] rib centre lines (m), the frame included."""
        half = self.size / 2
        return _orthogonal_segments(half, (-half, *self.rib_x, half), (-half, *self.rib_y, half))

    def shell_mesh(self, design):
        return orthogonal_grid_mesh(design)

    def solid(self, design):
        return orthogonal_grid_solid(design)
