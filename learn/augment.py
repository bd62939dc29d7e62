"""Noise injection with exact labels: perturbed training states labelled by the physics.

Error accumulation in a learned rollout drives the state off the training distribution. The
remedy: train also on states perturbed by Gaussian noise (sigma as a fraction of the cloth's rest
spacing h, on the positions of free vertices; pinned vertices keep their script), and label them
by RECOMPUTING the target with the solver at the noisy state (`Physics.accel_pre` is exact at
any state), not by an approximate correction of the clean label.

Which states: exactly the train-split (scene, frame, vertex) rows of the feature directory
(read from its id columns), so the extra rows mirror the clean ones (`copies` noisy draws per
state, optionally every `frame_stride`-th frame). Work is split by scene, round-robin over the
sorted scene ids; each state's noise comes from default_rng([seed, scene, frame, copy]), so the
rows produced do not depend on the rank count (only which rank holds them).

`pushforward_rows` does the same for the states a model reaches when it is rolled a few steps
from the train states (unrolled / pushforward training, without backpropagating through the
unroll): the physics labels them, so the model learns to undo its own drift.
"""

from __future__ import annotations

import numpy as np

from learn.features import parse_target


def _train_states(feats, comm) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """scene -> (sorted frames, sorted vertices) of the train rows, identical on every rank."""
    ids = feats.load_ids("train", comm=comm)
    scene, frame, vertex = (ids[k].astype(np.int64) for k in ("scene", "frame", "vertex"))
    local = {}
    for s in np.unique(scene):
        m = scene == s
        local[int(s)] = (np.unique(frame[m]), np.unique(vertex[m]))
    parts = [local] if comm is None else comm.allgather(local)
    merged: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for p in parts:
        for s, (f, v) in p.items():
            if s in merged:
                f = np.union1d(merged[s][0], f)
                v = np.union1d(merged[s][1], v)
            merged[s] = (f, v)
    return dict(sorted(merged.items()))


def _train_frames(dataset, feats, comm, frame_stride: int):
    """This rank's share of the train states: (scene data, physics, free mask, train
    vertices, frame, x, v, t) per stored frame (every `frame_stride`-th), states in float64.

    Scenes are split round-robin by rank over the train scenes known on every rank, so the
    rows do not depend on which rank holds which feature rows.
    """
    from factory.solver import Physics

    if isinstance(dataset, str | bytes) or hasattr(dataset, "__fspath__"):
        from factory.shards import Dataset

        dataset = Dataset(dataset)
    feats.require_source(dataset)
    states = _train_states(feats, comm)
    missing = sorted(set(states) - set(int(i) for i in dataset.scene_indices))
    if missing:
        raise ValueError(f"dataset {dataset.path} lacks train scenes {missing[:8]} of the "
                         f"feature directory {feats.path}: pass the dataset it was built from")
    rank, size = (0, 1) if comm is None else (comm.Get_rank(), comm.Get_size())
    for s in list(states)[rank::size]:
        sd = dataset.read_scene(s)
        scene, frames, verts = sd.scene, states[s][0][::int(frame_stride)], states[s][1]
        ph = Physics(scene)
        free = ~np.asarray(sd.pinned, bool)
        for f in frames:
            t = float(f) * scene.save_every * scene.dt
            yield (sd, ph, free, verts, int(f), np.asarray(sd.x[f], np.float64),
                   np.asarray(sd.v[f], np.float64), t)


def exact_labels(physics, target: str, scene, x: np.ndarray, v: np.ndarray, t: float
                 ) -> np.ndarray:
    """The target `(V, 3)` at state (x, v, t), computed by the solver."""
    tg = parse_target(target)
    a = physics.accel_pre(x, v, t)
    if tg.kind == "a_pre":
        return a
    if tg.kind == "a_post":
        return a - scene.damping * v
    xs, vs = x, v
    for k in range(tg.K):
        if k:
            a = physics.accel_pre(xs, vs, t + k * scene.dt)
        xs, vs = physics.step(xs, vs, a, t + k * scene.dt)
    return vs - v


def noisy_rows(dataset, feats, sigma: float, comm=None, copies: int = 1, frame_stride: int = 1,
               seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Extra (X, Y) float32 rows for this rank: noisy train states, labels by the physics.

    `dataset` is a `factory.shards.Dataset` (or its path), `feats` a `FeatureData`.
    """

    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"noise sigma must be a finite fraction of the spacing >= 0, "
                         f"got {sigma!r}")
    if int(copies) < 1 or int(frame_stride) < 1:
        raise ValueError(f"copies and frame_stride must be >= 1, got {copies}, {frame_stride}")
    fs, target = feats.feature_set, feats.target
    Xs, Ys = [], []
    for sd, ph, free, verts, f, x0, v0, t in _train_frames(dataset, feats, comm, frame_stride):
        scene = sd.scene
        for c in range(int(copies)):
            rng = np.random.default_rng([int(seed), int(sd.index), f, c])
            x = x0.copy()
            x[free] += sigma * scene.spacing * rng.standard_normal((int(free.sum()), 3))
            y = exact_labels(ph, target, scene, x, v0, t)
            X = fs.compute(x, v0, scene, sd.pinned, t=t)
            Xs.append(np.asarray(X[verts], np.float32))
            Ys.append(np.asarray(y[verts], np.float32))
    if not Xs:
        return np.zeros((0, fs.n_features), np.float32), np.zeros((0, 3), np.float32)
    return np.concatenate(Xs), np.concatenate(Ys)


def pushforward_rows(dataset, feats, model, steps: int, comm=None, frame_stride: int = 1
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Rows at the states the MODEL reaches when rolled `steps` solver steps from train states.

    The pushforward trick without gradients through the unroll: each train (scene, frame)
    state is stepped with the model's predicted a_pre on free vertices (pins follow their
    script, the solver's integrator, damping and strain limit apply), and every visited state
    1..steps becomes a row whose label is recomputed exactly by the physics, so the model learns
    to correct the drift its own errors cause. Rollouts that go non-finite are dropped there.
    Targets a_pre and a_post only (dv_K models step K solver steps at once).
    """

    tg = parse_target(feats.target)
    if tg.kind == "dv":
        raise ValueError(f"pushforward training needs a per-step target (a_pre or a_post), "
                         f"the features have {feats.target}")
    if int(steps) < 1 or int(frame_stride) < 1:
        raise ValueError(f"pushforward steps and frame_stride must be >= 1, got {steps}, "
                         f"{frame_stride}")
    fs = feats.feature_set
    Xs, Ys = [], []
    for sd, ph, free, verts, _, x, v, t in _train_frames(dataset, feats, comm, frame_stride):
        scene = sd.scene
        for _ in range(int(steps)):
            a = ph.accel_pre(x, v, t)  # pinned rows: unused by the integrator
            pred = model.predict(fs.compute(x, v, scene, sd.pinned, t=t)[free])
            a[free] = pred + (scene.damping * v[free] if tg.kind == "a_post" else 0.0)
            x, v = ph.step(x, v, a, t)
            t += scene.dt
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
                break
            Xs.append(np.asarray(fs.compute(x, v, scene, sd.pinned, t=t)[verts],
                                  np.float32))
            Ys.append(np.asarray(exact_labels(ph, tg.name, scene, x, v, t)[verts],
                                 np.float32))
    if not Xs:
        return np.zeros((0, fs.n_features), np.float32), np.zeros((0, 3), np.float32)
    return np.concatenate(Xs), np.concatenate(Ys)
