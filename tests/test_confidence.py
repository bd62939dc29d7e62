"""Intervals that mean what they say: a bootstrap interval holds the true median of a known
distribution at about its stated rate; a method compared with itself shows no difference;
a clear difference is resolved and a coin flip is not; the report says so."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swatch.rollout import confidence as C


@pytest.mark.parametrize("n", [16, 32])
def test_the_median_interval_covers_the_true_median_at_its_rate(n):
    rng = np.random.default_rng(7)
    trials, hit = 300, 0
    for k in range(trials):
        x = rng.lognormal(0.0, 1.0, n)  # true median exp(0) = 1
        _, lo, hi = C.median_ci(x.tolist(), n_boot=1500, seed=k)
        hit += lo <= 1.0 <= hi
    # 95% stated; 300 trials put 95% +- 2.5% at about 2 sigma
    assert 0.90 <= hit / trials <= 0.985


def test_a_method_against_itself_shows_no_difference():
    x = np.random.default_rng(3).lognormal(-5, 1, 16).tolist()
    p = C.paired(x, x, x, x)
    assert p.better == (0.5, 0.5, 0.5) and p.error_ratio == (1.0, 1.0, 1.0)
    assert p.cost_ratio == (1.0, 1.0, 1.0)
    assert C.verdict(p, "b").startswith("not resolved against `b` with 16 scenes")


def test_a_clear_difference_is_resolved_and_a_coin_flip_is_not():
    rng = np.random.default_rng(5)
    base = rng.lognormal(-4, 0.5, 24)
    good = C.paired((0.5 * base).tolist(), base.tolist())  # twice as accurate everywhere
    assert good.better[1] > 0.5 and good.error_ratio[2] == pytest.approx(0.5)
    assert C.verdict(good, "physics-coarse:2").startswith("more accurate than")
    worse = C.paired((2 * base).tolist(), base.tolist())
    assert C.verdict(worse, "x").startswith("less accurate than")
    flip = C.paired(rng.permutation(base).tolist(), base.tolist())
    assert C.verdict(flip, "x").startswith("not resolved")


def test_failures_count_as_worse_than_any_error():
    m, lo, hi = C.median_ci([0.01, None, None])
    assert math.isinf(m) and math.isinf(hi) and lo == 0.01
    p = C.paired([None, 0.01], [0.02, 0.02])
    assert p.better[0] == 0.5 and math.isinf(C._ratio(math.inf, 0.02))
    assert C.median_ci([]) is None and C.paired([], []) is None


def test_the_scenes_a_draw_needs_give_the_interval_asked_for():
    """From a pilot of 32 lognormal scenes, `scenes_for` names the draw size for a +-10%
    (relative) and a fixed half-width; fresh draws of that size have intervals whose
    half-width is the target at the median over 20 seeded pilots (a ratio in 0.8-1.5) and
    within 0.4-2.5x of it for 85% of them (a pilot of 32 is itself one draw). A failure in the
    interval, or a zero target, needs infinitely many scenes."""
    rng = np.random.default_rng(11)
    ratios = []
    for k in range(20):
        pilot = rng.lognormal(-5.0, 0.8, 32)
        ci = C.median_ci(pilot.tolist(), n_boot=1500, seed=k)
        for target, rel in ((0.1, True), (2e-4, False)):
            n = C.scenes_for(ci, 32, target, rel)
            assert 2 <= n < 10_000
            med, lo, hi = C.median_ci(rng.lognormal(-5.0, 0.8, int(n)).tolist(), n_boot=1500,
                                      seed=k)
            ratios.append((hi - lo) / 2 / (target * med if rel else target))
    ratios = np.array(ratios)
    assert 0.8 <= np.median(ratios) <= 1.5
    assert np.mean((ratios >= 0.4) & (ratios <= 2.5)) >= 0.85
    assert math.isinf(C.scenes_for((0.01, 0.005, math.inf), 16, 1e-3))
    assert math.isinf(C.scenes_for((0.0, 0.0, 0.0), 16, 0.1, relative=True))
    assert C.scenes_for((0.01, 0.009, 0.011), 16, 1e-3) == 16  # the pilot's own width
