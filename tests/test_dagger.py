"""DAgger: the model's own drifted states, labelled exactly by the physics, retrain it; every
round's stable_steps and errors land in model.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from factory.scene import Scene
from factory.shards import write_dummy_dataset
from factory.solver import Physics
from learn.featfiles import FeatureData
from learn.store import load_model
from rollout.dagger import collect_states, run_dagger, visited_rows
from rollout.engine import rollout
from rollout.models import LearnedModel


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from learn.dataset import run_pass
    from learn.train import train_model
    from swatch.mpi import world

    tmp = tmp_path_factory.mktemp("dagger")
    scenes = [Scene(rows=6, cols=7, n_steps=200, save_every=5, perturbation=0.3, seed=4,
                    k_struct=600.0 + 80 * i) for i in range(3)]
    ds = write_dummy_dataset(tmp / "ds", scenes, scenes_per_shard=3)
    run_pass(ds.path, tmp / "feats", world(), set_name="study-k3b3",
             split_fractions={"train": 1.0, "val": 0.0, "test": 0.0})
    train_model(tmp / "feats", "linear", {"alpha": 1e-3}, tmp / "model", None,
                log=lambda *a: None)
    return tmp, ds


def test_visited_states_are_labelled_by_the_physics(trained):
    tmp, ds = trained
    model = LearnedModel(load_model(tmp / "model"))
    sd = ds.read_scene(1)
    res = rollout(model, sd, 0, 120, every=10)
    frames = collect_states(res, drift=0.0, max_states=4)
    assert 0 < len(frames) <= 4 and all(res.steps[k] > 0 for k in frames)
    X, Y, sc, fr, vx = visited_rows(model, sd, res, frames)
    free = ~sd.pinned
    assert X.shape == (len(frames) * free.sum(), model.feature_set.n_features)
    assert (sc == 1).all() and (fr < 0).all()
    ph = Physics(sd.scene)
    k = frames[-1]
    step = int(res.steps[k])
    want = ph.accel_pre(res.x[k], res.v[k], step * sd.scene.dt)[free]
    np.testing.assert_allclose(Y[-free.sum():], want, rtol=1e-6, atol=1e-4)
    np.testing.assert_array_equal(fr[-free.sum():], -step)
    np.testing.assert_array_equal(
        X[-free.sum():], model.feature_set.compute(res.x[k], res.v[k], sd.scene,
                                                   sd.pinned)[free])


def test_run_dagger_records_rounds(trained):
    tmp, ds = trained
    before = LearnedModel(load_model(tmp / "model"))
    base = [rollout(before, ds.read_scene(i), 0, 150, every=0, keep_frames=False).stable_steps
            for i in ds.scene_indices]
    rec = run_dagger(tmp / "model", tmp / "feats", ds, rounds=2, comm=None, steps=150,
                     drift=1e-4, collect_every=10, max_states=5, log=lambda *a: None)
    doc = json.loads((tmp / "model" / "model.json").read_text())
    assert doc["dagger"] == json.loads(json.dumps(rec))
    rounds = doc["dagger"]["rounds"]
    assert len(rounds) >= 1
    # round 0 evaluates the model as trained: the same stable_steps as an independent rollout
    assert [r["stable_steps"] for r in rounds[0]["rollouts"]] == base
    assert rounds[0]["rows_added"] > 0
    for r in rounds:
        assert {"stable_median", "stable_min", "rel_rmse_100_median"} <= set(r)
    assert "final" in doc["dagger"] and len(doc["dagger"]["final"]["rollouts"]) == 3
    # the retrained model saw the original rows plus every round's relabelled rows
    agg = FeatureData(doc["dagger"]["features"])
    orig = FeatureData(tmp / "feats")
    added = sum(r["rows_added"] for r in rounds)
    assert agg.meta["counts"]["train"] == orig.meta["counts"]["train"] + added
    assert doc["training"]["rows"] == agg.meta["counts"]["train"]
    assert doc["training_checksum"] == agg.checksum != orig.checksum
    ids = agg.load_ids("train")
    assert (ids["frame"] < 0).sum() == added
