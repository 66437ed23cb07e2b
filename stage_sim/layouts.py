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
from .schema import param, register_kind

MIN_RIB_WIDTH = 1.0e-3  # m, waterjet manufacturability (paper sec. 3A)
MIN_BASE_THICKNESS = 0.635e-3  # m, paper sec. 3A
DIAGONAL_HEIGHT_MARGIN = 1.0e-3  # m, diagonal ribs stay this much below the orthogonal ribs (shared nodes)


class Layout:
    """Base of the layout families (polymorphic in the schema by the `family` key)."""

    KINDS: ClassVar[dict] = {}
    KIND_KEY: ClassVar[str] = "family"
    family: ClassVar[str]
    Geometry: ClassVar[type]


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

    def shell_mesh(self, design):
        from .geometry import build_shell_mesh

        return build_shell_mesh(design)

    def solid(self, design):
        from .geometry import build_solid

        return build_solid(design)
