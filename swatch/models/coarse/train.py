"""Fitting the coarse model on a dataset's train split: exact least squares, rank-count
independent.

Targets come from the restricted trajectories: every used frame of a train scene is mapped to
the coarse grid with the down map (`Grid.down`: the fine state at the coarse rest points),
`xc = D x`, `vc = D v`. The restricted trajectory's acceleration is `D (a_pre - c v)` (the down
map is linear; c the global damping, the same on both grids), and the coarse sheet's own is
`a_pre_c(xc, vc, t) - c vc`, so what the coarse physics lacks to reproduce it is

    r = D a_pre - a_pre_c(D x, D v, t)     at every free coarse vertex,

the per-vertex sum the pair correction is fitted to (`pairs.design`), each scene weighted by
1 / (its labels' mean square + g^2) as forcenet weights them. The lift is fitted on the same
frames against their own restriction (`lift.LiftData.normal_equations`).

Rank-count independence: each rank reduces whole scenes to their normal equations (BLAS on one
thread); the per-scene sums are gathered and added in scene-index order, so 1 or N ranks give
the same bits. The knots are quantiles of every train scene's coarse stretches, gathered
the same way.

Preemption: a scene's normal equations are the unit (the trajectory target's take about 20 s
each). With a checkpoint directory each is kept there as it is made (`eqs-<scene>.npz`, with a
fingerprint of the knots and options it was made with), every rank stops at the same scene
boundary on SIGTERM/SIGUSR1 (`signals.agreed`), and a rerun reuses the kept equations.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from swatch.factory.solver import Physics
from swatch.models.coarse import pairs as pl
from swatch.models.coarse.lift import LiftData, solve_lift, solve_ridge
from swatch.models.coarse.model import CoarseNet

#: stretches kept per family and scene for the knots (an even stride over all of them)
KNOT_SAMPLES = 4096
G_SQUARED = 9.81 ** 2


class Restricted:
    """One train scene's frames on the coarse grid: states, residual targets, the pairs."""

    def __init__(self, est: CoarseNet, sd, frame_stride: int):
        scene = sd.scene
        self.index = int(sd.index)
        sc, grid, stride = est.coarse(scene)
        self.sc, self.grid, self.stride = sc, grid, stride
        self.target, self.save_every, self.dt = est.target, scene.save_every, scene.dt
        self.pairs = pl.ScenePairs.of(sc)
        ph = Physics(sc, validate=False)
        self.free = ~np.asarray(ph.pinned, bool)
        frames = range(0, sd.n_frames, int(frame_stride))
        self.frames = list(frames)
        self.xnext = [grid.down(np.asarray(sd.x[f + 1], np.float64))
                      if f + 1 < sd.n_frames and est.target == "trajectory" else None
                      for f in frames]
        self.t = [f * scene.save_every * scene.dt for f in frames]
        a = np.asarray(sd.a_pre, np.float64)
        self.weight = 1.0 / (float(np.mean(a[::int(frame_stride)] ** 2)) + G_SQUARED)
        if est.restrict == "average":  # each coarse vertex: the mean over its patch
            Bt = grid.up_matrix().T.tocsr()
            norm = np.asarray(Bt.sum(axis=1)).reshape(-1, 1)

            def restrict(af):
                return (Bt @ af) / norm
        else:
            restrict = grid.down
        self.xc, self.vc, self.r = [], [], []
        for f, t in zip(frames, self.t, strict=True):
            xc = grid.down(np.asarray(sd.x[f], np.float64))
            vc = grid.down(np.asarray(sd.v[f], np.float64))
            self.xc.append(xc)
            self.vc.append(vc)
            self.r.append(restrict(a[f]) - ph.accel_pre(xc, vc, t))
        self.lift_eq = None
        if est.lift == "learned":
            data = LiftData(grid, sd.pinned)
            G, b, yy, rows = 0.0, 0.0, 0.0, 0.0
            for f in frames:
                xf = np.asarray(sd.x[f], np.float64)
                g_f, b_f, n_f = data.normal_equations(xf)
                res = (xf - grid.up(grid.down(xf)))[data.learns]
                G, b, yy, rows = G + g_f, b + b_f, yy + float((res * res).sum()), rows + n_f
            self.lift_eq = (G, b, yy, rows)

    def stretches(self) -> list[np.ndarray]:
        """A sample of each family's coarse stretches over the used frames."""
        out = []
        for k in range(pl.N_FAMILIES):
            e = np.concatenate([pl.pair_geometry(self.pairs, k, x, v)[0]
                                for x, v in zip(self.xc, self.vc, strict=True)])
            out.append(e[::max(1, e.size // KNOT_SAMPLES)])
        return out

    def normal_equations(self, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(G, b, y'y) of the pair law over this scene's free coarse vertices, weighted."""
        if self.target == "trajectory":
            from swatch.models.coarse.shoot import trajectory_equations

            return trajectory_equations(self, knots, self.stride, self.save_every)
        G, b, yy = 0.0, 0.0, 0.0
        for x, v, r in zip(self.xc, self.vc, self.r, strict=True):
            X = pl.design(self.pairs, self.sc, x, v, knots)[self.free]
            X = X.reshape(-1, X.shape[-1])
            y = r[self.free].reshape(-1)
            G, b, yy = G + X.T @ X, b + X.T @ y, yy + float(y @ y)
        w = self.weight
        return w * G, w * b, w * yy


def _gather(comm, items: list) -> list:
    """Every rank's (index, ...) items, sorted by scene index (the order of every sum)."""
    allitems = items if comm is None else sum(comm.allgather(items), [])
    return sorted(allitems, key=lambda it: it[0])


def fit_coarse(est: CoarseNet, scenes, comm=None, frame_stride: int = 1,
               checkpoint_dir: str | Path | None = None) -> dict:
    """Fit `est` on this rank's train scenes (SceneData, an iterable); collective. Returns
    what model.json records of the fit (scenes, rows, explained fractions). BLAS runs on one
    thread throughout, the solves included: a threaded solve splits its sums by thread
    count, and a serial run then differs from 1-thread MPI ranks in the last bits.
    `checkpoint_dir`: where each scene's equations are kept for a rerun after a stop."""
    est._check()
    with threadpool_limits(1, user_api="blas"):
        return _fit(est, scenes, comm, frame_stride,
                    None if checkpoint_dir is None else Path(checkpoint_dir))


def _fingerprint(est: CoarseNet, knots: np.ndarray, frame_stride: int) -> str:
    what = repr((est.get_params(), int(frame_stride))).encode() + knots.tobytes()
    return hashlib.sha256(what).hexdigest()


def _scene_equations(d: Restricted, knots: np.ndarray, ckpt: Path | None, fp: str) -> tuple:
    """(index, G, b, y'y, lift equations) of one scene, the pair law's read back from `ckpt`
    if kept there with the same fingerprint, else made (and kept). The lift's equations are
    cheap and already made with the scene (`Restricted`), so they are not kept."""
    path = None if ckpt is None else ckpt / f"eqs-{d.index:06d}.npz"
    if path is not None and path.exists():
        with np.load(path) as z:
            if str(z["fingerprint"]) == fp:
                return d.index, z["G"], z["b"], float(z["yy"]), d.lift_eq
    G, b, yy = d.normal_equations(knots)
    if path is not None:
        from swatch.core.atomic import write_bytes_atomic
        from swatch.models.weights import encode

        write_bytes_atomic(path, encode("npz", {"fingerprint": np.array(fp), "G": G, "b": b,
                                                "yy": np.float64(yy)}))
    return d.index, G, b, yy, d.lift_eq


def _all_equations(data: list, knots: np.ndarray, comm, ckpt: Path | None, fp: str) -> list:
    """Every scene's equations, in scene-index order on every rank; stops every rank at the
    same scene boundary on a stop signal (each rank's k-th scene is one lockstep unit)."""
    from swatch.core import signals

    n = len(data) if comm is None else max(comm.allgather(len(data)))
    out = []
    for k in range(n):
        if k < len(data):
            out.append(_scene_equations(data[k], knots, ckpt, fp))
        sig = signals.agreed(comm)
        if sig and k + 1 < n:
            kept = f", their equations kept in {ckpt} for the rerun" if ckpt else ""
            raise signals.Preempted(f"coarse fit: {k + 1} of {n} scenes per rank done{kept}",
                                    sig)
    return _gather(comm, out)


def _fit(est: CoarseNet, scenes, comm, frame_stride: int, ckpt: Path | None) -> dict:
    W = int(est.hidden)
    data = [Restricted(est, sd, frame_stride) for sd in scenes]
    samples = _gather(comm, [(d.index, d.stretches()) for d in data])
    if not samples:
        raise ValueError("coarse fit: no train scenes on any rank")
    knots = np.stack([pl.knots_from(np.concatenate([s[1][k] for s in samples]), W)
                      for k in range(pl.N_FAMILIES)])
    eqs = _all_equations(data, knots, comm, ckpt, _fingerprint(est, knots, frame_stride))
    G = sum(e[1] for e in eqs)
    b = sum(e[2] for e in eqs)
    yy = sum(e[3] for e in eqs)
    theta = solve_ridge(G, b, est.alpha) if est.forces else np.zeros(b.shape)
    sse = yy - 2 * theta @ b + theta @ G @ theta
    info = {"scenes": [int(e[0]) for e in eqs], "n_pair_weights": int(theta.size),
            "residual_explained_train": float(1.0 - sse / yy) if yy > 0 else None}
    lift = None
    if est.lift == "learned":
        Gl = sum(e[4][0] for e in eqs)
        bl = sum(e[4][1] for e in eqs)
        yl = sum(e[4][2] for e in eqs)
        lift = solve_lift(Gl, bl, est.lift_alpha)
        w = lift.reshape(Gl.shape[0], -1)
        sse = yl - 2 * float((w * bl).sum()) + float(np.einsum("ci,cij,cj->", w, Gl, w))
        info["lift_rows"] = int(sum(e[4][3] for e in eqs))
        info["lift_explained_train"] = float(1.0 - sse / yl) if yl > 0 else None
    est.set_weights(knots, theta, lift)
    return info
