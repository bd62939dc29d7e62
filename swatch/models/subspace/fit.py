"""How `SubspaceModel` trains (a mixin): its basis, the reduced trajectories and their
statistics, the windows of unrolled model steps, the epochs (data-parallel like every torch
model here, `swatch.learn.torchfit`), the val rollouts in the reduced space and DAgger's
further epochs. See `model.py` for the model and the schedule's reasons."""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from swatch.core import signals
from swatch.factory import cloth
from swatch.learn.ordered import ordered_sum
from swatch.learn.pca import PCABasis
from swatch.learn.torchfit import (
    _flat,
    _Reducer,
    _unflat_,
    build_net,
    run_epoch,
    stop_after_epoch,
)
from swatch.models.subspace.trajectories import FamilySplit, basis_rows, read_trajectories

CHECKPOINT_NAME = "checkpoint.pt"
BASIS_CHECKPOINT = "basis.npz"
#: components a shared basis cache keeps (models truncate it)
CACHE_COMPONENTS = 256


def state_rows(state: str, q: np.ndarray, qd: np.ndarray, k: int) -> np.ndarray:
    """State rows `(F, 2C)` of a trajectory's saved frames: `(q, qd)` (`velocity`), or
    `(q, q(f) - q(f - k))` (`history`; before the first frame the cloth was at rest at its
    start state, so q(f - k) = q(0) for f < k)."""
    if state == "velocity":
        return np.concatenate([q, qd], axis=1)
    prev = q[np.maximum(np.arange(q.shape[0]) - k, 0)]
    return np.concatenate([q, q - prev], axis=1)


def free_springs(family: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(I, J, rest) of a family's structural and shear springs between two free vertices,
    indexed in the free vertices' order (the order of a decoded state): the springs the
    stability loss reads. Springs to a pin are left out: in the pin frame a pinned vertex
    sits at a per-scene start position (the orientation perturbation), the decode does not
    carry it, and a cloth has only a handful of them."""
    from swatch.models.subspace.strain_band import BAND_FAMILIES

    rows, cols, h = int(family["rows"]), int(family["cols"]), float(family["spacing"])
    free = ~cloth.pin_layout(rows, cols, str(family["pin"]))
    ss = cloth.springs(rows, cols, h)
    keep = np.isin(ss.family, BAND_FAMILIES) & free[ss.i] & free[ss.j]
    where = np.cumsum(free) - 1
    return (where[ss.i[keep]].astype(np.int64), where[ss.j[keep]].astype(np.int64),
            ss.rest[keep].astype(np.float64))


def strain_penalty(x: torch.Tensor, I: torch.Tensor, J: torch.Tensor, rest: torch.Tensor,
                   margin: float) -> torch.Tensor:
    """Per row of decoded positions `x` `(B, D)`: the mean over springs of
    `(max(|l / L - 1| - margin, 0) / margin)^2` (a spring at twice the margin counts 1)."""
    v = x.reshape(x.shape[0], -1, 3)
    d = v[:, J] - v[:, I]
    strain = torch.sqrt((d * d).sum(-1) + 1e-30) / rest - 1.0
    over = torch.relu(strain.abs() - margin) / margin
    return (over * over).mean(1)


class SubspaceTraining:
    """The training half of `SubspaceModel`."""

    def _strain_consts(self, family: dict) -> dict | None:
        """float32 tensors of the stability loss (`strain_weight` > 0): the decode of the
        standardised positions `x = x0 + z_q Uq` and the free springs; None when it is off."""
        if not float(self.strain_weight) > 0:
            return None
        Uq, x0 = self._position_decode()
        I, J, rest = free_springs(family)
        return {"Uq": torch.from_numpy(Uq), "x0": torch.from_numpy(x0),
                "I": torch.from_numpy(I), "J": torch.from_numpy(J),
                "rest": torch.from_numpy(rest.astype(np.float32)),
                "margin": float(self.strain_margin), "weight": float(self.strain_weight)}

    def _strain_on_truth(self, train: list[dict], sc: dict | None, comm) -> dict | None:
        """The stability loss on true states (every 10th saved frame of the train scenes):
        the pull it puts on the truth itself, its bias. Returns the mean penalty and the
        share of states with a spring outside the margin; None when the loss is off."""
        if sc is None:
            return None
        C = self.basis_.n_components_
        tot = np.zeros(3)
        with torch.no_grad():
            for t in train:
                z = torch.from_numpy(((t["s"][::10] - self.s_mean_) / self.s_std_)[:, :C]
                                     .astype(np.float32))
                p = strain_penalty(z @ sc["Uq"] + sc["x0"], sc["I"], sc["J"], sc["rest"],
                                   sc["margin"]).numpy().astype(np.float64)
                tot += [p.size, p.sum(), float((p > 0).sum())]
        if comm is not None and comm.Get_size() > 1:
            tot = ordered_sum(comm, (tot[None],), lambda b: (b.sum(0),), block=1)[0]
        n = max(tot[0], 1.0)
        return {"weight": sc["weight"], "margin": sc["margin"], "states": int(tot[0]),
                "true_penalty": float(tot[1] / n), "true_share_outside": float(tot[2] / n)}

    def _fit_basis(self, data, comm, dim, ckdir, cache) -> PCABasis:
        """The PCA basis of the train scenes' positions, kept in a file so that a rerun (the
        model's checkpoint directory) or other models of the same data (a shared `cache`
        directory, which keeps the leading `CACHE_COMPONENTS` and truncates per model) do not
        compute it again. Returns this model's basis."""
        base = {"method": self.basis_method, "seed": int(self.seed)}
        if cache is not None:
            params = {**base, "n_components": min(CACHE_COMPONENTS, dim), "energy": None}
        else:
            params = {**base, "n_components": self.n_components, "energy": self.energy}
        from swatch.core.atomic import sha256_file

        tag = hashlib.sha256(json.dumps(
            [params, int(self.basis_stride), data.splits["train"],
             sha256_file(data.dataset.path / "dataset.json")], sort_keys=True).encode()
        ).hexdigest()
        path = (Path(cache) / f"basis-{tag[:16]}.npz" if cache is not None
                else None if ckdir is None else ckdir / BASIS_CHECKPOINT)
        basis = None
        if path is not None and path.is_file():
            with np.load(path, allow_pickle=False) as z:
                if str(z["tag"]) == tag:
                    arrays = {k: z[k] for k in z.files if k not in ("tag", "method")}
                    basis = PCABasis.from_arrays(params, arrays, str(z["method"]))
        if basis is None:
            X = basis_rows(data.dataset, data.train, int(self.basis_stride))
            if X.shape[0] == 0:
                X = np.zeros((0, dim), dtype=np.float32)
            basis = PCABasis(**params).fit(X, comm)
            del X
            if path is not None and (comm is None or comm.Get_rank() == 0):
                buf = io.BytesIO()
                np.savez(buf, tag=np.array(tag), method=np.array(basis.method_),
                         **basis.to_arrays())
                from swatch.core.atomic import write_bytes_atomic

                write_bytes_atomic(path, buf.getvalue())
        self.basis_source_ = None if cache is None else str(path)
        return basis.truncated(self.n_components, self.energy) if cache is not None else basis

    def _reduce(self, data: FamilySplit, indices: list[int], k: int) -> list[dict]:
        """Reduced trajectories (float64) with their inputs: the state rows `s` (see
        `state_rows`) and the positions' coordinates `q`."""
        U = self.basis_.components_
        out = []
        for fs in read_trajectories(data.dataset, indices, self.constants_):
            q = self.basis_.transform(fs.x)
            qd = np.asarray(fs.v, dtype=np.float64) @ U.T
            out.append({"index": fs.index, "s": state_rows(self.state, q, qd, k),
                        "exo": fs.exo, "const": fs.const, "scene": fs.scene})
        return out

    def _targets(self, s: np.ndarray, k: int) -> np.ndarray:
        """What the network predicts from frame f (rows f = 0 .. F-1-k): the change of the
        state over K steps (`velocity`), or the second difference of the positions'
        coordinates q(f+k) - q(f) - (q(f) - q(f-k)) (`history`)."""
        if self.state == "velocity":
            return s[k:] - s[:-k]
        C = s.shape[1] // 2
        return (s[k:, :C] - s[:-k, :C]) - s[:-k, C:]

    def _fit_stats(self, train: list[dict], k: int, comm) -> None:
        """Means and standard deviations of states, network targets, inputs and constants
        over all train frames (ordered sums: the same for any rank count)."""
        C = self.basis_.n_components_
        n_time = train[0]["exo"].shape[1] if train else 0
        n_time = int(n_time if comm is None else max(comm.allgather(n_time)))
        nc = len(self.constants_)
        S = np.concatenate([t["s"] for t in train]) if train else np.zeros((0, 2 * C))
        E = np.concatenate([t["exo"] for t in train]) if train else np.zeros((0, n_time))
        Cm = (np.concatenate([np.repeat(t["const"][None], len(t["s"]), 0) for t in train])
              if train else np.zeros((0, nc)))
        D = [self._targets(t["s"], k) for t in train if len(t["s"]) > k]
        D = np.concatenate(D) if D else np.zeros((0, self._n_out()))

        def moments(A):
            def fn(B):
                return (np.array([B.shape[0]], np.float64), B.sum(0), (B * B).sum(0))
            n, s1, s2 = ordered_sum(comm, (A,), fn, block=4096)
            n = max(float(n[0]), 1.0)
            mu = s1 / n
            return mu, np.sqrt(np.maximum(s2 / n - mu * mu, 0.0))

        self.s_mean_, self.s_std_ = moments(S)
        self.d_mean_, self.d_std_ = moments(D)
        e_mean, e_std = moments(E)
        # time inputs that never vary (e.g. the handle of fixed pins) are dropped
        self.time_inputs_ = [int(i) for i in np.nonzero(e_std > 0)[0]]
        self.e_mean_, self.e_std_ = e_mean[self.time_inputs_], e_std[self.time_inputs_]
        if nc:
            self.c_mean_, self.c_std_ = moments(Cm)
        else:
            self.c_mean_, self.c_std_ = np.zeros(0), np.zeros(0)
        for name in ("s_std_", "d_std_", "c_std_"):
            a = getattr(self, name)  # a coordinate that does not vary is not rescaled
            floor = 1e-9 * float(a.max()) if a.size and a.max() > 0 else 0.0
            a[a <= floor] = 1.0
        # loss weights on the standardised state error: positions in metres, the second
        # half (velocities or K-step differences) scaled to the positions' size, plus a share
        # of the per-component error
        Sd = np.concatenate([t["s"][k:] - t["s"][:-k] for t in train if len(t["s"]) > k]) \
            if train else np.zeros((0, 2 * C))
        _, sd_std = moments(Sd)
        vq, vv = self.s_std_[:C] ** 2, self.s_std_[C:] ** 2
        dq = max(float((sd_std[:C] ** 2).sum()), 1e-300)
        dv = max(float((sd_std[C:] ** 2).sum()), 1e-300)
        phys = np.concatenate([vq / dq, float(self.velocity_weight) * vv / dv])
        phys /= phys.sum()
        a = float(self.component_weight)
        self.loss_weights_ = (1.0 - a) * phys + a * np.full(2 * C, 1.0 / (2 * C))

    # ---------------------------------------------------------------- tensors for training

    def _tensors(self, scenes: list[dict]) -> dict:
        """Standardised float32 tensors of a rank's scenes, frames stacked in scene order."""
        if not scenes:
            C2 = 2 * self.basis_.n_components_
            return {"z": torch.zeros((0, C2)), "e": torch.zeros((0, len(self.time_inputs_))),
                    "c": torch.zeros((0, len(self.constants_))), "starts": [], "frames": [],
                    "fixed": []}
        z = np.concatenate([(t["s"] - self.s_mean_) / self.s_std_ for t in scenes])
        e = np.concatenate([(t["exo"][:, self.time_inputs_] - self.e_mean_) / self.e_std_
                            for t in scenes])
        c = np.concatenate([np.repeat(((t["const"] - self.c_mean_) / self.c_std_)[None],
                                      len(t["s"]), 0) for t in scenes])
        frames = [len(t["s"]) for t in scenes]
        starts = np.r_[0, np.cumsum(frames)[:-1]].astype(np.int64).tolist()
        return {"z": torch.from_numpy(z.astype(np.float32)),
                "e": torch.from_numpy(e.astype(np.float32)),
                "c": torch.from_numpy(c.astype(np.float32)), "starts": starts,
                "frames": frames, "fixed": [bool(t.get("fixed")) for t in scenes]}

    def _windows(self, T: dict, k: int, window: int, offset: int) -> np.ndarray:
        """Start rows (in T's stacked frames) of every window: starts every `sample_stride`
        frames from `offset`, room for `window` model steps; a physics continuation of a
        model state (`fixed`) starts at its first frame, the model's own state."""
        rows = []
        st = int(self.sample_stride)
        for s0, F, fixed in zip(T["starts"], T["frames"], T["fixed"], strict=True):
            last = F - 1 - window * k
            if last >= 0:
                rows.append(s0 + (np.zeros(1, np.int64) if fixed
                                  else np.arange(offset % st, last + 1, st)))
        return np.concatenate(rows).astype(np.int64) if rows else np.zeros(0, np.int64)

    def schedule(self, epoch: int) -> tuple[int, float, int, int]:
        """(window, base lr, epoch within the phase, epochs of the phase) of an epoch.

        Phase 1: one-step windows at `lr`. Phase 2 (the unroll epochs) at `unroll_lr`
        (default lr / 4): windows double from 2 up to `unroll` in equal stages, so the model
        first learns to correct a short drift (a long window at once wrecked a good one-step
        model: val error 2% -> 10% in one epoch)."""
        E1, E2 = int(self.epochs), int(self.unroll_epochs)
        if epoch < E1:
            return 1, float(self.lr), epoch, E1
        windows, w = [], 2
        while w < int(self.unroll):
            windows.append(w)
            w *= 2
        windows.append(int(self.unroll))
        e = epoch - E1
        stage = min(len(windows) - 1, e * len(windows) // max(E2, 1))
        lr = float(self.unroll_lr) if self.unroll_lr is not None else float(self.lr) / 4
        return windows[stage], lr, e, E2

    def _fit_dynamics(self, train, val, k, comm, ckdir, say) -> None:
        C2 = 2 * self.basis_.n_components_
        n_in = C2 + 2 * len(self.time_inputs_) + len(self.constants_)
        torch.manual_seed(int(self.seed))
        net = build_net(n_in, self._n_out(), self.hidden, self.depth, self.activation)
        with torch.no_grad():  # start near the "mean change" map: small last layer
            net[-1].weight.mul_(0.1)
            net[-1].bias.zero_()
        params = list(net.parameters())
        for p in params:
            p.grad = torch.zeros_like(p)
        opt = torch.optim.AdamW(params, lr=float(self.lr), weight_decay=float(self.weight_decay))
        T, V = self._tensors(train), self._tensors(val)
        tc = {key: torch.from_numpy(v) for key, v in self._step_consts().items()}
        tc["w"] = torch.from_numpy(self.loss_weights_.astype(np.float32))
        tc["strain"] = self._strain_consts(self.family_)
        self.strain_truth_ = self._strain_on_truth(train, tc["strain"], comm)
        n_val = len(val) if comm is None else comm.allreduce(len(val))
        fingerprint = self._fingerprint(n_in, self._n_out())
        ckpt = None if ckdir is None else ckdir / CHECKPOINT_NAME
        from swatch.learn.torchfit import _resume_checkpoint, _write_checkpoint

        history: list[dict] = []
        start, best = 0, (math.inf, -1, None)
        total = int(self.epochs) + int(self.unroll_epochs)
        reducer = _Reducer(comm, self.backend)
        try:
            state = _resume_checkpoint(ckpt, comm, fingerprint, net, opt,
                                       "different data, basis or settings")
            if state is not None:
                start = int(state["epoch"]) + 1
                history = json.loads(state["history"])
                if int(state["best_epoch"]) >= 0:
                    best = (float(state["best_score"]), int(state["best_epoch"]),
                            state["best_model"])
            with torch.no_grad():  # identical start on every rank
                flat = reducer.broadcast_(_flat([p.data for p in params]))
                _unflat_(flat, [p.data for p in params])
            for epoch in range(start, total):
                window = self.schedule(epoch)[0]
                loss = self._epoch(net, opt, params, reducer, T, k, epoch, tc, comm)
                rec = {"epoch": epoch, "window": window, "train_loss": loss}
                if n_val:
                    rec.update(self._val_error(net, V, k, tc, comm))
                    if rec["val_rel_rmse_mean"] < best[0]:
                        best = (rec["val_rel_rmse_mean"], epoch,
                                copy.deepcopy(net.state_dict()))
                history.append(rec)
                say("  epoch {}/{} (window {}): train loss {:.4g}{}".format(
                    epoch + 1, total, window, loss,
                    f", val rel_rmse mean {rec['val_rel_rmse_mean']:.4g}, at 1k "
                    f"{rec['val_rel_rmse_1000']:.4g}" if n_val else ""))
                if ckpt is not None:
                    _write_checkpoint(ckpt, comm, {
                        "model": net.state_dict(), "optimizer": opt.state_dict(),
                        "epoch": epoch, "history": json.dumps(history),
                        "fingerprint": fingerprint, "best_score": best[0],
                        "best_epoch": best[1],
                        "best_model": best[2] if best[2] is not None else net.state_dict()})
                if epoch + 1 < total:
                    stop_after_epoch(signals.agreed(comm), ckpt,
                                     f"subspace epoch {epoch + 1} of {total}")
        finally:
            reducer.close()
        if best[2] is not None:
            net.load_state_dict(best[2])
        net.eval()
        self.net_ = net
        self.best_epoch_ = int(best[1]) if best[2] is not None else int(total - 1)
        self.history_ = history
        self._export()

    def _epoch(self, net, opt, params, reducer, T, k, epoch, tc, comm, plan=None) -> float:
        """One epoch over the windows of this epoch's offset; returns the mean loss per
        window step. Global batch b holds the same windows for any rank count; each rank
        sums its windows' loss, gradients are summed over ranks, clipped by their global
        norm, and every rank takes the same step."""
        window, lr0, e_in, n_ep = plan if plan is not None else self.schedule(epoch)
        rows = self._windows(T, k, window, epoch)
        counts = [len(rows)] if comm is None else comm.allgather(len(rows))
        rank = 0 if comm is None else comm.Get_rank()
        n_tot, off = int(sum(counts)), int(sum(counts[:rank]))
        if n_tot == 0:
            raise ValueError(f"subspace: no training window of {window} model steps of "
                             f"K = {self.k_steps} fits in the train trajectories")
        C2 = 2 * self.basis_.n_components_
        perm = np.random.default_rng([int(self.seed), epoch]).permutation(n_tot)
        B = int(self.batch_size)
        steps = math.ceil(n_tot / B)
        def batch_loss(gb, s):  # this rank's windows of global batch s
            mine = (gb >= off) & (gb < off + len(rows))
            noise = np.random.default_rng([int(self.seed), epoch, s, 7]).standard_normal(
                (gb.size, C2)).astype(np.float32)[mine] * np.float32(self.noise)
            r0 = torch.from_numpy(rows[gb[mine] - off])
            lsum = torch.zeros(())
            if r0.numel():
                z = T["z"][r0] + torch.from_numpy(noise)
                c = T["c"][r0]
                sc = tc.get("strain")
                C = 0 if sc is None else sc["Uq"].shape[0]
                for j in range(window):
                    z = self._advance(net, z, T["e"][r0 + j * k], T["e"][r0 + (j + 1) * k], c,
                                      tc)
                    err = z - T["z"][r0 + (j + 1) * k]
                    lsum = lsum + (err * err * tc["w"]).sum()
                    if sc is not None:  # the stability loss on the model's own state
                        lsum = lsum + sc["weight"] * strain_penalty(
                            z[:, :C] @ sc["Uq"] + sc["x0"], sc["I"], sc["J"], sc["rest"],
                            sc["margin"]).sum()
                (lsum / (gb.size * window)).backward()
            return lsum, int(r0.numel())

        net.train()
        loss_sum, _ = run_epoch(
            params, opt, reducer, perm, B, batch_loss,
            lambda s: lr0 * 0.5 * (1.0 + math.cos(math.pi * (e_in * steps + s)
                                                  / max(n_ep * steps, 1))),
            clip=float(self.clip or 0.0))
        net.eval()
        return loss_sum / (n_tot * window)

    def continue_training(self, data: FamilySplit, extras: list[dict], comm=None, *,
                          epochs: int, window: int, round_: int, n_states: int | None = None,
                          threads: int | None = 1, log: Callable[[str], None] | None = None
                          ) -> SubspaceTraining:
        """DAgger's retraining (`swatch.rollout.dagger`, the hooks in `dagger.py`): `epochs`
        more epochs from the current weights, windows of `window` model steps at the unroll
        learning rate, on the data plus `extras` (every rank's physics continuations of
        states this model's rollouts reached). Each continuation sits right after its scene's
        own trajectory, on the rank that holds that scene, so the global order, and every
        global batch, is the same for any rank count. The last epoch's weights are kept."""
        k = self._check(data.save_every)
        if threads:
            torch.set_num_threads(int(threads))
        rank = 0 if comm is None else comm.Get_rank()
        say = (log or print) if rank == 0 else (lambda *a, **kw: None)
        train = self._reduce(data, data.train, k)
        val = self._reduce(data, data.val, k)
        net = self.net_
        params = list(net.parameters())
        for p in params:
            p.grad = torch.zeros_like(p)
        lr = float(self.unroll_lr) if self.unroll_lr is not None else float(self.lr) / 4
        opt = torch.optim.AdamW(params, lr=lr, weight_decay=float(self.weight_decay))
        tc = {key: torch.from_numpy(v) for key, v in self._step_consts().items()}
        tc["w"] = torch.from_numpy(self.loss_weights_.astype(np.float32))
        tc["strain"] = self._strain_consts(self.family_)
        V = self._tensors(val)
        n_val = len(val) if comm is None else comm.allreduce(len(val))
        by_scene: dict[int, list[dict]] = {}
        for x in sorted(extras, key=lambda e: (e["index"], e["from_step"])):
            by_scene.setdefault(x["index"], []).append(x)
        merged = [y for t in train for y in [t, *by_scene.get(t["index"], [])]]
        T = self._tensors(merged)
        base = len(self.history_)
        reducer = _Reducer(comm, self.backend)
        try:
            for e in range(int(epochs)):
                loss = self._epoch(net, opt, params, reducer, T, k, base + e, tc, comm,
                                   plan=(int(window), lr, e, int(epochs)))
                rec = {"epoch": base + e, "window": int(window), "train_loss": loss,
                       "dagger_round": int(round_) + 1,
                       "dagger_states": int(len(extras) if n_states is None else n_states)}
                if n_val:
                    rec.update(self._val_error(net, V, k, tc, comm))
                self.history_.append(rec)
                say("  dagger epoch {}/{}: train loss {:.4g}{}".format(
                    e + 1, epochs, loss, f", val rel_rmse mean {rec['val_rel_rmse_mean']:.4g}, "
                    f"at 1k {rec['val_rel_rmse_1000']:.4g}" if n_val else ""))
        finally:
            reducer.close()
        net.eval()
        self.net_ = net
        self.best_epoch_ = len(self.history_) - 1  # the last DAgger epoch is kept
        self._export()
        return self

    def _val_error(self, net, V: dict, k: int, tc: dict, comm) -> dict:
        """Reduced-space rollouts of the val scenes over their stored horizon (from frame 0):
        mean over scenes of the position error's rel_rmse over every model step, and at the
        step nearest 1,000 (truncation not included). All val scenes of a rank step as one
        batch (scenes of a family share their horizon; shorter ones stop early)."""
        C = self.basis_.n_components_
        scale = torch.from_numpy(self.s_std_[:C].astype(np.float32))
        norm = math.sqrt(self.n_free_) * self.width_
        at = max(1, round(1000 / (k * self.save_every_)))
        tot = np.zeros(3)
        n_steps = [(F - 1) // k for F in V["frames"]]
        live = [i for i, n in enumerate(n_steps) if n >= 1]
        if live:
            s0 = torch.tensor([V["starts"][i] for i in live])
            horizon = np.array([n_steps[i] for i in live])
            errs = np.full((len(live), int(horizon.max())), np.nan)
            with torch.no_grad():
                z, c = V["z"][s0], V["c"][s0]
                for j in range(int(horizon.max())):
                    ok = torch.from_numpy(horizon > j)
                    rj = torch.where(ok, s0 + (j + 1) * k, s0)
                    z = self._advance(net, z, V["e"][torch.where(ok, s0 + j * k, s0)],
                                      V["e"][rj], c, tc)
                    d = (z[:, :C] - V["z"][rj, :C]) * scale
                    errs[:, j] = torch.sqrt((d * d).sum(1)).numpy() / norm
            for i, n in enumerate(horizon):
                e = np.nan_to_num(errs[i, :n], nan=1e9, posinf=1e9)
                tot += [1.0, float(e.mean()), float(e[min(at, n) - 1])]
        if comm is not None and comm.Get_size() > 1:
            tot = ordered_sum(comm, (tot[None],), lambda b: (b.sum(0),), block=1)[0]
        n = max(tot[0], 1.0)
        return {"val_rel_rmse_mean": float(tot[1] / n), "val_rel_rmse_1000": float(tot[2] / n)}
