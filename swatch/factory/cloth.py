"""Cloth topology: the rows x cols vertex grid, its three spring families, pins, initial state.

Vertex `(r, c)` has flat index `r * cols + c`. Row 0 is the top edge (the one pins hold).
Spring families are grid stencils (offsets in (row, col)):

- structural: (0, 1), (1, 0), rest length h
- shear:      (1, 1), (1, -1), rest length h sqrt(2)
- bending:    (0, 2), (2, 0), rest length 2 h

The solver uses the stencils directly; `springs()` lists them explicitly for the numpy
reference, the learned spring law and the stretch checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # only for annotations: a Scene is what these functions read
    from swatch.factory.scene import Scene

#: (family, dr, dc, rest length in units of h)
STENCILS: tuple[tuple[int, int, int, float], ...] = (
    (0, 0, 1, 1.0),
    (0, 1, 0, 1.0),
    (1, 1, 1, math.sqrt(2.0)),
    (1, 1, -1, math.sqrt(2.0)),
    (2, 0, 2, 2.0),
    (2, 2, 0, 2.0),
)
FAMILIES = ("structural", "shear", "bending")


@dataclass(frozen=True)
class SpringSet:
    """Explicit spring list: endpoints `i`, `j` (flat indices), rest length, family id."""

    i: np.ndarray
    j: np.ndarray
    rest: np.ndarray
    family: np.ndarray

    def __len__(self) -> int:
        return len(self.i)


def springs(rows: int, cols: int, h: float) -> SpringSet:
    """All springs of a rows x cols grid with spacing h, in stencil order."""
    ii, jj, rr, ff = [], [], [], []
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    for fam, dr, dc, lr in STENCILS:
        r2, c2 = r + dr, c + dc
        ok = (r2 < rows) & (c2 >= 0) & (c2 < cols)
        ii.append((r * cols + c)[ok])
        jj.append((r2 * cols + c2)[ok])
        rr.append(np.full(ok.sum(), lr * h))
        ff.append(np.full(ok.sum(), fam, dtype=np.int8))
    return SpringSet(np.concatenate(ii), np.concatenate(jj), np.concatenate(rr),
                     np.concatenate(ff))


def stiffness_of(scene: Scene, family: np.ndarray) -> np.ndarray:
    """Per-spring stiffness from the family ids."""
    return np.array([scene.k_struct, scene.k_shear, scene.k_bend])[family]


def rest_positions(scene: Scene) -> np.ndarray:
    """Flat rest layout in the cloth's own (u, w) plane, `(V, 3)`: u = c h, w = -r h, 0."""
    r, c = np.meshgrid(np.arange(scene.rows), np.arange(scene.cols), indexing="ij")
    out = np.zeros((scene.rows, scene.cols, 3))
    out[..., 0] = c * scene.spacing
    out[..., 1] = -r * scene.spacing
    return out.reshape(-1, 3)


def pinned_mask(scene: Scene) -> np.ndarray:
    """Boolean `(V,)`: which vertices follow the pin script."""
    return pin_layout(scene.rows, scene.cols, scene.pin)


def pin_layout(rows: int, cols: int, pin: str) -> np.ndarray:
    """`pinned_mask` of a grid and pin mode (what a scene family records, no Scene needed)."""
    m = np.zeros((rows, cols), dtype=bool)
    if pin in ("two_corners", "handle"):
        m[0, 0] = m[0, -1] = True
    elif pin == "one_corner":
        m[0, 0] = True
    elif pin == "top_edge":
        m[0, :] = True
    return m.reshape(-1)


def initial_positions(scene: Scene) -> np.ndarray:
    """Initial positions `(V, 3)`: the flat grid placed by orientation, plus a perturbation.

    The cloth is centred on x = 0 with its top edge (row 0) at z = 0 (vertical, tilted) or
    lying in the plane z = 0 (horizontal, rows running along -y). `tilted` rotates the
    vertical cloth about the x axis by `tilt` radians. The perturbation is isotropic noise of
    amplitude `perturbation * h`, drawn from `default_rng([seed, index, 1])`.
    """
    h = scene.spacing
    r, c = np.meshgrid(np.arange(scene.rows), np.arange(scene.cols), indexing="ij")
    u = (c - (scene.cols - 1) / 2.0) * h
    w = r * h
    x = np.zeros((scene.rows, scene.cols, 3))
    x[..., 0] = u
    if scene.orientation == "horizontal":
        x[..., 1] = -w
    elif scene.orientation == "vertical":
        x[..., 2] = -w
    else:  # tilted: rotate (0, 0, -w) about x by tilt
        x[..., 1] = -w * math.sin(scene.tilt)
        x[..., 2] = -w * math.cos(scene.tilt)
    x = x.reshape(-1, 3)
    if scene.perturbation > 0:
        rng = np.random.default_rng([scene.seed, scene.index, 1])
        noise = rng.uniform(-1.0, 1.0, size=x.shape) * scene.perturbation * h
        noise[pinned_mask(scene)] = 0.0
        x = x + noise
    return x


def grid_index(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of every flat vertex index."""
    r, c = np.divmod(np.arange(rows * cols), cols)
    return r, c


def ring_distance(rows: int, cols: int) -> np.ndarray:
    """Topological distance of every vertex to the nearest cloth edge (0 on the border)."""
    r, c = grid_index(rows, cols)
    return np.minimum(np.minimum(r, rows - 1 - r), np.minimum(c, cols - 1 - c))


def triangles(rows: int, cols: int) -> np.ndarray:
    """Two triangles per grid cell, `(2 (rows-1)(cols-1), 3)` flat indices, for VTK output."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).ravel()
    b, d, e = a + 1, a + cols, a + cols + 1
    return np.concatenate([np.stack([a, b, e], 1), np.stack([a, e, d], 1)]).astype(np.int64)
