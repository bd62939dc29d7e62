"""Rollouts: the physics as the model replays the ground truth bit for bit; the metrics follow
DESIGN; broken models are stopped with a recorded stable_steps and no NaN in any file; the CLI
writes metrics.json + VTK and gives the same results on any number of ranks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mpirun import run_swatch
from test_vtk import check_series

from swatch.factory.scene import Scene
from swatch.factory.shards import SceneData, write_dummy_dataset
from swatch.factory.solver import Physics, simulate
from swatch.models import registry
from swatch.rollout import metrics
from swatch.rollout.engine import rollout
from swatch.rollout.models import PhysicsModel, RolloutModel
from swatch.rollout.vtk import write_series_pair

STILL = Scene(rows=9, cols=11, n_steps=300, save_every=10, index=3, perturbation=0.1,
              seed=5)
BUSY = Scene(rows=8, cols=10, n_steps=300, save_every=10, index=4, pin="handle",
             handle_amplitude=0.02, handle_frequency=2.0, wind="gusty",
             wind_velocity=(0.5, 1.0, 0.0), wind_drag=0.002, gust_amplitude=0.5,
             gust_frequency=3.0, strain_limit=0.1, ground=True, ground_height=-0.19,
             spring_damping=0.001, k_struct=800.0)
#: a material stiff enough that the solver substeps it (three substeps of dt / 3 each)
STIFF = Scene(rows=8, cols=9, n_steps=300, save_every=10, index=5, pin="handle",
              handle_amplitude=0.02, handle_frequency=2.0, wind="gusty",
              wind_velocity=(0.5, 1.0, 0.0), wind_drag=0.002, gust_amplitude=0.5,
              gust_frequency=3.0, strain_limit=0.1, k_struct=15000.0, k_shear=3000.0,
              k_bend=300.0, substeps=3)


def scene_data(scene: Scene) -> SceneData:
    """What a shard holds for this scene (float32 frames), without writing one."""
    tr = simulate(scene)
    return SceneData(index=scene.index, scene=scene, x=tr.x.astype(np.float32),
                     v=tr.v.astype(np.float32), a_pre=tr.a_pre.astype(np.float32),
                     rest=tr.rest, pinned=tr.pinned)


@pytest.fixture(scope="module", params=[STILL, BUSY, STIFF], ids=["still", "busy", "stiff"])
def sd(request):
    return scene_data(request.param)


# ------------------------------------------------------------------ exactness of the physics
@pytest.mark.parametrize("start,steps,layers", [(0, 200, 0), (7, 290, 0), (3, 120, 2)])
def test_physics_model_is_bitwise_ground_truth(sd, start, steps, layers):
    """From the float64 start state, stepping with the solver's own accel_pre reproduces the
    compiled whole-scene solver (the code that made the dataset) bit for bit, every written
    frame, also past the stored horizon (start 7 + 290 steps > 300) and with the hybrid
    boundary path active."""
    sc = sd.scene
    res = rollout(PhysicsModel(), sd, start_frame=start, n_steps=steps, every=7,
                  boundary_layers=layers)
    assert res.stable_steps == steps and res.stop_reason is None
    s0 = start * sc.save_every
    full = simulate(sc.replace(n_steps=s0 + steps, save_every=1))
    assert res.steps[-1] == steps and len(res.steps) == steps // 7 + 1 + (steps % 7 > 0)
    np.testing.assert_array_equal(res.x, full.x[s0 + res.steps])
    np.testing.assert_array_equal(res.v, full.v[s0 + res.steps])
    np.testing.assert_array_equal(res.x_true, res.x)
    assert np.all(res.rmse == 0.0)
    # the stored float32 frames agree with the float64 truth to float32 rounding
    assert res.truth_shard_diff * sc.width <= 2 ** -23 * np.abs(sd.x).max()


def test_float32_start_stays_within_rounding(sd):
    """Starting from the float32 shard state is not bitwise (the state was rounded), but the
    damped dynamics keep that rounding from growing: rel_rmse stays at the float32 level."""
    res = rollout(PhysicsModel(), sd, start_frame=5, n_steps=250, every=0,
                  exact_start=False)
    assert res.stable_steps == 250
    assert 0 < res.rmse.max() < 1e-5


class _Post(RolloutModel):
    """The physics, expressed as a_post (what an a_post model predicts at best)."""

    name, target = "physics-a_post", "a_post"

    def bind(self, scene, pinned):
        ph = Physics(scene)
        return lambda x, v, t: ph.accel_pre(x, v, t) - scene.damping * v


class _OracleDv(RolloutModel):
    """The exact velocity change of the next K physics steps (a perfect super-step model)."""

    name, target = "oracle-dv", "dv"

    def __init__(self, k):
        self.k_steps = k

    def bind(self, scene, pinned):
        ph = Physics(scene)
        s0 = [None]

        def predict(x, v, t):
            xx, vv = x.copy(), v.copy()
            for q in range(self.k_steps):
                tq = t + q * scene.dt
                xx, vv = ph.step(xx, vv, ph.accel_pre(xx, vv, tq), tq)
            s0[0] = vv
            return vv - v

        self.last = s0
        return predict


def test_a_post_conversion_applies_damping_analytically():
    sd = scene_data(STILL)
    res = rollout(_Post(), sd, n_steps=200, every=50)
    assert res.stable_steps == 200
    assert res.rmse.max() < 1e-10  # only the rounding of (a_pre - c v) + c v


def test_super_step_model_advances_k_steps_per_evaluation():
    """K = 2: evaluated every K dt the force acts like a symplectic Euler step of size K dt,
    stable while omega_max K dt < 2 (K = 8 explodes here: the study's K-step failure)."""
    sd = scene_data(STILL)
    K = 2
    assert STILL.omega_max() * K * STILL.dt < 2 < STILL.omega_max() * 8 * STILL.dt
    m = _OracleDv(K)
    res = rollout(m, sd, n_steps=100, every=K)
    assert res.model_evals == -(-100 // K) and res.stable_steps == 100
    # after the first super-step the velocity is exactly the physics' (dv is exact)
    np.testing.assert_allclose(res.v[1], res.v_true[1], rtol=0, atol=1e-12)
    # positions integrate the constant rate: close to, not equal to, the truth
    assert 0 < res.rmse[K - 1] < 1e-3


def test_stiff_scene_needs_its_substeps():
    """STIFF is beyond the explicit limit at one step per dt: it only exists with substeps."""
    assert STIFF.replace(substeps=1).dt_sub > STIFF.dt_limit() >= STIFF.dt_sub


class _Zero(RolloutModel):
    """A deliberately wrong model: no force at all (free fall with damping)."""

    name = "zero"

    def bind(self, scene, pinned):
        V = scene.n_vertices
        return lambda x, v, t: np.zeros((V, 3))


def test_boundary_layers_take_the_physics_with_a_wrong_interior():
    """The hybrid boundary, tested where it matters: with a wrong model (no force), layers
    covering the whole cloth give back the physics bit for bit (every free vertex takes the
    physics' a_pre at the mixed state), and one layer equals stepping by hand with the
    physics' a_pre on the ring and the model's inside, coupled through the one state, on a
    substepped scene. Dropping the line that applies the boundary's a_pre fails both."""
    from swatch.factory.cloth import ring_distance

    sd = scene_data(STIFF)
    sc = sd.scene
    whole = rollout(_Zero(), sd, n_steps=120, every=40, boundary_layers=max(sc.rows, sc.cols))
    assert whole.stop_reason is None
    np.testing.assert_array_equal(whole.x, whole.x_true)
    one = rollout(_Zero(), sd, n_steps=120, every=40, boundary_layers=1)
    ring = (ring_distance(sc.rows, sc.cols) < 1) & ~sd.pinned
    ph = Physics(sc)
    x, v = ph.initial_state()
    for n in range(120):
        for tj in ph.substep_times(n * sc.dt):
            a = np.zeros_like(x)
            a[ring] = ph.accel_pre(x, v, tj)[ring]
            x, v = ph.step(x, v, a, tj)
    np.testing.assert_array_equal(one.x[-1], x)
    assert one.rmse[-1] > 1e-3  # and the wrong interior really is wrong


class _Kick(RolloutModel):
    """The physics, until `at` steps have passed; then a push: `what` = "stretch" flings one
    vertex away, "drift" accelerates the whole cloth (no spring stretches, rel_rmse grows)."""

    name = "kick"

    def __init__(self, at, what):
        self.at, self.what = at, what

    def bind(self, scene, pinned):
        ph = Physics(scene)

        def predict(x, v, t):
            a = ph.accel_pre(x, v, t)
            if t >= self.at * scene.dt - 1e-12:
                if self.what == "stretch":
                    a[scene.n_vertices // 2] += 1e7
                else:
                    a += 400.0
            return a

        return predict


@pytest.mark.parametrize("make,reason,stable", [
    (lambda: _Kick(70, "stretch"), "stretch", 70),
    (lambda: _Kick(130, "drift"), "rel_rmse", None),
    (lambda: _NaN(after=90), "nonfinite", 90)], ids=["stretch", "rel_rmse", "nonfinite"])
def test_engine_counts_stable_steps_with_the_metrics_definition(make, reason, stable):
    """The engine's stable_steps and stop_reason are `metrics.stable_steps` of its own
    per-step records (one implementation), and land where the failure was put: the step
    after the kick overstretches, so 70 steps were stable; the drift leaves the rel_rmse
    bound some steps after 130; NaN from the 91st prediction."""
    sd = scene_data(STILL)
    res = rollout(make(), sd, n_steps=300, every=10)
    assert res.stop_reason == reason
    if stable is not None:
        assert res.stable_steps == stable
    else:
        assert 130 < res.stable_steps < 300
    fin = np.isfinite(res.rmse)
    assert metrics.stable_steps(fin, res.stretch, res.rmse, res.stretch_bound) == (
        res.stable_steps, res.stop_reason)


def test_cost_reads_the_clock_once_per_chunk_not_per_step(monkeypatch):
    """The model's cost is its work, not the stopwatch's: process_time is read twice per
    chunk of engine.CHUNK steps (a per-step stopwatch and errstate block charged the physics
    103-116 us a step for 72 us of work on a 10x10 cloth)."""
    from swatch.rollout import engine

    calls = [0]
    real = engine.time.process_time

    def counting():
        calls[0] += 1
        return real()

    sd = scene_data(STILL)
    monkeypatch.setattr(engine.time, "process_time", counting)
    res = rollout(PhysicsModel(), sd, n_steps=300, every=0, keep_frames=False)
    assert res.stable_steps == 300 and res.timed_steps == 300
    assert calls[0] == 2 * -(-300 // engine.CHUNK)


# ------------------------------------------------------------------ metrics definitions
def test_rel_rmse_definition():
    rng = np.random.default_rng(0)
    xt = rng.normal(size=(12, 3))
    xp = xt + rng.normal(size=(12, 3))
    free = np.ones(12, bool)
    free[[0, 5]] = False
    want = np.sqrt(np.mean(np.sum((xp - xt)[free] ** 2, axis=1))) / 2.5
    assert metrics.rel_rmse(xp, xt, free, 2.5) == pytest.approx(want, rel=1e-14)
    batch = metrics.rel_rmse(np.stack([xp, xt]), np.stack([xt, xt]), free, 2.5)
    np.testing.assert_allclose(batch, [want, 0.0], rtol=1e-14)
    xp2 = xp.copy()
    xp2[0] += 100.0  # pinned vertices do not count
    assert metrics.rel_rmse(xp2, xt, free, 2.5) == pytest.approx(want, rel=1e-14)


def test_stable_steps_rules():
    assert metrics.stretch_bound(1.3) == 3.0
    assert metrics.stretch_bound(3.4) == pytest.approx(5.1)
    ok = [True] * 5
    assert metrics.stable_steps(ok, [1.1] * 5, [0.01] * 5, 3.0) == (5, None)
    assert metrics.stable_steps([True, True, False, True, True], [1.1] * 5, [0.01] * 5,
                                3.0) == (2, "nonfinite")
    assert metrics.stable_steps(ok, [1.1, 3.2, 1.1, 1, 1], [0.01] * 5, 3.0) == (1, "stretch")
    assert metrics.stable_steps(ok, [1.1] * 5, [0.1, 0.2, 0.3, 0.6, 0.1], 3.0) == (3,
                                                                                  "rel_rmse")
    # 3.2x is fine when the ground truth itself reaches 3.4x
    assert metrics.stable_steps(ok, [3.2] * 5, [0.01] * 5, metrics.stretch_bound(3.4)) == (
        5, None)


# ------------------------------------------------------------------ broken models
class _Huge(RolloutModel):
    name = "huge"

    def bind(self, scene, pinned):
        V = scene.n_vertices
        rng = np.random.default_rng(1)
        return lambda x, v, t: 1e5 * rng.normal(size=(V, 3))


class _NaN(RolloutModel):
    name = "nan"

    def __init__(self, after):
        self.after = after

    def bind(self, scene, pinned):
        ph = Physics(scene)
        calls = [0]

        def predict(x, v, t):
            calls[0] += 1
            a = ph.accel_pre(x, v, t)
            if calls[0] > self.after:
                a[7, 2] = np.nan
            return a

        return predict


@pytest.mark.parametrize("model,reason,stable", [(_Huge(), None, None),
                                                 (_NaN(after=40), "nonfinite", 40),
                                                 (_NaN(after=0), "nonfinite", 0)])
def test_broken_model_stopped_and_files_clean(tmp_path, model, reason, stable):
    sd = scene_data(STILL)
    res = rollout(model, sd, n_steps=300, every=5)
    assert res.stable_steps < 300 and res.stop_reason is not None
    if reason:
        assert res.stop_reason == reason and res.stable_steps == stable
    else:
        assert res.stop_reason in ("stretch", "rel_rmse")
    assert len(res.rmse) == res.stable_steps + 1  # the failing step is recorded, no further
    assert np.isfinite(res.rmse[:res.stable_steps]).all()
    assert np.isfinite(res.x).all() and np.isfinite(res.v).all()
    rec = res.to_metrics()
    assert rec["stable_steps"] == res.stable_steps
    assert (rec["rel_rmse_at"]["100"] is None) == (res.stable_steps < 100)
    json.dumps(rec, allow_nan=False)  # metrics stay strict JSON
    files = write_series_pair(res, sd.scene, tmp_path)
    n = len(res.steps)
    for name in ("rollout", "truth"):
        check_series(tmp_path / files[name], sd.scene.rows, sd.scene.cols, n)


# ------------------------------------------------------------------ the command
def test_cli_serial_and_mpi_agree(tmp_path):
    scenes = [Scene(rows=7, cols=8, n_steps=120, save_every=10, index=i, seed=11,
                    perturbation=0.2 * i) for i in range(3)]
    ds = tmp_path / "ds"
    write_dummy_dataset(ds, scenes, scenes_per_shard=2)
    one = tmp_path / "one"
    run_swatch(0, "rollout", "--model", "physics", "--dataset", str(ds), "--scene", "1",
               "--steps", "60", "--out", str(one), "--every", "20", "--no-cost")
    m = json.loads((one / "metrics.json").read_text())
    (rec,) = m["scenes"]
    assert rec["scene"] == 1 and rec["stable_steps"] == 60 and rec["rel_rmse_final"] == 0.0
    for name in ("rollout", "truth"):
        check_series(one / f"{name}.pvd", 7, 8, 4)
    serial, par = tmp_path / "serial", tmp_path / "par"
    common = ["--dataset", str(ds), "--scene", "0", "1", "2", "--steps", "50", "--every",
              "25", "--start-frame", "2"]
    run_swatch(0, "rollout", "physics", *common, "--out", str(serial))
    run_swatch(2, "rollout", "physics", *common, "--out", str(par), timeout=240)
    a = json.loads((serial / "metrics.json").read_text())
    b = json.loads((par / "metrics.json").read_text())
    strip = ("cpu_seconds", "cost", "physics_cost", "speedup", "cost_output", "speedup_output")
    for ra, rb in zip(a["scenes"], b["scenes"], strict=True):
        assert {k: v for k, v in ra.items() if k not in strip} == {
            k: v for k, v in rb.items() if k not in strip}
        assert ra["speedup"] > 0
        check_series(par / f"scene_{ra['scene']:06d}" / "rollout.pvd", 7, 8, 3)
    # a run killed while writing a scene's record leaves `.scene_metrics.json.XXXX.tmp`
    # (atomic writes): the rerun clears it, for a finished scene and for one it recomputes
    for sc in ("scene_000000", "scene_000001"):
        (serial / sc / ".scene_metrics.json.k1ll3d.tmp").write_text("{half")
    (serial / "scene_000001" / "scene_metrics.json").unlink()
    # a rerun resumes: nothing is recomputed, the metrics stay the same
    before = (serial / "scene_000000" / "scene_metrics.json").stat().st_mtime_ns
    run_swatch(0, "rollout", "physics", *common, "--out", str(serial))
    assert (serial / "scene_000000" / "scene_metrics.json").stat().st_mtime_ns == before
    assert not list(serial.rglob(".scene_metrics.json.*.tmp"))
    again = json.loads((serial / "metrics.json").read_text())["scenes"]
    for ra, rc in zip(a["scenes"], again, strict=True):  # scene 1 recomputed to the same
        assert {k: v for k, v in ra.items() if k not in strip} == {
            k: v for k, v in rc.items() if k not in strip}
    bad = run_swatch(0, "rollout", "physics", "--dataset", str(ds), "--scene", "9",
                     "--steps", "5", "--out", str(tmp_path / "x"), check=False)
    assert bad.returncode != 0 and "scene(s) [9] not in dataset" in bad.stderr


# ------------------------------------------------------------------ the study's first result
def test_knn_k1_replays_its_training_scene(tmp_path):
    """k-NN with k = 1, trained on every solver step of one scene (save_every = 1, so every
    state the rollout visits has a stored twin), replays that scene: each step finds the
    stored state it is at (to float32 rounding) and returns that state's stored a_pre."""
    from swatch.core.mpi import world
    from swatch.learn.dataset import run_pass
    from swatch.models.pervertex.train import train_model
    from swatch.rollout.models import load_rollout_model

    scene = Scene(rows=6, cols=6, n_steps=500, save_every=1, perturbation=0.2, seed=2)
    ds = write_dummy_dataset(tmp_path / "ds", [scene], scenes_per_shard=1)
    run_pass(ds.path, tmp_path / "feats", world(), set_name="study-k3b3",
             split_fractions={"train": 1.0, "val": 0.0, "test": 0.0})
    # a k-d tree: one query of V rows per step; brute force (sklearn's "auto" here) is ~6x slower
    train_model(tmp_path / "feats", registry.get("knn"), {"n_neighbors": 1, "algorithm": "kd_tree"},
                tmp_path / "knn1", None,
                log=lambda *a: None)
    model = load_rollout_model(tmp_path / "knn1")
    sd = ds.read_scene(0)
    res = rollout(model, sd, n_steps=500, every=100)
    assert res.stable_steps == 500
    assert res.rmse.max() < 1e-3
    # the cloth really moved: holding the start state would score far worse
    hold = metrics.rel_rmse(sd.x[0], sd.x[500], ~sd.pinned, scene.width)
    assert hold > 100 * res.rmse.max()


# ------------------------------------------------------------------ cost excludes compilation
_NO_JIT_IN_LOOP = """
import sys
import numba
import numpy as np
import swatch.factory.kernels, swatch.learn.features, swatch.models.spring.law
import swatch.models.spring.compiled, swatch.models.stepping, swatch.models.physics
from swatch.factory.shards import Dataset
from swatch.factory.solver import Physics
from swatch.rollout import engine
from swatch.rollout.models import load_rollout_model

def signatures():
    return {(m.__name__, n): len(f.signatures) for m in (swatch.factory.kernels,
            swatch.learn.features, swatch.models.spring.law, swatch.models.spring.compiled,
            swatch.models.stepping, swatch.models.physics) for n, f in vars(m).items()
            if isinstance(f, numba.core.registry.CPUDispatcher)}

sd = Dataset(sys.argv[1]).read_scene(0)
for spec in sys.argv[2:]:
    model = load_rollout_model(spec)
    phys = Physics(sd.scene)
    x, v = engine.start_state(sd.scene, sd, 0, True)
    before = signatures()
    engine._warm_up(model, sd.scene, phys.pinned, x, v, 0, 0, True)
    warm = signatures()
    engine.rollout(model, sd, n_steps=30, every=10)
    after = signatures()
    assert warm != before, (spec, "the warm-up compiled nothing")
    grown = {k: (warm[k], after[k]) for k in after if after[k] != warm[k]}
    assert not grown, (spec, "compiled inside the timed loop", grown)
print("OK")
"""


def test_rollout_cost_never_includes_numba_compilation(tmp_path):
    """The warm-up compiles every kernel the timed loop uses, including the layouts of the
    solver's stepped states: checked in a fresh process, where no dispatcher has a signature
    yet. Numba's on-disk cache is shared with the other tests: a specialization loaded from it
    adds a signature exactly as one compiled does, so the check is the same and the run does
    not recompile the whole solver."""
    import subprocess
    import sys

    from swatch.core.mpi import world
    from swatch.learn.dataset import run_pass
    from swatch.models.pervertex.train import train_model
    from swatch.models.spring.law import train_spring

    ds = write_dummy_dataset(tmp_path / "ds", [STILL, BUSY], scenes_per_shard=2)
    run_pass(ds.path, tmp_path / "feats", world(), set_name="stencil-k5b1-wind",
             split_fractions={"train": 1.0, "val": 0.0, "test": 0.0})
    train_model(tmp_path / "feats", registry.get("linear"), {}, tmp_path / "lin", None,
                log=lambda *a: None)
    train_spring(ds, tmp_path / "spring", None, list(ds.scene_indices), kind=registry.get("spring"))
    script = tmp_path / "nojit.py"
    script.write_text(_NO_JIT_IN_LOOP)
    proc = subprocess.run([sys.executable, str(script), str(ds.path), "physics",
                           str(tmp_path / "lin"), str(tmp_path / "spring")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stderr[-3000:]
