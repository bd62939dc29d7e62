"""Keep a decoded cloth inside a strain band: the subspace model's state-space bound.

A reduced model's state drifts over tens of thousands of steps into combinations of
components the training states never held; decoded, they stretch and compress springs that
the physics keeps within a fraction of a percent (docs/subspace.md, "Stability"). Provot's
(1995) projection, which the solver applies to stretch only at 10%, is applied here as a band:
every structural and shear spring whose length is outside `[(1 - eps) L, (1 + eps) L]` is
moved to the nearer edge, the correction split between free endpoints (all of it to the free
one when the other is pinned), Gauss-Seidel in stencil order, until no spring is outside or
`sweeps` sweeps are done. The subspace rollout re-encodes the projected positions, so the
model steps on from a state the physics could be in; its cost is counted with the model's.

Compression is bounded too: a linear basis blends rotated states into shrunken ones, which
the physics' cloth never is (it buckles out of plane instead).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from factory import cloth
from factory.cloth import STENCILS

#: structural and shear families (the bend springs span two cells and buckle in the physics)
BAND_FAMILIES = tuple(sorted({fam for fam, dr, dc, lr in STENCILS if lr < 2.0}))
#: a projection has converged when every spring is within the band widened by this share of eps
TOLERANCE = 1e-3


@nb.njit(cache=True)
def _band_sweeps(x, I, J, lo, hi, lo2, hi2, wI, wJ, sweeps):  # pragma: no cover - compiled
    """Up to `sweeps` Gauss-Seidel sweeps; returns (sweeps made, springs outside at the
    start of the last sweep made). A spring counts as outside past the squared lengths
    `lo2`, `hi2` (the band widened by TOLERANCE, so round-off at an edge converges) and is
    moved to `lo` or `hi`."""
    made = 0
    outside = 0
    for _ in range(sweeps):
        outside = 0
        for k in range(I.shape[0]):
            a, b = I[k], J[k]
            dx = x[b, 0] - x[a, 0]
            dy = x[b, 1] - x[a, 1]
            dz = x[b, 2] - x[a, 2]
            l2 = dx * dx + dy * dy + dz * dz
            if l2 > hi2[k]:
                tgt = hi[k]
            elif l2 < lo2[k]:
                tgt = lo[k]
            else:
                continue
            outside += 1
            l = math.sqrt(l2)
            if l == 0.0:
                continue
            c = (l - tgt) / l
            x[a, 0] += wI[k] * c * dx
            x[a, 1] += wI[k] * c * dy
            x[a, 2] += wI[k] * c * dz
            x[b, 0] -= wJ[k] * c * dx
            x[b, 1] -= wJ[k] * c * dy
            x[b, 2] -= wJ[k] * c * dz
        made += 1
        if outside == 0:
            break
    return made, outside


class StrainBand:
    """The band projection of one cloth layout (springs and pins precomputed)."""

    def __init__(self, rows: int, cols: int, spacing: float, pinned: np.ndarray, eps: float,
                 sweeps: int = 10):
        if not 0.0 < float(eps) < 1.0:
            raise ValueError(f"strain band: eps must be in (0, 1), got {eps!r}")
        if int(sweeps) < 1:
            raise ValueError(f"strain band: sweeps must be >= 1, got {sweeps!r}")
        ss = cloth.springs(rows, cols, spacing)
        pinned = np.asarray(pinned, dtype=bool)
        fa, fb = ~pinned[ss.i], ~pinned[ss.j]
        keep = np.isin(ss.family, BAND_FAMILIES) & (fa | fb)
        fa, fb = fa[keep], fb[keep]
        self.I = ss.i[keep].astype(np.int64)
        self.J = ss.j[keep].astype(np.int64)
        L = ss.rest[keep].astype(np.float64)
        self.wI = np.where(fa & fb, 0.5, np.where(fa, 1.0, 0.0))
        self.wJ = np.where(fb, 1.0 - self.wI, 0.0)
        self.lo, self.hi = (1.0 - eps) * L, (1.0 + eps) * L
        wide = eps * (1.0 + TOLERANCE)
        self.lo2, self.hi2 = ((1.0 - wide) * L) ** 2, ((1.0 + wide) * L) ** 2
        self.eps, self.sweeps = float(eps), int(sweeps)
        #: sweeps made and projections that ended with springs still outside (statistics)
        self.n_calls = self.n_sweeps = self.n_unconverged = 0

    def __call__(self, x: np.ndarray, count: bool = True) -> np.ndarray:
        """Project positions `(V, 3)` float64 in place (and return them); `count=False`
        leaves the statistics alone (a warm-up)."""
        made, outside = _band_sweeps(x, self.I, self.J, self.lo, self.hi, self.lo2, self.hi2,
                                     self.wI, self.wJ, self.sweeps)
        if not count:
            return x
        self.n_calls += 1
        self.n_sweeps += made
        self.n_unconverged += int(outside > 0 and made == self.sweeps)
        return x

    def violation(self, x: np.ndarray) -> float:
        """Largest |l / L - 1| over the band's springs (a check, not on the hot path)."""
        d = x[self.J] - x[self.I]
        L = 0.5 * (self.lo + self.hi)
        return float(np.abs(np.sqrt(np.einsum("ij,ij->i", d, d)) / L - 1.0).max())

    def stats(self) -> dict:
        return {"eps": self.eps, "max_sweeps": self.sweeps, "projections": self.n_calls,
                "mean_sweeps": self.n_sweeps / max(self.n_calls, 1),
                "unconverged": self.n_unconverged}
