"""The coarse model (swatch/models/coarse): with no learned force and the bilinear lift it is
physics-coarse:S bit for bit (pins placed by their script on the fine grid); its learned pair
forces alone conserve linear and angular momentum; the compiled correction equals the numpy
reference; the learned lift reproduces a curved sheet that bilinear interpolation flattens;
`swatch train coarse` writes a model that loads, evaluates with cost and cost_output, and is
the same bits on 1 and 2 ranks; a stop signal ends the fit at a scene and the rerun resumes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mpirun import run_swatch

from swatch.factory.coarse import Grid, coarse_scene
from swatch.factory.scene import Scene
from swatch.factory.shards import SceneData
from swatch.factory.solver import Physics, from_soa, simulate, to_soa
from swatch.models.coarse import pairs as pl
from swatch.models.coarse.kernel import coarse_chunk, correction_accel
from swatch.models.coarse.lift import LiftData, solve_lift
from swatch.models.coarse.model import CoarseNet
from swatch.models.stepping import CompiledStepper
from swatch.models.store import load_model
from swatch.rollout import baselines as B
from swatch.rollout.engine import rollout

SCENE = Scene(rows=9, cols=13, n_steps=200, save_every=10, index=2, pin="handle",
              handle_amplitude=0.02, handle_frequency=2.0, wind="gusty",
              wind_velocity=(0.5, 1.0, 0.0), wind_drag=0.002, gust_amplitude=0.5,
              gust_frequency=3.0, strain_limit=0.1, perturbation=0.1, seed=3)
#: stiff enough for substeps, and (rows-1, cols-1) = (9, 11) not multiples of 2
STIFF = SCENE.replace(rows=10, cols=12, k_struct=15000.0, k_shear=3000.0, k_bend=300.0,
                      substeps=3, index=4, pin="top_edge")
#: no gravity, wind, pins, damping or colliders: only internal forces act
FREE = Scene(rows=7, cols=8, pin="none", gravity=(0.0, 0.0, 0.0), wind="off", damping=0.0,
             spring_damping=0.0, strain_limit=0.0, perturbation=0.3, seed=5)


def scene_data(scene: Scene) -> SceneData:
    tr = simulate(scene)
    return SceneData(index=scene.index, scene=scene, x=tr.x.astype(np.float32),
                     v=tr.v.astype(np.float32), a_pre=tr.a_pre.astype(np.float32),
                     rest=tr.rest, pinned=tr.pinned, gt_max_stretch=tr.max_stretch)


def model(width: int = 4, theta: np.ndarray | None = None, seed: int = 0, **kw) -> CoarseNet:
    """A coarse model with chosen weights (zero correction by default, bilinear lift)."""
    rng = np.random.default_rng(seed)
    knots = np.sort(rng.uniform(-0.02, 0.02, (3, width)), axis=1)
    th = np.zeros((3, pl.n_per_family(width))) if theta is None else theta
    return CoarseNet(hidden=width, **kw).set_weights(knots, th, None)


def random_theta(width: int, seed: int = 1, scale: float = 0.3) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, scale, (3, pl.n_per_family(width)))


@pytest.mark.parametrize("scene", [SCENE, STIFF], ids=["stride-4", "substeps"])
def test_zero_correction_with_bilinear_lift_is_physics_coarse_bit_for_bit(scene):
    """Every state physics-coarse:2 compares (each coarse step) has the same rel_rmse bit
    for bit, and its free fine vertices are the baseline's; pinned vertices follow the
    script exactly (the truth's), where the baseline interpolates its coarse pins."""
    sd = scene_data(scene)
    n = 150
    base = B.parse("physics-coarse:2").run(sd, n, frame_every=10, time_it=False)
    res = rollout(model(coarsen=2, lift="bilinear"), sd, 0, n, every=10)
    assert res.stable_steps == base.stable_steps == n
    steps = base.steps[base.steps <= n]
    np.testing.assert_array_equal(res.rmse[steps - 1], base.rmse[:steps.size])
    assert res.extra["coarse"]["stride"] == base.info["stride"]
    free = ~res.pinned
    common = sorted(set(res.steps.tolist()) & set(base.frame_steps.tolist()) - {0})
    assert len(common) >= 5
    for s in common:
        mine = res.x[list(res.steps).index(s)]
        theirs = base.frame_x[list(base.frame_steps).index(s)]
        np.testing.assert_array_equal(mine[free], theirs[free])
        np.testing.assert_allclose(mine[~free], res.x_true[list(res.steps).index(s)][~free],
                                   rtol=0, atol=1e-12)
    assert res.display_seconds > 0 and res.cost_output > res.cost


def test_learned_pair_forces_alone_conserve_momentum():
    """Random weights on a deformed, drifting, spinning cloth with no external force: the
    correction sums to zero force and torque at a state, and a rollout with it (the
    scene's springs beside it, central too) keeps linear and angular momentum to 1e-12 of
    their scale over 400 steps."""
    rng = np.random.default_rng(7)
    W = 6
    m = model(W, random_theta(W, scale=1.0))
    ph = Physics(FREE)
    x, _ = ph.initial_state()
    x = x + rng.normal(0.0, 0.2 * FREE.spacing, x.shape)
    v = rng.normal(0.0, 0.05, x.shape) + np.cross([0.0, 0.0, 2.0], x - x.mean(0))
    A = np.zeros((3, FREE.rows, FREE.cols))
    correction_accel(to_soa(x, FREE.rows, FREE.cols), to_soa(v, FREE.rows, FREE.cols),
                     FREE.spacing, A, *pl.fold(FREE, m.knots_, m.theta_))
    a = from_soa(A)
    scale = np.abs(a).sum()
    assert scale > 1.0  # the correction is far from zero
    assert np.abs(a.sum(axis=0)).max() < 1e-12 * scale
    assert np.abs(np.cross(x, a).sum(axis=0)).max() < 1e-12 * scale * np.abs(x).max()

    st = CompiledStepper(FREE, coarse_chunk, m.kernel_args(FREE), x, v, 0, 64)
    p0, l0 = v.sum(axis=0), np.cross(x, v).sum(axis=0)
    for _ in range(400 // 64 + 1):
        st.run(64)
    xs, vs = st.visited(64)[-1]
    assert np.isfinite(xs).all() and np.abs(xs - x).max() > 1e-3  # it moved
    pscale, lscale = np.abs(vs).sum(), np.abs(np.cross(xs, vs)).sum()
    assert np.abs(vs.sum(axis=0) - p0).max() < 1e-12 * pscale
    assert np.abs(np.cross(xs, vs).sum(axis=0) - l0).max() < 1e-12 * lscale


@pytest.mark.parametrize("width", [1, 4, 9])
def test_compiled_correction_equals_the_numpy_reference(width):
    """The kernel (weights folded with the material) against the design matrix the least
    squares fits (`pairs.correction_reference`), at a deformed moving state."""
    sc, _ = coarse_scene(STIFF, 2)
    rng = np.random.default_rng(width)
    m = model(width, random_theta(width, seed=width))
    x, _ = Physics(sc, validate=False).initial_state()
    x = x + rng.normal(0.0, 0.05 * sc.spacing, x.shape)
    v = rng.normal(0.0, 0.3, x.shape)
    ref = pl.correction_reference(pl.ScenePairs.of(sc), sc, x, v, m.knots_, m.theta_)
    A = np.zeros((3, sc.rows, sc.cols))
    correction_accel(to_soa(x, sc.rows, sc.cols), to_soa(v, sc.rows, sc.cols), sc.spacing, A,
                     *pl.fold(sc, m.knots_, m.theta_))
    assert np.abs(ref).max() > 1.0
    np.testing.assert_allclose(from_soa(A), ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_max_slope_is_the_largest_slope_over_every_stretch():
    """The step-size bound's slope (piecewise constant between knots) against finite
    differences on a fine grid of stretches."""
    sc, _ = coarse_scene(STIFF, 2)
    m = model(6, random_theta(6, seed=4))
    WE, SG, KN, C0, _ = pl.fold(sc, m.knots_, m.theta_)
    e = np.linspace(-0.05, 0.05, 200001)
    for k in range(3):
        g = (WE[k][None, :] * np.maximum(SG[k][None, :] * e[:, None] - KN[k][None, :], 0.0)
             ).sum(axis=1)
        fd = np.diff(g) / np.diff(e)
        assert pl.max_slope(WE, SG, KN)[k] == pytest.approx(max(fd.max(), 0.0), rel=1e-6)


def _curved(grid: Grid, h: float, c: np.ndarray) -> np.ndarray:
    """A fine sheet bent into z = c0 u^2 + c1 w^2 + c2 u w (smooth, no sub-grid detail)."""
    r, k = np.meshgrid(np.arange(grid.rows), np.arange(grid.cols), indexing="ij")
    u, w = (k * h).ravel(), (r * h).ravel()
    return np.stack([u, w, c[0] * u * u + c[1] * w * w + c[2] * u * w], axis=1)


def test_learned_lift_restores_curvature_that_bilinear_flattens():
    """Fitted on bent sheets of one size, the lift halves the error of bilinear
    interpolation on another size and other bends (away from the border, where its 4 x 4
    neighbourhood is clamped, it reproduces the surface nearly exactly); with no weights
    its matrix is the bilinear one."""
    rng = np.random.default_rng(3)
    h = 0.02
    fit = Grid(17, 21, 9, 11, 2.0)
    data = LiftData(fit, np.zeros(fit.rows * fit.cols, bool))
    G, b = 0.0, 0.0
    for _ in range(6):
        g_f, b_f, _ = data.normal_equations(_curved(fit, h, rng.normal(0, 3.0, 3)))
        G, b = G + g_f, b + b_f
    w = solve_lift(G, b, 1e-10)
    test = Grid(21, 25, 11, 13, 2.0)
    td = LiftData(test, np.zeros(test.rows * test.cols, bool))
    assert (td.matrix(None) != test.up_matrix()).nnz == 0
    L = td.matrix(w)
    xf = _curved(test, h, rng.normal(0, 3.0, 3))
    xc = test.down(xf)
    err_b = np.linalg.norm(test.up(xc) - xf)
    err_l = np.linalg.norm(L @ xc - xf)
    assert err_b > 1e-4 and err_l < 0.5 * err_b
    inner = np.zeros((test.rows, test.cols), bool)
    inner[2:-2, 2:-2] = True
    inner = inner.ravel()
    e_in = np.linalg.norm((L @ xc - xf)[inner]) / np.linalg.norm((test.up(xc) - xf)[inner])
    assert e_in < 0.05


def _weights_sha(path) -> str:
    return json.loads((path / "model.json").read_text())["weights"]["sha256"]


def test_train_load_evaluate_and_two_ranks_train_the_same_model(tmp_path):
    """`swatch train coarse --target trajectory` on a tiny dataset: the model loads through
    the registry, `swatch evaluate` records cost and cost_output
    (the lift charged per output frame), and 2 ranks write the same weights bit for bit."""
    data, m1, m2 = tmp_path / "tiny", tmp_path / "m1", tmp_path / "m2"
    run_swatch(0, "generate", "jobs/tiny.toml", "--out", str(data), "--scenes", "4",
               "--no-progress", cwd=str(__import__("pathlib").Path(__file__).parents[1]))
    args = ("coarse", str(data), "--hidden", "4", "--frame-stride", "4", "--alpha", "1",
            "--target", "trajectory", "--no-progress")
    run_swatch(0, "train", args[0], args[1], "--out", str(m1), *args[2:])
    run_swatch(2, "train", args[0], args[1], "--out", str(m2), *args[2:])
    assert _weights_sha(m1) == _weights_sha(m2)
    loaded = load_model(m1)
    est = loaded.estimator
    assert isinstance(est, CoarseNet) and est.lift_ is not None and np.any(est.theta_)
    meta = loaded.meta
    assert meta["params"]["coarsen"] == 2 and meta["training"]["scenes"]
    assert meta["n_weights"] == est.n_weights()
    ev = tmp_path / "ev"
    run_swatch(0, "evaluate", str(m1), "physics-coarse:2", "--dataset", str(data), "--split",
               "all", "--steps", "100", "--long", "0", "--no-ensemble", "--no-progress",
               "--out", str(ev))
    results = json.loads((ev / "evaluation.json").read_text())["results"]
    mine = [r for r in results if r["method"] == "m1"]
    assert len(mine) == 4
    for r in mine:
        t = r["timing"]
        assert t["cost"] > 0 and t["cost_output"] > t["cost"]


def test_a_stop_signal_ends_the_fit_at_a_scene_and_the_rerun_reuses_its_equations(
        tmp_path, monkeypatch):
    """A stop request (what SIGTERM or SIGUSR1 sets) ends the trajectory fit after the first
    scene's normal equations, kept in the checkpoint directory; the rerun reads them back
    instead of making them again and gives the uninterrupted fit's weights bit for bit."""
    import signal

    from swatch.core import signals
    from swatch.models.coarse import train as tr

    scenes = [scene_data(SCENE), scene_data(STIFF)]

    def fit(ckpt):
        est = CoarseNet(hidden=4, alpha=1.0, target="trajectory")
        tr.fit_coarse(est, scenes, None, frame_stride=4, checkpoint_dir=ckpt)
        return est

    whole = fit(None)
    signals._state["signum"] = int(signal.SIGTERM)
    try:
        with pytest.raises(signals.Preempted, match="1 of 2 scenes per rank done"):
            fit(tmp_path / "ck")
    finally:
        signals.reset()
    assert [p.name for p in (tmp_path / "ck").iterdir()] == [f"eqs-{SCENE.index:06d}.npz"]
    made = []
    real = tr.Restricted.normal_equations

    def counted(self, knots):
        made.append(self.index)
        return real(self, knots)

    monkeypatch.setattr(tr.Restricted, "normal_equations", counted)
    again = fit(tmp_path / "ck")
    assert made == [STIFF.index]  # the kept scene is read back, the other one made
    assert np.array_equal(again.theta_, whole.theta_) and np.array_equal(again.lift_,
                                                                         whole.lift_)
    assert np.array_equal(again.knots_, whole.knots_)
