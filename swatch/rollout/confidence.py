"""How sure a comparison over scenes is: bootstrap intervals and paired per-scene comparisons.

A median over 16 held-out scenes is one draw: the next 16 scenes give another. Every median a
report or `swatch select` states gets a percentile-bootstrap interval over scenes
(`median_ci`), and a method is compared with a physics baseline scene by scene (`paired`):
the share of scenes where it is more accurate, the median of the per-scene error ratios and
of the per-scene cost ratios, each with its interval. `verdict` turns a paired comparison
into words only the interval supports ("more accurate than X", "not resolved with N scenes").

Failures enter as an infinite error (`evaldata.FAILED`): a median over scenes with failures
is the error a user should expect, and a failure is worse than any error. The resampling is
seeded (`SEED`), so a report is the same every time it is drawn.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: resamples per interval
N_BOOT = 4000
#: coverage of every interval
LEVEL = 0.95
#: the resampling's seed: intervals are a pure function of the values
SEED = 20261218


def _finite_or_inf(values: Sequence[float | None]) -> np.ndarray:
    return np.array([math.inf if v is None else float(v) for v in values], dtype=np.float64)


def _boot_medians(a: np.ndarray, n_boot: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, a.size])
    idx = rng.integers(0, a.size, size=(n_boot, a.size))
    return np.median(a[idx], axis=1)


def median_ci(values: Sequence[float | None], level: float = LEVEL, n_boot: int = N_BOOT,
              seed: int = SEED) -> tuple[float, float, float] | None:
    """(median, low, high): the median over scenes and its percentile-bootstrap interval at
    `level`. None entries count as failures (+inf). None for no values."""
    a = _finite_or_inf(values)
    if a.size == 0:
        return None
    if a.size == 1:
        return float(a[0]), float(a[0]), float(a[0])
    b = _boot_medians(a, n_boot, seed)
    q = (1 - level) / 2
    lo, hi = np.quantile(b, [q, 1 - q], method="inverted_cdf")
    return float(np.median(a)), float(lo), float(hi)


def scenes_for(ci: tuple[float, float, float] | None, n: int, half_width: float,
               relative: bool = False) -> float:
    """How many scenes a draw needs for the median's interval to be at most +-`half_width`
    (a fraction of the median when `relative`), from a pilot of `n` scenes and its interval
    `ci`: the median's spread shrinks as 1 / sqrt(n), so n (w / target)^2 with w the pilot's
    half-width, rounded up (fewer than n when the pilot is more than enough). Infinite when
    the interval reaches a failure (more scenes of a method that fails do not narrow it) or
    the median is 0 and relative."""
    if ci is None or n < 2:
        return math.inf
    med, lo, hi = ci
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return math.inf
    target = half_width * med if relative else half_width
    if not target > 0:
        return math.inf
    w = (hi - lo) / 2
    return float(max(math.ceil(n * (w / target) ** 2), 2))


def share_ci(flags: Sequence[bool], level: float = LEVEL, n_boot: int = N_BOOT,
             seed: int = SEED) -> tuple[float, float, float] | None:
    """(share, low, high) of True over scenes, percentile-bootstrap interval."""
    a = np.asarray(flags, dtype=np.float64)
    if a.size == 0:
        return None
    rng = np.random.default_rng([seed, a.size, 1])
    b = a[rng.integers(0, a.size, size=(n_boot, a.size))].mean(axis=1)
    q = (1 - level) / 2
    lo, hi = np.quantile(b, [q, 1 - q], method="inverted_cdf")
    return float(a.mean()), float(lo), float(hi)


def _ratio(a: float, b: float) -> float:
    """a / b for errors or costs where either may be 0 or a failure (inf)."""
    if a == b:  # equal (0 and 0, or both failed): no difference
        return 1.0
    if b == 0 or math.isinf(a):
        return math.inf
    if math.isinf(b) or a == 0:
        return 0.0
    return a / b


@dataclass(frozen=True)
class Paired:
    """A method against a baseline on the scenes both ran: `n` scenes; `better`: the share
    where the method's error is lower (ties count half); `error_ratio`, `cost_ratio`: the
    medians of the per-scene ratios method / baseline; each (value, low, high)."""

    n: int
    better: tuple[float, float, float]
    error_ratio: tuple[float, float, float]
    cost_ratio: tuple[float, float, float] | None

    def to_dict(self) -> dict:
        return {"n": self.n, "better": list(self.better),
                "error_ratio": list(self.error_ratio),
                "cost_ratio": None if self.cost_ratio is None else list(self.cost_ratio)}


def paired(err: Sequence[float | None], base_err: Sequence[float | None],
           cost: Sequence[float | None] | None = None,
           base_cost: Sequence[float | None] | None = None, level: float = LEVEL,
           n_boot: int = N_BOOT, seed: int = SEED) -> Paired | None:
    """Per-scene comparison of a method with a baseline (lists aligned by scene; None errors
    are failures). None when no scene."""
    e, b = _finite_or_inf(err), _finite_or_inf(base_err)
    if e.size == 0 or e.size != b.size:
        return None
    wins = np.where(e < b, 1.0, np.where(e == b, 0.5, 0.0))
    rng = np.random.default_rng([seed, e.size, 2])
    idx = rng.integers(0, e.size, size=(n_boot, e.size))
    q = (1 - level) / 2
    bw = wins[idx].mean(axis=1)
    better = (float(wins.mean()), *map(float, np.quantile(bw, [q, 1 - q],
                                                           method="inverted_cdf")))
    ratios = np.array([_ratio(x, y) for x, y in zip(e, b, strict=True)])
    er = median_ci(ratios.tolist(), level, n_boot, seed)
    cr = None
    if cost is not None and base_cost is not None:
        pairs = [(c, d) for c, d in zip(cost, base_cost, strict=True)
                 if c is not None and d is not None and d > 0]
        if pairs:
            cr = median_ci([c / d for c, d in pairs], level, n_boot, seed)
    return Paired(int(e.size), better, er, cr)


def verdict(p: Paired | None, baseline: str) -> str:
    """What the interval supports, in words: the share of scenes where the method is more
    accurate must have its whole interval above (or below) one half."""
    if p is None:
        return f"no scene in common with `{baseline}`"
    s, lo, hi = p.better
    pct = f"{100 * s:.0f}% of {p.n} scenes [{100 * lo:.0f}-{100 * hi:.0f}%]"
    if lo > 0.5:
        return f"more accurate than `{baseline}` ({pct})"
    if hi < 0.5:
        return f"less accurate than `{baseline}` ({pct})"
    return f"not resolved against `{baseline}` with {p.n} scenes (more accurate on {pct})"
