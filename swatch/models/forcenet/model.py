"""forcenet: learned pair forces on the cloth's stencil, equal and opposite, stable by structure.

Per-vertex regressors predict each vertex's acceleration on its own: their errors are neither
equal and opposite nor derived from an energy, and on a stiff cloth they grow until the
rollout leaves its bounds within a few hundred steps (docs/study.md). forcenet keeps the
structure that makes the physics stable and learns the force law inside it. For every vertex
pair (i, j) of a stencil offset of family k (structural, shear, bending: the offsets of
`factory.cloth.STENCILS`), d = x_j - x_i, l = |d|, u = d / l:

    e = l / L - 1                        stretch (L: the pair's rest length)
    s = (v_j - v_i) . u                  stretch rate, m/s
    z = whitened log material            spacing, mass, k_struct/m, k_shear/m, k_bend/m,
                                         spring_damping/m, damping (the features' material)
    f = Y exp(a_k . z + b_k) (net_k(e) - net_k(0))  +  exp(c_k . z + d_k) s      (m/s^2)
    a_i += f u,   a_j -= f u             (momentum conserved by construction)
    a_pre = sum of pair terms + (drag / m)(w(t) - v) + g

(Y: the training labels' RMS, a constant unit.) Why this form:
- central and equal-and-opposite: linear and angular momentum are conserved whatever the
  weights (tested to round-off in a rollout without external forces);
- the elastic term depends on the pair's length only (and constants of the scene), so it is
  minus the gradient of the pair energy U(l) = int f dl: the network IS a learned potential,
  conservative by construction, without an autograd pass at inference (a network of U with
  force -dU/dl is the same function class with one more differentiation, at twice the cost);
- the rest layout is stress-free: the elastic term vanishes at e = 0 (`rest_free`, the
  meaning of a rest length). A constant offset in a pair law is a uniform pre-tension that
  cancels at every interior vertex and shows only at the border, the direction in which
  gradient descent crawled;
- the dissipative term is a learned non-negative coefficient (an exponential) times the
  stretch rate: it can only remove energy (passive);
- invariant inputs (stretch, stretch rate): the law is the same for horizontal, vertical and
  tilted cloths, and both ends of a pair see the same inputs.

What is learned and what is given: the network sees the material only as inputs, never
multiplied into a basis and never told that the force is proportional to the stretch or to
k/m. The material enters through two learned power laws per family (exp of a linear function
of the log material: it can form any product of powers of its inputs, exponents starting at
zero) and, with `material_body=True`, also as inputs of the MLP. On `jobs/train.toml` the
fitted exponents are Hooke's: 1.000 on the structural k/m and 1.001 on the spacing, 0.000 on
the others (model.json, `learned_exponents`). `scale="none"` drops the elastic power law (a
constant output scale). Gravity is exact and the wind is the solver's own per-vertex drag
formula, applied outside the pair sum: only the pair term carries the claim of being learned.

Training: the pair forces are never observed, only their per-vertex sums: the loss is the
squared error of `a_pre - g - wind` (the shards' labels) over every vertex of the training
states, each scene's states weighted by 1 / (its labels' mean square + g^2)
(`SceneStates.weight`). Whole states are read from the dataset shards (as the spring law
reads them), since the pairs and their rest lengths come from the grid, not from per-vertex
feature rows. Three stages, all data-parallel with sums over ranks:
1. Adam epochs exactly like `learn.mlp`: one global permutation of the training states per
   epoch, global batches that are the same states for any rank count, gradients summed with
   mpi4py's Allreduce (or gloo) and divided by the global batch's vertex count; checkpoints
   every epoch (atomic; a rerun resumes);
2. alternating least squares (`calibrate` rounds): the heads' power laws re-fitted from
   each scene's exact multipliers (`_calibrate_heads`), then every output layer solved
   exactly (`_solve_output`, the per-vertex sums are linear in it). Adam alone stalled at
   0.6 of the weighted label variance on 60 realistic scenes; three rounds brought it to
   1.5e-5 (pair law within 0.13% / 1.1% / 7.5% for the three families); the error falls by
   about 0.6x a round (bending, the weakest-determined family: 14% -> 3.7% in six more);
3. optionally full-batch L-BFGS (`lbfgs` iterations) and a last output solve.
float64 throughout: the networks are tiny and the compiled inference is float64 like the
solver. `--noise SIGMA` adds copies of the training states with positions perturbed by SIGMA
x the spacing and labels recomputed by the physics (`Physics.accel_pre`); DAgger rounds
(`rollout.forcenet_dagger`) add states the model visits in its own rollouts.

Inference is compiled (`forcenet.kernel`): `kernel_args(scene)` copies the weights out
of the state_dict and folds the scene's constants into them; the Python predictor and the
compiled rollout loop (`swatch.models.stepping`) call the same kernel.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from swatch.core import signals
from swatch.factory import cloth
from swatch.factory.scene import Scene
from swatch.factory.solver import from_soa, pack_params, to_soa
from swatch.learn.torchfit import (
    _flat,
    _Reducer,
    _resume_checkpoint,
    _unflat_,
    _write_checkpoint,
    build_net,
    run_epoch,
    stop_after_epoch,
)
from swatch.models.base import RolloutModel, Stepper
from swatch.models.forcenet.kernel import ACTIVATIONS, buffers, forcenet_accel, forward_rows
from swatch.models.forcenet.solve import LeastSquaresStages, _linears
from swatch.models.forcenet.states import (  # noqa: F401 (the data's names, re-exported)
    _FLOORS,
    G_SQUARED,
    MATERIAL_NAMES,
    N_FAMILIES,
    N_MATERIAL,
    SCALES,
    ScenePairs,
    SceneStates,
    _group,
    _normalisation,
    _pairs_cached,
    external_accel,
    load_states,
    material_inputs,
    noisy_states,
    scene_pairs,
    states_from_frames,
    whitening,
)

CHECKPOINT_NAME = "checkpoint.pt"


class PairNet(nn.Module):
    """One family's pair law: elastic `y_rms scale(z) net(e, z)` plus damping `coef(z) s`.

    `y_rms` (the labels' RMS, a constant of the training data) sets the output's units, so
    the network starts at the labels' scale instead of having to grow its last layer by
    orders of magnitude (which stalled Adam: 17% error after 1,000 steps on a toy set)."""

    def __init__(self, hidden: int, depth: int, activation: str, scale: str,
                 y_rms: float = 1.0, material_body: bool = True):
        super().__init__()
        self.y_rms = float(y_rms)
        self.material_body = bool(material_body)
        self.body = build_net(1 + N_MATERIAL * self.material_body, 1, hidden, depth, activation)
        self.scale_head = nn.Linear(N_MATERIAL, 1)   # log elastic scale: a learned power law
        self.damp_head = nn.Linear(N_MATERIAL, 1)    # log damping coefficient (>= 0 after exp)
        self.scale = scale
        for head in (self.scale_head, self.damp_head):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def _g(self, e_hat: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.body(torch.cat([e_hat[:, None], z], dim=1) if self.material_body
                         else e_hat[:, None])[:, 0]

    def forward(self, e_hat: torch.Tensor, s: torch.Tensor, z: torch.Tensor,
                group: torch.Tensor, e0_hat: float | None) -> torch.Tensor:
        """Pair forces: `e_hat`, `s` per pair, `z` `(G, n)` the material of each of G
        scenes in the batch, `group` the scene of each pair; `e0_hat` the standardised zero
        stretch, where the elastic term is made to vanish (None: it is not)."""
        g = self._g(e_hat, z[group])
        if e0_hat is not None:
            g = g - self._g(torch.full((z.shape[0],), e0_hat, dtype=z.dtype), z)[group]
        el = self.y_rms * (torch.exp(self.scale_head(z)[:, 0]) if self.scale == "power"
                           else torch.ones(z.shape[0], dtype=z.dtype))
        return el[group] * g + torch.exp(self.damp_head(z)[:, 0])[group] * s


class ForceNet(LeastSquaresStages, RolloutModel):
    """The force network as an estimator (fit on training states) and a rollout model
    (`bind(scene, pinned)` -> a_pre predictor; `kernel_args` for the compiled loop)."""

    kind = "forcenet"
    target = "a_pre"
    k_steps = 1

    def __init__(self, hidden: int = 16, depth: int = 1, activation: str = "relu",
                 scale: str = "power", lr: float = 1e-3, weight_decay: float = 0.0,
                 batch_size: int = 4, epochs: int = 2, schedule: str = "cosine",
                 calibrate: int = 12, lbfgs: int = 0, solve_output: bool = True,
                 material_body: bool = False, rest_free: bool = True, seed: int = 0,
                 backend: str = "mpi"):
        self.hidden = hidden
        self.depth = depth
        self.activation = activation
        self.scale = scale
        self.lr = lr
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.epochs = epochs
        self.schedule = schedule
        self.calibrate = calibrate
        self.lbfgs = lbfgs
        self.material_body = material_body
        self.rest_free = rest_free
        self.solve_output = solve_output
        self.seed = seed
        self.backend = backend

    name = "forcenet"
    PARAMS = ("hidden", "depth", "activation", "scale", "lr", "weight_decay", "batch_size",
              "epochs", "schedule", "calibrate", "lbfgs", "solve_output", "material_body",
              "rest_free", "seed", "backend")

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in self.PARAMS}

    def _check(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"forcenet activation must be one of {sorted(ACTIVATIONS)}, got "
                             f"{self.activation!r}")
        if self.scale not in SCALES:
            raise ValueError(f"forcenet scale must be one of {SCALES}, got {self.scale!r}")
        if self.schedule not in ("cosine", "constant"):
            raise ValueError(f"schedule must be 'cosine' or 'constant', got {self.schedule!r}")
        for name in ("lbfgs", "calibrate"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"forcenet {name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("hidden", "depth", "batch_size", "epochs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"forcenet {name} must be >= 1, got {getattr(self, name)!r}")
        if not self.lr > 0:
            raise ValueError(f"forcenet lr must be > 0, got {self.lr!r}")

    def _new_nets(self) -> nn.ModuleList:
        torch.manual_seed(int(self.seed))
        y_rms = float(self.stats_["y_rms"])
        return nn.ModuleList(PairNet(int(self.hidden), int(self.depth), self.activation,
                                     self.scale, y_rms, bool(self.material_body))
                             for _ in range(N_FAMILIES)).double()

    def _init_first_layers(self, nets: nn.ModuleList) -> None:
        """Data-dependent start of the first layer, as for spline networks: units come in
        pairs facing up and down the stretch axis from one knot, pair m of W / 2 at the
        (m + 1/2) / (W / 2) quantile of the family's training stretches. A pair's difference
        is linear over the whole axis and the knots spread the rest where the data are. With
        random kinks a ReLU layer of 8 rarely had a combination linear over the data, and
        the least squares rounds could not make up for it (structural law 1.0% off)."""
        q_all = self.stats_.get("e_quantiles")
        if q_all is None:
            return
        W = int(self.hidden)
        with torch.no_grad():
            for k, net in enumerate(nets):
                q = np.asarray(q_all[k])
                pairs = max(W // 2, 1)
                knots = np.interp((np.arange(W) // 2 + 0.5) / pairs,
                                  (np.arange(q.size) + 0.5) / q.size, q)
                e_hat = (knots - self.stats_["e_mean"][k]) / self.stats_["e_std"][k]
                sign = np.where(np.arange(W) % 2 == 0, 1.0, -1.0)
                first = _linears(net.body)[0]
                first.weight.zero_()
                first.weight[:, 0] = torch.from_numpy(sign)
                first.bias.copy_(torch.from_numpy(-sign * e_hat))

    # ------------------------------------------------------------------ torch forward
    def _stats_tensors(self):
        st = self.stats_
        return tuple(torch.tensor(st[k], dtype=torch.float64) for k in ("e_mean", "e_std"))

    def material_z(self, scene: Scene) -> np.ndarray:
        """The network's material input: the log material, centred and whitened with the
        training states' covariance (`_normalisation`)."""
        st = self.stats_
        return np.asarray(st["z_whiten"]) @ (material_inputs(scene) - np.asarray(st["z_mean"]))

    def batch_accel(self, nets: nn.ModuleList, batch: list[tuple[SceneStates, np.ndarray]]
                    ) -> torch.Tensor:
        """Predicted spring accelerations `(N, 3)` of the states `batch` (blocks and state
        indices), vertices concatenated in batch order; the torch path of training."""
        e_mean, e_std = self._stats_tensors()
        xs, vs, parts = [], [], [[] for _ in range(N_FAMILIES)]
        off = 0
        for blk, idx in batch:
            V = blk.x.shape[1]
            pairs = _pairs_cached(blk.scene)
            z = torch.from_numpy(self.material_z(blk.scene))
            xs.append(blk.x[idx].reshape(-1, 3))
            vs.append(blk.v[idx].reshape(-1, 3))
            base = off + V * np.arange(len(idx))[:, None]
            for k in range(N_FAMILIES):
                parts[k].append(((base + pairs.i[k]).ravel(), (base + pairs.j[k]).ravel(),
                                 pairs.rest[k], z))
            off += V * len(idx)
        X = torch.from_numpy(np.concatenate(xs))
        Vv = torch.from_numpy(np.concatenate(vs))
        A = torch.zeros_like(X)
        for k in range(N_FAMILIES):
            I = torch.from_numpy(np.concatenate([p[0] for p in parts[k]]))
            J = torch.from_numpy(np.concatenate([p[1] for p in parts[k]]))
            L = torch.from_numpy(np.concatenate([np.full(p[0].size, p[2]) for p in parts[k]]))
            Z = torch.stack([p[3] for p in parts[k]])
            G = torch.from_numpy(np.concatenate([np.full(p[0].size, q)
                                                 for q, p in enumerate(parts[k])]))
            with torch.no_grad():
                d = X[J] - X[I]
                l = torch.linalg.vector_norm(d, dim=1)
                u = d / l[:, None]
                e_hat = (l / L - 1.0 - e_mean[k]) / e_std[k]
                s = ((Vv[J] - Vv[I]) * u).sum(dim=1)
            f = nets[k](e_hat, s, Z, G, self._e0_hat(k))
            F = f[:, None] * u
            A = A.index_add(0, I, F).index_add(0, J, -F)
        return A

    def _batch_sse(self, nets: nn.ModuleList, batch: list[tuple[SceneStates, np.ndarray]]
                   ) -> tuple[torch.Tensor, float]:
        """Weighted squared error of a batch (each block's states weighted by `weight`,
        averaged over the 3 components) and its vertex count."""
        Y = torch.from_numpy(np.concatenate([blk.y[idx].reshape(-1, 3) for blk, idx in batch]))
        w = torch.from_numpy(np.concatenate([np.full(idx.size * blk.x.shape[1], blk.weight / 3.0)
                                             for blk, idx in batch]))
        err = self.batch_accel(nets, batch) - Y
        return (w[:, None] * err * err).sum(), float(Y.shape[0])

    def _e0_hat(self, k: int) -> float | None:
        """The standardised zero stretch of family k if the rest state is force-free."""
        if not self.rest_free:
            return None
        return -float(self.stats_["e_mean"][k]) / float(self.stats_["e_std"][k])

    def pair_force(self, family: int, e: np.ndarray, s: np.ndarray, scene: Scene
                   ) -> np.ndarray:
        """The learned pair term f (m/s^2 along the pair) at stretches e and rates s."""
        e_mean, e_std = self._stats_tensors()
        z = torch.from_numpy(self.material_z(scene))
        e = torch.as_tensor(np.asarray(e, dtype=np.float64)).reshape(-1)
        with torch.no_grad():
            f = self.nets_[family]((e - e_mean[family]) / e_std[family],
                                   torch.as_tensor(np.asarray(s, dtype=np.float64)).reshape(-1),
                                   z[None], torch.zeros(e.numel(), dtype=torch.long),
                                   self._e0_hat(family))
        return f.numpy()

    def accel_torch(self, x: np.ndarray, v: np.ndarray, t: float, scene: Scene) -> np.ndarray:
        """a_pre `(V, 3)` through torch (the training graph), for checking the kernel."""
        blk = SceneStates(0, scene, np.asarray(x, np.float64)[None],
                          np.asarray(v, np.float64)[None], np.zeros((1,) + np.shape(x)),
                          np.array([t]))
        with torch.no_grad():
            a = self.batch_accel(self.nets_, [(blk, np.array([0]))]).numpy()
        return a + external_accel(scene, np.asarray(v, np.float64), t)

    # ------------------------------------------------------------------ fitting
    def fit(self, blocks: list[SceneStates], comm=None, *,
            checkpoint_dir: str | Path | None = None, threads: int | None = 1,
            on_epoch: Callable[[int, float], None] | None = None,
            on_round: Callable[[int, float], None] | None = None,
            init_from: ForceNet | None = None) -> ForceNet:
        """Train on this rank's blocks of states (`load_states`); collective over `comm`.

        `init_from` (a fitted ForceNet of the same shape) warm-starts the weights and keeps
        its normalisation (DAgger rounds); otherwise the normalisation is computed exactly
        over all ranks' states."""
        self._check()
        if threads:
            torch.set_num_threads(int(threads))
        keys = [(blk.index, blk.source, blk.n) for blk in blocks]
        allkeys = keys if comm is None else sum(comm.allgather(keys), [])
        order = sorted(set(allkeys))
        if len(order) != len(allkeys):
            raise ValueError("forcenet fit: the same (scene, source) block is on two ranks")
        n_total = int(sum(k[2] for k in order))
        if n_total == 0:
            raise ValueError("forcenet fit: no training states on any rank")
        starts = np.cumsum([0] + [k[2] for k in order])
        owner_start = {k: int(starts[i]) for i, k in enumerate(order)}
        # global state id -> (this rank's block, local index) for the ids this rank holds
        gid_block = np.full(n_total, -1, dtype=np.int64)
        gid_local = np.zeros(n_total, dtype=np.int64)
        for b_i, blk in enumerate(blocks):
            s0 = owner_start[keys[b_i]]
            gid_block[s0:s0 + blk.n] = b_i
            gid_local[s0:s0 + blk.n] = np.arange(blk.n)
        self.stats_ = (init_from.stats_ if init_from is not None
                       else _normalisation(blocks, comm))
        nets = self._new_nets()
        if init_from is not None:
            nets.load_state_dict(init_from.nets_.state_dict())
        else:
            self._init_first_layers(nets)
        params = list(nets.parameters())
        for p in params:
            p.grad = torch.zeros_like(p)
        opt = torch.optim.AdamW(params, lr=float(self.lr), weight_decay=float(self.weight_decay))
        fingerprint = self._fingerprint(order, init_from)
        ckpt = None if checkpoint_dir is None else Path(checkpoint_dir) / CHECKPOINT_NAME
        start_epoch, history = 0, []
        reducer = _Reducer(comm, self.backend)
        try:
            state = _resume_checkpoint(ckpt, comm, fingerprint, nets, opt)
            if state is not None:
                start_epoch, history = int(state["epoch"]) + 1, list(state["history"])
            with torch.no_grad():  # identical start on every rank
                flat = reducer.broadcast_(_flat([p.data for p in params]))
                _unflat_(flat, [p.data for p in params])
            B = int(self.batch_size)
            steps = math.ceil(n_total / B)
            total = steps * int(self.epochs)
            def batch_loss(gb, s):  # this rank's states of global batch s
                mine = gb[gid_block[gb] >= 0]
                if not mine.size:
                    return torch.zeros((), dtype=torch.float64), 0.0
                sse, nv = self._batch_sse(nets, _group(blocks, gid_block[mine],
                                                       gid_local[mine]))
                sse.backward()
                return sse, nv

            for epoch in range(start_epoch, int(self.epochs)):
                perm = np.random.default_rng([int(self.seed), epoch]).permutation(n_total)
                sse_epoch, n_epoch = run_epoch(
                    params, opt, reducer, perm, B, batch_loss,
                    lambda s, e=epoch: self._lr_at(e * steps + s, total), per_count=True)
                history.append(sse_epoch / n_epoch)
                if ckpt is not None:
                    _write_checkpoint(ckpt, comm, {
                        "model": nets.state_dict(), "optimizer": opt.state_dict(),
                        "epoch": epoch, "history": history, "fingerprint": fingerprint})
                if on_epoch is not None:
                    on_epoch(epoch, history[-1])
                if epoch + 1 < int(self.epochs):
                    stop_after_epoch(signals.agreed(comm), ckpt,
                                     f"forcenet epoch {epoch + 1} of {self.epochs}")
            if not (state is not None and state.get("lbfgs_done")) and (
                    int(self.lbfgs) > 0 or self.solve_output):
                if self.solve_output:
                    loss = self._solve_output(nets, blocks, reducer)
                    for r in range(int(self.calibrate)):
                        if on_round is not None:
                            on_round(r, loss)
                        self._calibrate_heads(nets, blocks, reducer)
                        loss = self._solve_output(nets, blocks, reducer)
                if int(self.lbfgs) > 0:
                    self._lbfgs(nets, blocks, reducer)
                    if self.solve_output:
                        self._solve_output(nets, blocks, reducer)
                history.append(self._full_loss(nets, blocks, reducer))
                if ckpt is not None:
                    _write_checkpoint(ckpt, comm, {
                        "model": nets.state_dict(), "optimizer": opt.state_dict(),
                        "epoch": int(self.epochs) - 1, "history": history,
                        "fingerprint": fingerprint, "lbfgs_done": True})
                if on_epoch is not None:
                    on_epoch(int(self.epochs), history[-1])
        finally:
            reducer.close()
        self.nets_ = nets.eval()
        self.history_ = history
        self.n_samples_ = n_total
        self.n_features_in_ = 2 + N_MATERIAL
        self.n_outputs_ = 1
        return self

    def _lr_at(self, step: int, total: int) -> float:
        if self.schedule == "constant":
            return float(self.lr)
        return float(self.lr) * 0.5 * (1.0 + math.cos(math.pi * step / max(total, 1)))

    def _fingerprint(self, order, init_from) -> str:
        h = hashlib.sha256(json.dumps([self.get_params(), order], sort_keys=True,
                                      default=str).encode())
        h.update(json.dumps(self.stats_, sort_keys=True).encode())
        if init_from is not None:
            for t in init_from.nets_.state_dict().values():
                h.update(t.detach().numpy().tobytes())
        return h.hexdigest()

    # ------------------------------------------------------------------ inference
    def kernel_args(self, scene: Scene) -> tuple:
        """Arguments of `forcenet.kernel.forcenet_accel` after (X, V, P) and t, with
        this scene's constants folded in: (h, t-less weights..., act, gravity, drag, buffers).
        """
        st = self.stats_
        z = self.material_z(scene)
        Wd, D = int(self.hidden), int(self.depth)
        W1, B1 = np.zeros((N_FAMILIES, Wd)), np.zeros((N_FAMILIES, Wd))
        WH, BH = np.zeros((N_FAMILIES, D - 1, Wd, Wd)), np.zeros((N_FAMILIES, D - 1, Wd))
        WO, BO = np.zeros((N_FAMILIES, Wd)), np.zeros(N_FAMILIES)
        SEL, CD = np.full(N_FAMILIES, float(st["y_rms"])), np.zeros(N_FAMILIES)
        for k, net in enumerate(self.nets_):
            lins = [(m.weight.detach().numpy().astype(np.float64),
                     m.bias.detach().numpy().astype(np.float64)) for m in _linears(net.body)]
            (w0, b0), hidden, (wo, bo) = lins[0], lins[1:-1], lins[-1]
            mu, sd = float(st["e_mean"][k]), float(st["e_std"][k])
            W1[k] = w0[:, 0] / sd
            B1[k] = b0 - w0[:, 0] * (mu / sd) + (w0[:, 1:] @ z if w0.shape[1] > 1 else 0.0)
            for li, (w, b) in enumerate(hidden):
                WH[k, li], BH[k, li] = w, b
            WO[k], BO[k] = wo[0], bo[0]
            if self.rest_free:  # the elastic term vanishes at the rest length
                g0 = np.zeros(1)
                forward_rows(np.zeros(1), 1, W1[k], B1[k], WH[k], BH[k], WO[k], BO[k],
                             ACTIVATIONS[self.activation], np.zeros((2, Wd, 1)), g0)
                BO[k] -= g0[0]
            if self.scale == "power":
                SEL[k] *= math.exp(float(net.scale_head.weight.detach().numpy()[0] @ z
                                        + net.scale_head.bias.detach().numpy()[0]))
            CD[k] = math.exp(float(net.damp_head.weight.detach().numpy()[0] @ z
                                   + net.damp_head.bias.detach().numpy()[0]))
        gvec = np.asarray(scene.gravity, dtype=np.float64)
        drag = scene.wind_drag / scene.mass if scene.wind != "off" else 0.0
        B, H = buffers(scene.rows, scene.cols, Wd, D, self.activation)
        return (float(scene.spacing), W1, B1, WH, BH, WO, BO, SEL, CD,
                ACTIVATIONS[self.activation], gvec, float(drag), B, H)

    def bind(self, scene: Scene, pinned: np.ndarray):
        """A predictor `(x, v, t) -> a_pre (V, 3)` through the compiled kernel."""
        if not hasattr(self, "nets_"):
            raise ValueError("forcenet is not fitted")
        h, *rest = self.kernel_args(scene)
        P = pack_params(scene)
        R, C = scene.rows, scene.cols
        A, S = np.zeros((3, R, C)), np.zeros((3, R, C))

        def predict(x: np.ndarray, v: np.ndarray, t: float) -> np.ndarray:
            forcenet_accel(to_soa(x, R, C), to_soa(v, R, C), P, h, float(t), A, S, *rest)
            return from_soa(A).copy()

        return predict

    def stepper(self, scene, pinned: np.ndarray, x: np.ndarray, v: np.ndarray, step0: int,
                *, boundary_layers: int = 0, compiled: bool = True, chunk: int = 64
                ) -> Stepper:
        """The compiled chunk loop (`kernel.forcenet_chunk`), or the Python loop (boundary
        layers, `compiled=False`) through the same kernel."""
        from swatch.models.forcenet.kernel import forcenet_chunk
        from swatch.models.stepping import CompiledStepper

        if compiled and not boundary_layers:
            return CompiledStepper(scene, forcenet_chunk, self.kernel_args(scene), x, v,
                                   step0, chunk)
        return super().stepper(scene, pinned, x, v, step0, boundary_layers=boundary_layers,
                               chunk=chunk)

    def describe(self) -> dict:
        return {"name": self.name, "target": self.target, "k_steps": 1, "kind": self.kind,
                "hidden": int(self.hidden), "depth": int(self.depth),
                "activation": self.activation, "scale": self.scale}

    def learned_exponents(self) -> dict:
        """The elastic scale's exponents per raw log-material input (a power law: scale ~
        prod value_i ^ a_i; Hooke's law has 1 on the family's k/m and on the spacing)."""
        st = self.stats_
        out = {}
        for k, net in enumerate(self.nets_):
            w = net.scale_head.weight.detach().numpy()[0] @ np.asarray(st["z_whiten"])
            out[cloth.FAMILIES[k]] = {n: float(a) for n, a in zip(MATERIAL_NAMES, w, strict=True)}
        return out

    def n_weights(self) -> int:
        return int(sum(p.numel() for p in self.nets_.parameters()))

    # ------------------------------------------------------------------ store
    def to_state(self) -> dict:
        state = {"nets." + k: v for k, v in self.nets_.state_dict().items()}
        for key in ("e_mean", "e_std", "z_mean", "z_whiten"):
            state["stats." + key] = torch.tensor(self.stats_[key], dtype=torch.float64)
        state["stats.y_rms"] = torch.tensor([self.stats_["y_rms"]], dtype=torch.float64)
        state["history"] = torch.tensor(self.history_, dtype=torch.float64)
        return state

    @classmethod
    def from_state(cls, params: dict, state: dict, n_features: int, n_outputs: int
                   ) -> ForceNet:
        est = cls(**params)
        est._check()
        if n_features != 2 + N_MATERIAL or n_outputs != 1:
            raise ValueError(f"forcenet record says {n_features} inputs / {n_outputs} "
                             f"outputs; this forcenet has {2 + N_MATERIAL} / 1")
        est.stats_ = {k: state["stats." + k].numpy().tolist()
                      for k in ("e_mean", "e_std", "z_mean", "z_whiten")}
        est.stats_["y_rms"] = float(state["stats.y_rms"][0])
        nets = est._new_nets()
        nets.load_state_dict({k[5:]: v for k, v in state.items() if k.startswith("nets.")},
                             strict=True)
        est.nets_ = nets.eval()
        est.history_ = [float(t) for t in state.get("history", torch.zeros(0))]
        est.n_features_in_, est.n_outputs_ = n_features, n_outputs
        return est
