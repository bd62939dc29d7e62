"""The subspace model: a rank-count independent basis, its truncation error, a model that
tracks its one training trajectory, exact save/load, family checks, exact pins, the rollout
path through the engine and the CLI, and the long run without the truth.

Run as a script under mpiexec (`python -m mpi4py tests/test_subspace.py DATASET`), this file
fits the basis on the ranks' shares of a family dataset and (on rank 0) on all states
serially, with both methods, and prints whether the bits agree.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from swatch.models import registry
from swatch.models.store import load_model

sys.path.insert(0, str(Path(__file__).parent))

from mpirun import run_mpi, run_swatch  # noqa: E402

from swatch.factory.config import load_config
from swatch.factory.sampler import sample_scene  # noqa: E402
from swatch.factory.shards import write_dummy_dataset  # noqa: E402


def family_config(**time):
    return load_config({
        "name": "fam", "n_scenes": 8, "seed": 3,
        "grid": {"rows": 7, "cols": 7, "spacing": 0.025},
        "pin": {"modes": ["two_corners"]}, "wind": {"modes": ["gusty"]},
        "orientation": {"modes": ["vertical"]}, "sphere": {"probability": 0.0},
        "ground": {"probability": 0.0}, "material": {"friction": 0.0},
        "time": {"n_steps": 200, "save_every": 5, **time}})


def family_scenes(n=8, **time):
    cfg = family_config(**time)
    return [sample_scene(cfg, cfg.seed, i) for i in range(n)]


@pytest.fixture(scope="module")
def fam(tmp_path_factory):
    """A family dataset: 7x7 cloths hanging from two corners in gusty wind, 200 steps."""
    return write_dummy_dataset(tmp_path_factory.mktemp("fam") / "data", family_scenes(),
                               scenes_per_shard=3)


SMALL = {"n_components": 12, "k_steps": 10, "hidden": 32, "depth": 2, "epochs": 3,
         "unroll": 2, "unroll_epochs": 2, "batch_size": 32}


@pytest.fixture(scope="module")
def trained(fam, tmp_path_factory):
    from swatch.models.subspace.train import train_subspace

    out = tmp_path_factory.mktemp("model") / "m"
    return train_subspace(fam.path, out, SMALL, train_scenes=[0, 1, 2, 3, 4, 5],
                          val_scenes=[6, 7], log=lambda *a: None, kind=registry.get("subspace"))


# ------------------------------------------------------------------ the basis
def compare_bases(comm, dataset_path: str) -> dict:
    """The basis fitted on the ranks' contiguous shares vs on all states on rank 0."""
    from swatch.factory.shards import Dataset
    from swatch.learn.pca import PCABasis
    from swatch.models.subspace.trajectories import basis_rows, load_family

    ds = Dataset(dataset_path)
    data = load_family(ds, comm, train=list(range(6)), val=[])
    X = basis_rows(ds, data.train)
    out = {"size": comm.Get_size(), "rows_here": int(X.shape[0])}
    for method, kw in (("exact", {"n_components": 20}),
                       ("subspace", {"n_components": 10, "iterations": 8})):
        b = PCABasis(method=method, **kw).fit(X, comm)
        if comm.Get_rank() == 0:
            ref = PCABasis(method=method, **kw).fit(basis_rows(ds, data.splits["train"]))
            out[method] = {
                "components_equal": bool(np.array_equal(b.components_, ref.components_)),
                "mean_equal": bool(np.array_equal(b.mean_, ref.mean_)),
                "variance_equal": bool(np.array_equal(b.explained_variance_,
                                                      ref.explained_variance_)),
                "n": int(b.n_samples_), "residual": float(b.residual_)}
    return out


def test_basis_is_identical_on_one_and_two_ranks(fam):
    proc = run_mpi(2, [__file__, str(fam.path)], timeout=240)
    line = [s for s in proc.stdout.splitlines() if s.startswith("RESULT ")]
    assert line, proc.stdout + proc.stderr
    r = json.loads(line[-1][7:])
    assert r["size"] == 2 and r["rows_here"] > 0
    for method in ("exact", "subspace"):
        assert r[method]["n"] == 6 * 41
        assert r[method]["components_equal"], r  # the same bits, not merely close
        assert r[method]["mean_equal"] and r[method]["variance_equal"]
    assert r["subspace"]["residual"] < 1e-6  # subspace iteration converged


def test_swatch_train_on_two_ranks_gives_the_serial_basis(fam, tmp_path):
    """The command itself: rank shares read by `load_family`, the same basis bits."""
    import torch

    from swatch.models.subspace.train import train_subspace

    args = ["--components", "8", "--k-steps", "10", "--hidden", "16",
            "--depth", "1", "--epochs", "1", "--unroll-epochs", "1", "--unroll", "2"]
    train_subspace(fam.path, tmp_path / "one", {"n_components": 8, "k_steps": 10, "hidden": 16,
                                                 "depth": 1, "epochs": 1, "unroll_epochs": 1,
                                                 "unroll": 2}, log=lambda *a: None,
                   kind=registry.get("subspace"))
    proc = run_swatch(2, "train", "subspace", str(fam.path), "--out", str(tmp_path / "two"),
                      *args,
                      timeout=240)
    assert proc.stdout.count("epoch 1/2") == 1  # only rank 0 reports
    one, two = (torch.load(tmp_path / d / "weights.pt", weights_only=True)
                for d in ("one", "two"))
    for key in ("basis.components", "basis.mean", "basis.explained_variance"):
        assert torch.equal(one[key], two[key]), key
    meta = json.loads((tmp_path / "two" / "model.json").read_text())
    assert meta["training"]["ranks"] == 2 and meta["kind"] == "subspace"


def test_subspace_iteration_matches_the_exact_eigenvectors():
    from swatch.learn.pca import PCABasis

    rng = np.random.default_rng(4)
    A = rng.normal(size=(400, 30)) * np.geomspace(10, 0.01, 30)
    X = A @ np.linalg.qr(rng.normal(size=(90, 30)))[0].T + 3.0
    ex = PCABasis(n_components=8, method="exact").fit(X)
    it = PCABasis(n_components=8, method="subspace", oversample=8, iterations=10).fit(X)
    np.testing.assert_allclose(np.abs(ex.components_ @ it.components_.T), np.eye(8),
                               atol=1e-8)
    np.testing.assert_allclose(it.explained_variance_, ex.explained_variance_, rtol=1e-10)
    # the energy rule: the fewest components holding the asked share of the variance
    en = PCABasis(energy=0.99, method="exact").fit(X)
    assert en.energy_of(en.n_components_) >= 0.99 > en.energy_of(en.n_components_ - 1)


def test_a_shared_basis_truncates_to_the_direct_fit():
    """`--basis-cache` keeps 256 components and every model truncates them: with the exact
    method that is the very basis a direct fit of C components gives."""
    from swatch.learn.pca import PCABasis

    rng = np.random.default_rng(1)
    X = rng.normal(size=(300, 40)) * np.geomspace(5, 0.01, 40)
    full = PCABasis(n_components=30).fit(X)
    for kw in ({"n_components": 8}, {"energy": 0.99}):
        assert np.array_equal(full.truncated(**kw).components_,
                              PCABasis(**kw).fit(X).components_), kw


def test_truncation_error_of_held_out_states_falls_with_components(trained):
    rep = trained.meta["metrics"]["truncation_val"]
    assert rep["scenes"] == 2  # the val scenes: states the basis never saw
    counts = sorted(int(c) for c in rep["components"])
    assert counts == [1, 2, 4, 8, 12]
    errs = [rep["components"][str(c)]["mean_all_frames"] for c in counts]
    assert all(b <= a for a, b in zip(errs, errs[1:], strict=False)), errs
    assert errs[-1] < 0.5 * errs[0]  # adding components buys real accuracy
    energy = [rep["components"][str(c)]["energy"] for c in counts]
    assert energy == sorted(energy) and energy[-1] < 1.0


def test_one_trajectory_with_all_components_is_tracked_closely(fam, tmp_path):
    """All components (the trajectory's rank) and K = save_every: the model replays the
    scene it was trained on through the rollout engine, beside the physics."""
    from swatch.factory.shards import Dataset
    from swatch.models.subspace.train import train_subspace
    from swatch.rollout.engine import rollout
    from swatch.rollout.models import load_rollout_model

    params = {"n_components": 3 * 47, "k_steps": 5, "hidden": 64, "depth": 2, "epochs": 150,
              "unroll": 4, "unroll_epochs": 20, "batch_size": 8, "lr": 3e-3, "noise": 1e-3}
    res = train_subspace(fam.path, tmp_path / "one", params, train_scenes=[2],
                         log=lambda *a: None, kind=registry.get("subspace"))
    assert res.meta["capacity"]["components"] == 40  # 41 frames span 40 directions
    assert res.meta["basis"]["energy"] == pytest.approx(1.0, abs=1e-12)
    model = load_rollout_model(tmp_path / "one")
    r = rollout(model, Dataset(fam.path).read_scene(2), n_steps=200, keep_frames=False)
    assert r.stable_steps == 200 and r.stop_reason is None
    assert r.model_evals == 40  # one network evaluation every K = 5 steps
    assert r.rel_rmse_at(100) < 0.01 and r.rel_rmse_at(200) < 0.02, r.rmse[[99, 199]]


def test_dagger_rounds_train_on_physics_continuations_of_drifted_states(fam, tmp_path):
    """Through the one DAgger driver (`swatch.rollout.dagger`): the model's own rollouts of
    every 2nd train scene, a state every 200 steps, the solver's continuation of each as a
    training trajectory, one more epoch a round; the last round's weights are kept."""
    from swatch.core import params as opts
    from swatch.factory.shards import Dataset
    from swatch.models import registry
    from swatch.models.subspace.dagger import continuation
    from swatch.models.subspace.train import train_subspace
    from swatch.models.subspace.trajectories import load_family
    from swatch.rollout.dagger import run_dagger

    kind = registry.get("subspace")
    train_subspace(fam.path, tmp_path / "d", SMALL, train_scenes=[0, 1, 2, 3], val_scenes=[6],
                   log=lambda *a: None, kind=registry.get("subspace"))
    params = opts.build(kind.Params, {"dagger": 2, "dagger_steps": 600, "dagger_every": 200,
                                      "dagger_window": 2, "dagger_epochs": 1,
                                      "dagger_scene_stride": 2})
    rec = run_dagger(kind, tmp_path / "d", fam.path, Dataset(fam.path), params, None,
                     log=lambda *a: None)
    res = load_model(tmp_path / "d")
    hist = res.meta["training"]["history"]
    rounds = [h for h in hist if h.get("dagger_round")]
    assert [h["dagger_round"] for h in rounds] == [1, 2]
    assert all(h["dagger_states"] == 2 * 3 for h in rounds)  # 2 scenes x 3 states each
    assert [r["added"] for r in rec["rounds"]] == [6, 6] and rec["scenes"] == [0, 2]
    assert res.meta["dagger"]["rounds"] == rec["rounds"]
    assert res.meta["best_epoch"] == len(hist) - 1  # the last round's weights are kept
    # a continuation starts at the given state and follows the solver: its first frame is
    # that state on the basis (here a stored frame, so the reduced trajectory's own frame)
    est = res.estimator
    sd = Dataset(fam.path).read_scene(0)
    data = load_family(Dataset(fam.path), train=[0], val=[])
    tr = est._reduce(data, [0], 2)[0]
    step = 3 * sd.scene.save_every
    got = continuation(est, sd.scene, sd.x[3], sd.v[3], step, 2, 10.0)
    assert got["s"].shape == (2 * 2 + 1, 2 * est.n_components_) and got["fixed"]
    np.testing.assert_allclose(got["s"][0], tr["s"][3], rtol=1e-5,
                               atol=1e-6 * np.abs(tr["s"][3]).max())


# ------------------------------------------------------------------ storage and input checks
def test_save_load_round_trips_exactly(trained, tmp_path):
    import torch

    from swatch.models.store import load_model, save_model

    est = trained.estimator
    again = load_model(trained.path).estimator
    for a, b in ((est.basis_.components_, again.basis_.components_),
                 (est.basis_.mean_, again.basis_.mean_), (est.s_std_, again.s_std_),
                 (est.d_mean_, again.d_mean_), (est.e_std_, again.e_std_)):
        assert np.array_equal(a, b)
    sd_a, sd_b = est.net_.state_dict(), again.net_.state_dict()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    rng = np.random.default_rng(0)
    z = rng.normal(size=2 * est.n_components_)
    e0, e1 = (rng.normal(size=len(est.time_inputs_)).astype(np.float32) for _ in range(2))
    c = rng.normal(size=len(est.constants_)).astype(np.float32)
    assert np.array_equal(est.step(z, e0, e1, c), again.step(z, e0, e1, c))
    assert np.array_equal(est.decode(z), again.decode(z))
    # and saving the reloaded model writes the same weights bytes
    doc = save_model(tmp_path / "copy", again, {k: v for k, v in trained.meta.items()
                                                if k not in ("weights",)})
    assert doc["weights"]["sha256"] == trained.meta["weights"]["sha256"]
    cap = trained.meta["capacity"]
    assert cap == {"components": 12, "k_steps": 10, "hidden": 32, "depth": 2,
                   "parameters": est.n_parameters(), "basis_numbers": 12 * 3 * 47,
                   "state_dim": 24, "state": "velocity"}


def swatch(capsys, *argv: str) -> tuple[int, str]:
    """The `swatch` command in process (exit code, stderr): the CLI's own error path."""
    from swatch.cli import main

    capsys.readouterr()
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse
        code = exc.code
    return code, capsys.readouterr().err


def test_a_dataset_of_several_families_is_refused_by_name(tmp_path, capsys):
    scenes = family_scenes(4)
    scenes[2] = scenes[2].replace(rows=8)
    ds = write_dummy_dataset(tmp_path / "mixed", scenes)
    code, err = swatch(capsys, "train", "subspace", str(ds.path), "--out",
                       str(tmp_path / "m"))
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # one line, no traceback
    assert "scene 2" in lines[0] and "rows is 8, not 7" in lines[0], lines[0]
    assert not (tmp_path / "m" / "model.json").exists()


def test_k_steps_must_be_a_multiple_of_save_every(fam, tmp_path, capsys):
    code, err = swatch(capsys, "train", "subspace", str(fam.path), "--out",
                       str(tmp_path / "m"), "--k-steps", "12")
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert "--k-steps 12 is not a multiple of the dataset's save_every 5" in err
    code, err = swatch(capsys, "train", "mlp", str(fam.path), "--out",
                       str(tmp_path / "m2"), "--k-steps", "10")
    assert code == 2 and "--k-steps is not an option of mlp (subspace has it)" in err


def test_a_feature_directory_is_refused(tmp_path, capsys):
    (tmp_path / "feats").mkdir()
    (tmp_path / "feats" / "features.json").write_text("{}")
    code, err = swatch(capsys, "train", "subspace", str(tmp_path / "feats"),
                       "--out", str(tmp_path / "m"))
    assert code == 1 and "is a feature directory: subspace trains from a dataset" in err


# ------------------------------------------------------------------ rollout
def test_rollout_through_the_engine_and_cli(trained, fam, tmp_path, capsys):
    from swatch.factory.shards import Dataset
    from swatch.rollout.engine import rollout
    from swatch.rollout.models import load_rollout_model

    model = load_rollout_model(trained.path)
    sd = Dataset(fam.path).read_scene(7)
    r = rollout(model, sd, n_steps=150, every=10)
    assert r.model_evals == 15 and r.timed_steps == 150
    assert len(r.rmse) == r.steps_done and np.isfinite(r.rmse[:r.stable_steps]).all()
    assert r.cost > 0 and r.extra["decode_every"] == 10
    # a viewer at 60 fps needs decodes between key frames: the output-rate cost is larger
    assert r.fps == 60 and r.display_seconds > 0 and r.cost_output > r.cost
    pinned = r.pinned
    assert np.array_equal(r.x[:, pinned], r.x_true[:, pinned])  # pins follow their script
    # the CLI: metrics.json with the cost split, VTK series beside the truth
    code, err = swatch(capsys, "rollout", str(trained.path), "--dataset", str(fam.path),
                       "--scene", "7", "--steps", "100", "--out", str(tmp_path / "r"),
                       "--every", "20")
    assert code == 0, err
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    rec = m["scenes"][0]
    assert rec["decode_every"] == 10 and rec["model_evals"] == 10
    assert rec["cost_output"] > rec["cost"] > 0 and rec["speedup"] > rec["speedup_output"] > 0
    assert m["model"]["capacity"]["components"] == 12
    assert (tmp_path / "r" / "rollout.pvd").is_file() and (tmp_path / "r" / "truth.pvd").is_file()
    code, err = swatch(capsys, "rollout", str(trained.path), "--dataset", str(fam.path),
                       "--scene", "7", "--steps", "10", "--out", str(tmp_path / "r2"),
                       "--boundary-layers", "1")
    assert code == 1 and "boundary layers do not apply" in err


def test_handle_pins_are_exact_and_other_families_refused(tmp_path):
    from swatch.models.subspace.family import FamilyError
    from swatch.models.subspace.train import train_subspace
    from swatch.rollout.engine import rollout
    from swatch.rollout.models import load_rollout_model

    scenes = [s.replace(pin="handle", handle_amplitude=0.02 + 0.005 * i,
                        handle_frequency=1.0 + 0.3 * i, handle_axis=(1.0, 0.3, 0.2))
              for i, s in enumerate(family_scenes(4, n_steps=100))]
    ds = write_dummy_dataset(tmp_path / "h", scenes)
    res = train_subspace(ds.path, tmp_path / "m", {**SMALL, "epochs": 1, "unroll_epochs": 0},
                         train_scenes=[0, 1, 2], log=lambda *a: None, kind=registry.get("subspace"))
    assert {"handle_amplitude", "handle_frequency"} <= set(res.meta["constants"])
    model = load_rollout_model(tmp_path / "m")
    sd = ds.read_scene(3)
    r = rollout(model, sd, n_steps=100, every=1)
    p = r.pinned
    assert np.abs(r.x_true[-1, p] - r.x_true[0, p]).max() > 1e-3  # the pins do move
    assert np.array_equal(r.x[:, p], r.x_true[:, p])  # and the decode puts them exactly
    other = write_dummy_dataset(tmp_path / "o", [family_scenes(1)[0].replace(spacing=0.03)])
    with pytest.raises(FamilyError, match="spacing is 0.03, not 0.025"):
        rollout(model, other.read_scene(0), n_steps=10)


def test_stability_run_checks_without_the_truth(trained, fam):
    from swatch.factory.shards import Dataset
    from swatch.rollout.models import load_rollout_model
    from swatch.rollout.stability import energy_bound, stability_run, truth_energy

    model = load_rollout_model(trained.path)
    sd = Dataset(fam.path).read_scene(6)
    ref = truth_energy(sd.scene, 400)
    assert ref["min"] < ref["max"] and "projected" not in ref
    # through the model's basis: the same states, projected; the bound holds both ranges
    both = truth_energy(sd.scene, 400, model=model)
    assert {k: both[k] for k in ref} == ref
    p = both["projected"]
    assert np.isfinite([p["min"], p["max"]]).all() and p["min"] <= p["mean"] <= p["max"]
    lo, hi = energy_bound(both)
    assert lo < min(ref["min"], p["min"]) and max(ref["max"], p["max"]) < hi
    assert energy_bound(ref) == (2 * ref["min"] - ref["max"], 2 * ref["max"] - ref["min"])
    out = stability_run(model, sd, 3000, energy_every=100)
    assert out["steps"] + 10 * (out["stop_reason"] is not None) >= 10
    assert out["energy"]["every_steps"] == 100
    if out["stop_reason"] is None:
        assert out["steps"] == 3000 and np.isfinite(out["energy"]["max"])
    # an energy bound the physics itself breaks stops the run and says so
    tight = stability_run(model, sd, 3000, energy_every=100, energy_bound=(0.0, 0.0))
    assert tight["stop_reason"] in ("energy", "stretch", "nonfinite")


def test_stability_without_the_truth_records_each_scene_in_either_energy_mode(
        trained, fam, tmp_path):
    """`swatch stability`: the long checks on every chosen scene; the energy either bounds
    the run or, with --no-energy-bound, is only recorded; the two modes are separate records
    (their fingerprints differ), never mixed."""
    from swatch.cli.stability import main

    base = [str(trained.path), "--dataset", str(fam.path), "--steps", "400", "--scenes", "0",
            "1", "--energy-steps", "200", "--energy-every", "50", "--no-progress"]
    out = tmp_path / "free"
    assert main(base + ["--out", str(out), "--no-energy-bound"]) == 0
    free = json.loads((out / "stability.json").read_text())
    assert free["settings"]["energy_bounded"] is False
    recs = {r["scene"]: r for r in free["results"]}
    assert sorted(recs) == [0, 1]
    for r in recs.values():
        assert r["stop_reason"] != "energy"  # recorded, never the reason it stopped
        lo, hi = r["energy_bound"]
        t, tp = r["truth_energy"], r["truth_energy"]["projected"]
        assert lo < min(t["min"], tp["min"]) and max(t["max"], tp["max"]) < hi
        assert r["energy"]["every_steps"] == 50
        if r["stop_reason"] is None:
            assert r["steps"] == 400 and np.isfinite(r["energy"]["max"]) and r["held"]
    before = sorted(p.stat().st_mtime_ns for p in (out / "records").rglob("*.json"))
    assert main(base + ["--out", str(out), "--no-energy-bound"]) == 0  # reused, not rerun
    assert sorted(p.stat().st_mtime_ns for p in (out / "records").rglob("*.json")) == before
    bounded = tmp_path / "bounded"
    assert main(base + ["--out", str(bounded)]) == 0
    for r in json.loads((bounded / "stability.json").read_text())["results"]:
        f = recs[r["scene"]]
        lo, hi = r["energy_bound"]
        assert [lo, hi] == f["energy_bound"]  # the same physics range, the same bound
        left = not (lo <= f["energy"]["min"] and f["energy"]["max"] <= hi)
        if r["stop_reason"] == "energy":  # the same trajectory, stopped where it left
            assert left and r["steps"] < f["steps"]
        else:
            assert r["steps"] == f["steps"] and r["stop_reason"] == f["stop_reason"]
            assert not left


if __name__ == "__main__":
    from mpi4py import MPI

    result = compare_bases(MPI.COMM_WORLD, sys.argv[1])
    if MPI.COMM_WORLD.Get_rank() == 0:
        print("RESULT " + json.dumps(result), flush=True)


def test_evaluate_runs_it_on_its_family_and_refuses_another_before_any_work(trained, fam,
                                                                              tmp_path, capsys):
    """`swatch evaluate` rolls a subspace model out beside the physics on its own family's
    scenes; on a dataset of another family it names the method and the scene and writes
    nothing, instead of failing a rank mid-run."""
    code, err = swatch(capsys, "evaluate", str(trained.path), "physics", "--dataset",
                       str(fam.path), "--split", "all", "--max-scenes", "2", "--steps", "60",
                       "--long", "0", "--out", str(tmp_path / "ev"), "--no-progress")
    assert code == 0, err
    doc = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    mine = [r for r in doc["results"] if r["method"] == trained.path.name]
    assert len(mine) == 2 and all(r["stable_steps"] == 60 for r in mine)
    assert all(r["timing"]["speedup"] > 0 for r in mine)
    other = write_dummy_dataset(tmp_path / "o", [family_scenes(1)[0].replace(rows=8)])
    code, err = swatch(capsys, "evaluate", str(trained.path), "physics", "--dataset",
                       str(other.path), "--split", "all", "--steps", "60", "--long", "0",
                       "--out", str(tmp_path / "ev2"), "--no-progress")
    assert code != 0
    assert f"method {trained.path.name} does not serve scene 0" in err and "rows" in err
    assert not (tmp_path / "ev2" / "evaluation.json").exists()


# ------------------------------------------------------------------ the stability loss
def test_strain_penalty_is_zero_at_rest_and_one_at_twice_the_margin():
    """The stability loss on decoded positions: every free structural and shear spring
    (the strain band's springs between two free vertices), zero on the rest grid, exactly 1
    when the cloth is scaled by 1 + 2 m (every spring at twice the margin)."""
    import torch

    from swatch.factory import cloth
    from swatch.models.subspace.fit import free_springs, strain_penalty
    from swatch.models.subspace.strain_band import StrainBand

    family = {"rows": 6, "cols": 5, "spacing": 0.03, "pin": "two_corners"}
    I, J, rest = free_springs(family)
    pinned = cloth.pin_layout(6, 5, "two_corners")
    band = StrainBand(6, 5, 0.03, pinned, eps=0.01)
    both_free = ~pinned[band.I] & ~pinned[band.J]
    assert len(I) == int(both_free.sum()) and len(I) > 0
    np.testing.assert_allclose(np.sort(rest), np.sort(
        0.5 * (band.lo + band.hi)[both_free]), rtol=1e-12)
    grid = np.stack(np.meshgrid(np.arange(6), np.arange(5), indexing="ij"), -1).reshape(-1, 2)
    x = np.zeros((30, 3))
    x[:, 0], x[:, 2] = 0.03 * grid[:, 1], -0.03 * grid[:, 0]
    free = x[~pinned].reshape(1, -1)
    args = (torch.from_numpy(I), torch.from_numpy(J), torch.from_numpy(rest))
    assert float(strain_penalty(torch.from_numpy(free), *args, 0.01)[0]) < 1e-20
    p = strain_penalty(torch.from_numpy(1.02 * free), *args, 0.01)
    assert float(p[0]) == pytest.approx(1.0, rel=1e-9)


def test_the_stability_loss_records_its_pull_on_the_true_states(fam, tmp_path):
    """Trained with the stability loss, model.json says how much the loss pulls on the
    truth: the same mean penalty as numpy computes from the dataset's saved frames (every
    10th, free vertices in the pin frame through the model's own basis); without it nothing
    is recorded and the model trains as before; a margin outside (0, 1) is refused."""
    from swatch.factory.shards import Dataset
    from swatch.models.subspace.fit import free_springs
    from swatch.models.subspace.train import train_subspace
    from swatch.models.subspace.trajectories import read_trajectories

    params = {**SMALL, "strain_weight": 10.0, "strain_margin": 0.002}
    res = train_subspace(fam.path, tmp_path / "w", params, train_scenes=[0, 1, 2, 3],
                         val_scenes=[6], log=lambda *a: None, kind=registry.get("subspace"))
    rec = res.meta["training"]["stability"]["strain_loss"]
    est = res.estimator
    I, J, rest = free_springs(est.family_)
    pens = []
    for fs in read_trajectories(Dataset(fam.path), [0, 1, 2, 3], est.constants_):
        q = est.basis_.transform(fs.x[::10])  # the truncated state, as the loss sees it
        v = (est.basis_.mean_ + q @ est.basis_.components_).reshape(len(q), -1, 3)
        strain = np.linalg.norm(v[:, J] - v[:, I], axis=-1) / rest - 1.0
        pens.append(((np.maximum(np.abs(strain) - 0.002, 0) / 0.002) ** 2).mean(1))
    pens = np.concatenate(pens)
    assert rec["states"] == len(pens) and rec["weight"] == 10.0
    assert rec["true_penalty"] == pytest.approx(float(pens.mean()), rel=1e-3)
    assert rec["true_share_outside"] == pytest.approx(float((pens > 0).mean()))
    plain = train_subspace(fam.path, tmp_path / "p", SMALL, train_scenes=[0, 1, 2, 3],
                           val_scenes=[6], log=lambda *a: None, kind=registry.get("subspace"))
    assert plain.meta["training"]["stability"]["strain_loss"] is None
    assert plain.meta["weights"]["sha256"] != res.meta["weights"]["sha256"]
    with pytest.raises(ValueError, match="strain_margin"):
        train_subspace(fam.path, tmp_path / "bad", {**SMALL, "strain_weight": 1.0,
                                                    "strain_margin": 1.5},
                       train_scenes=[0, 1], log=lambda *a: None, kind=registry.get("subspace"))


def test_a_stop_signal_ends_training_after_an_epoch_and_the_rerun_resumes_to_the_same_model(
        fam, tmp_path):
    """A stop request (what SIGTERM or SIGUSR1 sets) ends the fit at the next epoch boundary
    with `Preempted`, its checkpoint written; the rerun resumes from it and gives the
    uninterrupted model's weights bit for bit."""
    import signal

    import torch

    from swatch.core import signals
    from swatch.factory.shards import Dataset
    from swatch.models.subspace.model import SubspaceModel
    from swatch.models.subspace.trajectories import load_family

    data = load_family(Dataset(fam.path), train=[0, 1, 2, 3], val=[6])
    whole = SubspaceModel(**SMALL).fit(data, checkpoint_dir=tmp_path / "a", log=lambda *a: None)
    signals._state["signum"] = int(signal.SIGTERM)
    try:
        with pytest.raises(signals.Preempted, match="epoch 1 of 5 done"):
            SubspaceModel(**SMALL).fit(data, checkpoint_dir=tmp_path / "b", log=lambda *a: None)
    finally:
        signals.reset()
    assert (tmp_path / "b" / "checkpoint.pt").is_file()
    said = []
    again = SubspaceModel(**SMALL).fit(data, checkpoint_dir=tmp_path / "b", log=said.append)
    assert not any("epoch 1/5" in line for line in said) and any("epoch 5/5" in line
                                                                  for line in said)
    a, b = whole.net_.state_dict(), again.net_.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
