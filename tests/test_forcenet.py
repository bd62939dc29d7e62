"""forcenet (`learn.forcenet`): learned pair forces, equal and opposite, compiled inference.

Momentum (linear and angular) is conserved to round-off by construction; the compiled
forward pass equals torch's; a network trained on clean Hookean data reproduces the true
pair law within 1% over its trained stretch range; model directories round-trip safely and
load in rollouts; training is data-parallel with the same result on 1 and 2 ranks and
resumes from its checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from swatch.factory import cloth
from swatch.factory.scene import Scene
from swatch.factory.shards import SceneData, write_dummy_dataset
from swatch.factory.solver import simulate
from swatch.models import registry
from swatch.models.forcenet import train as fnt
from swatch.models.forcenet.model import ForceNet, SceneStates, states_from_frames
from swatch.models.forcenet.states import (
    N_FAMILIES,
    N_MATERIAL,
    _pairs_cached,
    external_accel,
    material_inputs,
    noisy_states,
)
from swatch.models.store import ModelError, load_model
from swatch.rollout.engine import rollout
from swatch.rollout.models import load_rollout_model


def _sd(scene: Scene) -> SceneData:
    tr = simulate(scene)
    return SceneData(index=scene.index, scene=scene, x=tr.x.astype(np.float32),
                     v=tr.v.astype(np.float32), a_pre=tr.a_pre.astype(np.float32),
                     rest=tr.rest, pinned=tr.pinned)


#: small scenes of one family-like spread of materials (Hookean ground truth, substepped)
def hookean_scenes(n: int = 4, steps: int = 300) -> list[Scene]:
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        k = float(rng.uniform(400.0, 2000.0))
        sc = Scene(rows=7 + i % 3, cols=8, k_struct=k, k_shear=k * rng.uniform(0.3, 0.6),
                   k_bend=k * rng.uniform(0.1, 0.3), mass=0.01 * rng.uniform(0.6, 1.5),
                   spring_damping=0.002 * rng.uniform(0.2, 1.0), damping=0.5,
                   pin=("two_corners", "handle", "one_corner")[i % 3],
                   handle_amplitude=0.03, handle_frequency=3.0, perturbation=0.3,
                   n_steps=steps, save_every=10, seed=11, index=i)
        out.append(sc.replace(substeps=sc.min_substeps()))
    return out


def random_forcenet(hidden=6, depth=2, activation="tanh", scale="power", seed=0,
                    material_body=False) -> ForceNet:
    """A forcenet with random weights and plausible normalisation (no training)."""
    est = ForceNet(hidden=hidden, depth=depth, activation=activation, scale=scale,
                   material_body=material_body, seed=seed)
    est.stats_ = {"e_mean": [0.01, 0.0, -0.01], "e_std": [0.05, 0.04, 0.03],
                  "z_mean": list(material_inputs(Scene())),
                  "z_whiten": (3.0 * np.eye(N_MATERIAL)).tolist(),
                  "y_rms": 30.0}
    est.nets_ = est._new_nets()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in est.nets_.parameters():
            p.copy_(0.5 * torch.randn(p.shape, generator=g, dtype=torch.float64))
    est.history_, est.n_samples_ = [], 0
    est.n_features_in_, est.n_outputs_ = 2 + N_MATERIAL, 1
    return est


def tiny_forcenet(out) -> ForceNet:
    """A forcenet trained for one epoch on two small scenes, saved to `out` (for tests that
    need a model directory, not an accurate one)."""
    ds = write_dummy_dataset(out.parent / (out.name + "-data"),
                             hookean_scenes(2, 100), scenes_per_shard=2)
    return fnt.train_forcenet(ds, out, None, list(ds.scene_indices),
                              {"hidden": 4, "depth": 1, "epochs": 1, "batch_size": 8},
                              val_scenes=[], log=lambda *a: None, kind=registry.get("forcenet"))


# ------------------------------------------------------------------ compiled == torch
@pytest.mark.parametrize("activation,depth,scale,body", [
    ("relu", 1, "power", False), ("tanh", 2, "power", False), ("silu", 3, "none", True),
    ("relu", 2, "power", True)])
def test_compiled_forward_equals_torch(activation, depth, scale, body):
    """The numba kernel (weights copied out of the state_dict, scene constants folded in)
    gives torch's a_pre to float64 round-off on a deformed, moving, gusty-wind state."""
    est = random_forcenet(hidden=7, depth=depth, activation=activation, scale=scale,
                          material_body=body)
    sc = Scene(rows=9, cols=11, wind="gusty", wind_velocity=(1.0, 0.5, 0.0), wind_drag=0.003,
               gust_amplitude=0.5, gust_frequency=2.0, spring_damping=0.001,
               perturbation=0.3, seed=3)
    rng = np.random.default_rng(1)
    from swatch.factory.cloth import initial_positions
    x = initial_positions(sc) * rng.uniform(0.9, 1.1, (sc.n_vertices, 1))
    v = rng.normal(size=x.shape)
    a_torch = est.accel_torch(x, v, 0.37, sc)
    a_kernel = est.bind(sc, np.zeros(sc.n_vertices, bool))(x, v, 0.37)
    np.testing.assert_allclose(a_kernel, a_torch, rtol=0, atol=1e-12 * np.abs(a_torch).max())
    assert np.abs(a_torch - est.accel_torch(x, v, 0.0, sc)).max() > 0  # the gust counts


# ------------------------------------------------------------------ momentum
def test_momentum_is_conserved_to_round_off_without_external_forces():
    """No gravity, wind, pins, damping or strain limit: the total linear momentum of a
    deformed, spinning, drifting cloth stays at its start value to round-off for 600 steps
    of the rollout loop (the pair forces are equal and opposite), and so does the angular
    momentum (they are central, and symplectic Euler keeps sum x_n x v_n exactly for central
    forces); the Python loop (predictor + `Physics.step`) too."""
    from swatch.factory.cloth import initial_positions
    from swatch.factory.solver import Physics

    est = random_forcenet(hidden=5, depth=2, activation="tanh")
    with torch.no_grad():   # heads at their start: forces of the labels' scale, not e^(3 z)
        for net in est.nets_:
            for head in (net.scale_head, net.damp_head):
                head.weight.zero_()
                head.bias.zero_()
    sc = Scene(rows=8, cols=9, gravity=(0.0, 0.0, 0.0), pin="none", damping=0.0,
               spring_damping=0.0, strain_limit=0.0, wind="off", k_struct=1000.0,
               n_steps=600, save_every=10, perturbation=0.4, seed=2)
    x0 = initial_positions(sc)
    rng = np.random.default_rng(4)
    v0 = 0.3 + 2.0 * np.cross([0.0, 1.0, 0.5], x0 - x0.mean(0)) + 0.2 * rng.normal(
        size=x0.shape)
    st = est.stepper(sc, np.zeros(sc.n_vertices, bool), x0, v0, 0, chunk=60)
    xs, vs = [x0], [v0]
    for _ in range(10):
        st.run(60)
        for x, v in st.visited(60):
            xs.append(x.copy())
            vs.append(v.copy())
    ph, pred = Physics(sc), est.bind(sc, np.zeros(sc.n_vertices, bool))
    x, v = x0, v0
    for q in range(100):
        x, v = ph.step(x, v, pred(x, v, q * sc.dt), q * sc.dt)
    np.testing.assert_allclose(x, xs[100], rtol=0, atol=1e-12)   # same kernel, same loop
    X, V = np.stack(xs), np.stack(vs)
    assert np.isfinite(X).all() and np.abs(X - X[0]).max() > 0.1 * sc.width  # it moved
    m = sc.mass
    p = m * V.sum(axis=1)
    scale = m * np.abs(V).sum(axis=(1, 2)).max()
    assert np.abs(p - p[0]).max() <= 1e-12 * scale
    L = m * np.cross(X, V).sum(axis=1)
    lscale = m * (np.linalg.norm(X, axis=2) * np.linalg.norm(V, axis=2)).sum(1).max()
    assert np.abs(L - L[0]).max() <= 1e-12 * lscale
    # and the forces did act: the cloth's shape changed, not only its placement
    d0 = np.linalg.norm(X[0][1:] - X[0][:-1], axis=1)
    d1 = np.linalg.norm(X[-1][1:] - X[-1][:-1], axis=1)
    assert np.abs(d1 - d0).max() > 0.05 * sc.spacing


# ------------------------------------------------------------------ learning Hooke's law
def test_trained_on_clean_hookean_data_it_reproduces_the_pair_law_within_1pct():
    """Trained only on per-vertex a_pre sums (the pair forces are never observed), the
    network's pair force matches the solver's Hooke-plus-damping law within 1% of the
    largest true force, over the central 98% of each family's trained stretches, on every
    training material."""
    scenes = hookean_scenes()
    blocks = [states_from_frames(_sd(s)) for s in scenes]
    est = ForceNet(**HOOKE_PARAMS).fit(blocks)
    for k in range(N_FAMILIES):
        pairs = [_pairs_cached(b.scene) for b in blocks]
        es = np.concatenate([(np.linalg.norm(b.x[:, p.j[k]] - b.x[:, p.i[k]], axis=2)
                              / p.rest[k] - 1.0).ravel() for b, p in zip(blocks, pairs,
                                                                          strict=True)])
        lo, hi = np.percentile(es, [1, 99])
        e = np.linspace(lo, hi, 101)
        for sc in scenes:
            for s in (0.0, 0.05):
                ft = fnt.true_pair_force(sc, k, e, np.full_like(e, s))
                fp = est.pair_force(k, e, np.full_like(e, s), sc)
                err = np.abs(fp - ft).max() / np.abs(ft).max()
                assert err <= 0.01, (cloth.FAMILIES[k], sc.index, s, err)


HOOKE_PARAMS = {"hidden": 8, "depth": 1}


# ------------------------------------------------------------------ store and rollout
def test_model_directory_round_trips_and_loads_in_rollouts(tmp_path):
    est = tiny_forcenet(tmp_path / "fn")
    meta = json.loads((tmp_path / "fn" / "model.json").read_text())
    assert meta["kind"] == "forcenet" and meta["weights"]["file"] == "weights.pt"
    assert set(meta["learned_exponents"]) == {"structural", "shear", "bending"}
    back = load_model(tmp_path / "fn").estimator
    model = load_rollout_model(tmp_path / "fn")
    assert isinstance(model, ForceNet) and model.kind == "forcenet"
    sc = hookean_scenes(1)[0]
    sd = _sd(sc)
    x, v = np.asarray(sd.x[3], np.float64), np.asarray(sd.v[3], np.float64)
    np.testing.assert_array_equal(back.bind(sc, sd.pinned)(x, v, 0.03),
                                  est.bind(sc, sd.pinned)(x, v, 0.03))
    a = rollout(model, sd, n_steps=80, every=20)
    b = rollout(model, sd, n_steps=80, every=20, use_compiled=False)
    np.testing.assert_array_equal(a.x, b.x)   # the same kernel on both paths
    assert a.model["kind"] == "forcenet" and a.stable_steps == b.stable_steps


def test_altered_or_pickled_weights_are_refused(tmp_path):
    tiny_forcenet(tmp_path / "fn")
    w = tmp_path / "fn" / "weights.pt"
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="sha256|CRC|corrupt"):
        load_model(tmp_path / "fn")
    import pickle
    w.write_bytes(pickle.dumps({"nets.x": 1}))
    with pytest.raises(ModelError, match="pickle"):
        load_model(tmp_path / "fn")


def test_hyper_parameters_are_checked_before_any_work():
    for bad in ({"activation": "gelu"}, {"scale": "log"}, {"depth": 0}, {"lbfgs": -1}):
        with pytest.raises(ValueError, match="forcenet"):
            ForceNet(**bad).fit([])


def test_a_killed_run_resumes_from_its_checkpoint_bit_identically(tmp_path):
    blocks = [states_from_frames(_sd(s)) for s in hookean_scenes(2, 100)]
    params = {"hidden": 4, "depth": 1, "epochs": 3, "batch_size": 4}
    whole = ForceNet(**params).fit(blocks)

    class Killed(Exception):
        pass

    def die(epoch, mse):
        if epoch == 1:
            raise Killed

    with pytest.raises(Killed):
        ForceNet(**params).fit(blocks, checkpoint_dir=tmp_path, on_epoch=die)
    resumed = ForceNet(**params).fit(blocks, checkpoint_dir=tmp_path)
    for a, b in zip(whole.nets_.parameters(), resumed.nets_.parameters(), strict=True):
        assert torch.equal(a, b)
    assert resumed.history_ == whole.history_


def test_a_stop_signal_ends_training_after_an_epoch_and_the_rerun_resumes(tmp_path):
    """A stop request (what SIGTERM or SIGUSR1 sets) ends the fit at the next epoch boundary
    with `Preempted`, the checkpoint written; the rerun gives the uninterrupted weights."""
    import signal

    from swatch.core import signals

    blocks = [states_from_frames(_sd(s)) for s in hookean_scenes(2, 100)]
    params = {"hidden": 4, "depth": 1, "epochs": 3, "batch_size": 4}
    whole = ForceNet(**params).fit(blocks)
    signals._state["signum"] = int(signal.SIGTERM)
    try:
        with pytest.raises(signals.Preempted, match="epoch 1 of 3 done"):
            ForceNet(**params).fit(blocks, checkpoint_dir=tmp_path)
    finally:
        signals.reset()
    resumed = ForceNet(**params).fit(blocks, checkpoint_dir=tmp_path)
    for a, b in zip(whole.nets_.parameters(), resumed.nets_.parameters(), strict=True):
        assert torch.equal(a, b)


def test_noise_copies_are_labelled_by_the_physics():
    from swatch.factory.solver import Physics
    sc = hookean_scenes(1, 100)[0]
    sd = _sd(sc)
    st = states_from_frames(sd, frame_stride=5)
    nz = noisy_states(st, sd.pinned, 0.02, 2, seed=3)
    assert nz.n == 2 * st.n and nz.source == "noise"
    assert np.array_equal(nz.x[0][sd.pinned], st.x[0][sd.pinned])
    moved = np.abs(nz.x[0] - st.x[0]).max() / sc.spacing
    assert 0.01 < moved < 0.2
    ph = Physics(sc)
    want = ph.accel_pre(nz.x[3], nz.v[3], nz.t[3]) - external_accel(sc, nz.v[3], nz.t[3])
    np.testing.assert_array_equal(nz.y[3], want)


# ------------------------------------------------------------------ data parallel
@pytest.mark.mpi(min_size=2)
def test_two_ranks_train_the_same_network_as_one():
    """Ranks hold disjoint scenes; the global batches are the same states for any rank
    count, so 2 ranks end within float round-off of 1 rank (summation order only)."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    blocks = [states_from_frames(_sd(s)) for s in hookean_scenes(3, 100)]
    params = {"hidden": 4, "depth": 2, "epochs": 2, "batch_size": 6, "lbfgs": 3}
    mine = blocks[comm.Get_rank()::comm.Get_size()]
    par = ForceNet(**params).fit(mine, comm)
    ser = ForceNet(**params).fit(blocks) if comm.Get_rank() == 0 else None
    if comm.Get_rank() == 0:
        for key, val in ser.stats_.items():   # sums in another order: round-off only
            np.testing.assert_allclose(par.stats_[key], val, rtol=1e-9,
                                       atol=1e-12 * np.abs(np.asarray(val)).max())
        # the weights agree to round-off amplified by L-BFGS in the directions the data
        # barely determine (seen on an AMD EPYC machine: 1.6e-6 on one weight of 2e-3, a
        # 7-weight output layer, while the laws agreed to 6e-9): scaled by the network's
        # largest weight, not each layer's; the laws below are the tight check
        scale = max(float(p.detach().abs().max()) for p in ser.nets_.parameters())
        for a, b in zip(par.nets_.parameters(), ser.nets_.parameters(), strict=True):
            np.testing.assert_allclose(a.detach().numpy(), b.detach().numpy(), rtol=1e-6,
                                       atol=1e-5 * scale)
        for blk in blocks:   # and the laws they give agree to round-off
            for f in (0, blk.n - 1):
                ref = ser.accel_torch(blk.x[f], blk.v[f], blk.t[f], blk.scene)
                np.testing.assert_allclose(par.accel_torch(blk.x[f], blk.v[f], blk.t[f],
                                                           blk.scene), ref, rtol=0,
                                           atol=1e-8 * np.abs(ref).max())


def test_states_blocks_carry_spring_labels():
    sc = hookean_scenes(1, 100)[0].replace(wind="gusty", wind_velocity=(1.0, 0.0, 0.0),
                                           wind_drag=0.001, gust_amplitude=0.5,
                                           gust_frequency=1.0)
    sd = _sd(sc)
    st = states_from_frames(sd)
    assert isinstance(st, SceneStates) and st.n == sd.x.shape[0]
    law = fnt.true_pair_force  # the spring part is what remains of a_pre
    del law
    full = st.y + external_accel(sc, st.v, st.t)
    np.testing.assert_allclose(full, sd.a_pre, rtol=0, atol=1e-4 * np.abs(sd.a_pre).max())


# ------------------------------------------------------------------ the command line
def test_cli_trains_on_two_ranks_with_dagger_and_rolls_out(tmp_path):
    """`swatch train forcenet DATASET` on 2 ranks (data-parallel), one DAgger round, then
    `swatch rollout` of the model directory: metrics with stable steps and a cost."""
    from mpirun import run_swatch

    ds = write_dummy_dataset(tmp_path / "ds", hookean_scenes(3, 100), scenes_per_shard=2)
    out = tmp_path / "fn"
    proc = run_swatch(2, "train", "forcenet", str(ds.path), "--out", str(out),
                      "--hidden", "4", "--depth", "1", "--epochs", "2", "--calibrate", "2",
                      "--dagger", "1", "--dagger-steps", "60", "--dagger-every", "20",
                      timeout=400)
    assert "dagger final" in proc.stdout
    meta = json.loads((out / "model.json").read_text())
    assert meta["kind"] == "forcenet" and meta["training"]["ranks"] == 2
    assert meta["params"]["calibrate"] == 2 and len(meta["dagger"]["rounds"]) == 1
    assert set(meta["splits"]) >= {"train", "val", "test"}
    run_swatch(0, "rollout", str(out), "--dataset", str(ds.path), "--scene", "0", "--steps",
               "50", "--out", str(tmp_path / "ro"), "--no-vtk", timeout=200)
    rec = json.loads((tmp_path / "ro" / "metrics.json").read_text())
    assert rec["scenes"][0]["model"]["kind"] == "forcenet"
    assert rec["scenes"][0]["cost"] > 0


@pytest.mark.parametrize("args,msg", [
    (["forcenet", "--scale", "cube"], "is not one of ['power', 'none']"),
    (["mlp", "--calibrate", "2"], "--calibrate is not an option of mlp (forcenet has it)"),
    (["forcenet", "--frame-stride", "0"], "must be >= 1"),
])
def test_bad_forcenet_options_get_one_line(tmp_path, capsys, args, msg):
    """Refused before any work, with one line (`swatch.cli.main`, in process)."""
    from swatch.cli import main

    ds = write_dummy_dataset(tmp_path / "ds", hookean_scenes(1, 20), scenes_per_shard=1)
    try:
        rc = main(["train", args[0], str(ds.path), "--out", str(tmp_path / "m"), *args[1:]])
    except SystemExit as exc:   # argparse's usage error
        rc = exc.code
    err = capsys.readouterr().err
    assert rc != 0 and "Traceback" not in err and msg in err
    assert not (tmp_path / "m" / "model.json").exists()


def test_a_feature_directory_needs_its_dataset(tmp_path, capsys):
    from swatch.cli import main

    (tmp_path / "notdata").mkdir()
    rc = main(["train", "forcenet", str(tmp_path / "notdata"), "--out",
               str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert rc == 1 and "is not a dataset" in err and len(err.strip().splitlines()) == 1


def test_forcenet_follows_estimator_conventions():
    """`__init__` stores hyper-parameters only, `fit` returns self, learned state ends in
    `_`, the communicator is an argument, never stored."""
    blocks = [states_from_frames(_sd(s)) for s in hookean_scenes(2, 40)]
    est = ForceNet(hidden=4, epochs=1, calibrate=1)
    before = dict(vars(est))
    assert set(before) == set(est.get_params())
    assert est.fit(blocks) is est
    learned = set(vars(est)) - set(before)
    assert learned and all(k.endswith("_") for k in learned), learned
    assert not any("comm" in k for k in vars(est))
