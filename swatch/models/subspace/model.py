"""The `subspace` model: a PCA basis of one scene family's states and an MLP that advances the
reduced state K solver steps at a time (after Holden et al. 2019, "Subspace Neural Physics").

A per-vertex model evaluates a network for every vertex at every step, so on this solver it
can never be cheaper than the physics (docs/performance.md). Here the cloth's state is
`s = (q, qd)`: the coordinates of its free vertices' positions in the pin frame on C principal
components (`learn.pca`), and their velocities projected on the same components (the velocity
of a motion inside the subspace lies in it). One network evaluation maps

    z = (s - mu_s) / sigma_s,  inputs e(t), e(t + K dt), scene constants c
    s(t + K dt) = s(t) + sigma_D * net(z, e(t), e(t + K dt), c) + mu_D

where e are the scripted inputs (wind pull, handle offset and velocity; `subspace.family`), known
ahead of time, at both ends of the step. Its cost does not grow with the vertex count; decoding
to vertices is one matrix-vector product (`decode`).

Training (`fit`, data-parallel over MPI ranks like `learn.mlp`: one global permutation per
epoch, every global batch the same windows for any rank count, gradients summed with mpi4py):

- `epochs` epochs of one-step windows, then `unroll_epochs` epochs of windows of `unroll` model
  steps unrolled from the true state at the window start, the loss on every step and the
  gradient through the whole unroll, so the model learns to correct its own drift;
- Gaussian noise of `noise` x each component's standard deviation added to the window's start
  state (the targets stay the true trajectory), the references' second stability device;
- loss: squared error of the predicted states, position coordinates in metres (so it is the
  decoded vertex error) plus velocities scaled to the same size, and a share
  `component_weight` of the per-component standardised error so that small components are
  not left free to drift;
- the stability loss (`strain_weight` w > 0): w x the mean over the decoded cloth's
  structural and shear springs of `(max(|l / L - 1| - m, 0) / m)^2` (`strain_margin` m), on
  every unrolled step of the model's own states. The strain band enforces the same bound at
  rollout time; this asks the network to keep it, so the rollout needs no band. Its pull on
  the true states (they stretch past m too, rarely) is measured on the train scenes and
  recorded in model.json (`training.stability.strain_loss`);
- after every epoch the val scenes are rolled out in the reduced space over their whole
  stored horizon (no physics needed) and the epoch with the lowest mean val error is kept.

Rollout-only parameters (`ROLLOUT_PARAMS`, changed without retraining by `swatch derive`):
`project_strain` eps, `project_every` M, `project_sweeps` S keep the decoded cloth's
structural and shear springs within 1 +- eps of rest every M evaluations (at most S
Gauss-Seidel sweeps, then the positions are re-encoded; `subspace.strain_band`): the
state-space bound that keeps the model stable where training alone did not;
`project_tether` t adds tethers to it (every free vertex within 1 + t of its rest distance
from each pin, before the sweeps).

Inference runs in numpy float32 (measured: a 3x256 MLP on one vector takes 22 us in numpy
against 50 us through torch's per-call overhead); training in torch float32.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from swatch.learn.pca import PCABasis
from swatch.learn.torchfit import _ACTIVATIONS, build_net
from swatch.models.subspace.fit import SubspaceTraining
from swatch.models.subspace.trajectories import FamilySplit

#: the reduced state's second half: velocities projected on the basis, or the change of the
#: positions' coordinates over the last K steps (Holden et al.'s two frames)
STATES = ("velocity", "history")
#: parameters of the rollout only (`subspace.strain_band`): training ignores them, so a trained
#: model takes other values without retraining (`swatch derive`)
ROLLOUT_PARAMS = ("project_strain", "project_every", "project_sweeps", "project_tether")


def _np_act(name: str) -> Callable[[np.ndarray], np.ndarray]:
    if name == "relu":
        return lambda h: np.maximum(h, 0.0, out=h)
    if name == "tanh":
        return lambda h: np.tanh(h, out=h)
    if name == "silu":  # x sigmoid(x) through tanh: no overflow for large negative x
        half = np.float32(0.5)
        return lambda h: h * (half + half * np.tanh(half * h))
    if name == "gelu":  # torch's exact (erf) GELU
        from math import erf, sqrt

        verf = np.vectorize(erf, otypes=[np.float32])
        return lambda h: 0.5 * h * (1.0 + verf(h / np.float32(sqrt(2.0))))
    raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {name!r}")


class SubspaceModel(SubspaceTraining):
    """Basis + reduced dynamics of one scene family (scikit-learn conventions: hyper-
    parameters in `__init__`, `fit(data, comm)` returns self, learned state ends in `_`)."""

    kind = "subspace"
    ROLLOUT_PARAMS = ROLLOUT_PARAMS

    def __init__(self, n_components: int | None = None, energy: float | None = None,
                 k_steps: int = 50, state: str = "velocity", hidden: int = 256,
                 depth: int = 3, activation: str = "silu", lr: float = 1e-3,
                 unroll_lr: float | None = None, weight_decay: float = 0.0,
                 batch_size: int = 256, epochs: int = 20, unroll: int = 8,
                 unroll_epochs: int = 20, noise: float = 0.01, clip: float = 1.0,
                 sample_stride: int = 1, basis_stride: int = 1, basis_method: str = "auto",
                 velocity_weight: float = 1.0, component_weight: float = 0.1,
                 project_strain: float | None = None, project_every: int = 1,
                 project_sweeps: int = 10, project_tether: float | None = None,
                 strain_weight: float = 0.0, strain_margin: float = 0.1,
                 seed: int = 0, backend: str = "mpi"):
        self.n_components = n_components
        self.energy = energy
        self.k_steps = k_steps
        self.state = state
        self.hidden = hidden
        self.depth = depth
        self.activation = activation
        self.lr = lr
        self.unroll_lr = unroll_lr
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.epochs = epochs
        self.unroll = unroll
        self.unroll_epochs = unroll_epochs
        self.noise = noise
        self.clip = clip
        self.sample_stride = sample_stride
        self.basis_stride = basis_stride
        self.basis_method = basis_method
        self.velocity_weight = velocity_weight
        self.component_weight = component_weight
        self.project_strain = project_strain
        self.project_every = project_every
        self.project_sweeps = project_sweeps
        self.project_tether = project_tether
        self.strain_weight = strain_weight
        self.strain_margin = strain_margin
        self.seed = seed
        self.backend = backend

    _PARAMS = ("n_components", "energy", "k_steps", "state", "hidden", "depth", "activation",
               "lr", "unroll_lr", "weight_decay", "batch_size", "epochs", "unroll",
               "unroll_epochs", "noise", "clip", "sample_stride", "basis_stride",
               "basis_method", "velocity_weight", "component_weight", "project_strain",
               "project_every", "project_sweeps", "project_tether", "strain_weight",
               "strain_margin", "seed", "backend")
    #: parameters of models trained before DAgger moved out of the fit (read, then ignored)
    _LEGACY = ("dagger_rounds", "dagger_horizon", "dagger_every", "dagger_window",
               "dagger_epochs", "dagger_scene_stride", "dagger_max_stretch")

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in self._PARAMS}

    def set_params(self, **params) -> SubspaceModel:
        for k, v in params.items():
            if k not in self._PARAMS:
                raise ValueError(f"subspace: no parameter {k!r}")
            setattr(self, k, v)
        return self

    def band_settings(self) -> dict | None:
        """The strain band's settings as the rollout records them, or None without one."""
        if self.project_strain is None:
            return None
        out = {"eps": float(self.project_strain), "every": int(self.project_every),
               "sweeps": int(self.project_sweeps)}
        if self.project_tether is not None:
            out["tether"] = float(self.project_tether)
        return out

    def check_projection(self) -> None:
        """A clear error for a strain band the rollout cannot apply."""
        if self.project_strain is None:
            if self.project_tether is not None:
                raise ValueError("subspace: project_tether is part of the strain band: set "
                                 "project_strain too")
            return
        if self.project_tether is not None and not 0.0 <= float(self.project_tether) < 1.0:
            raise ValueError(f"subspace: project_tether must be in [0, 1) (a strain, e.g. "
                             f"0.01), got {self.project_tether!r}")
        if not 0.0 < float(self.project_strain) < 1.0:
            raise ValueError(f"subspace: project_strain must be in (0, 1) (a strain, e.g. "
                             f"0.01), got {self.project_strain!r}")
        if int(self.project_every) < 1 or int(self.project_sweeps) < 1:
            raise ValueError(f"subspace: project_every and project_sweeps must be >= 1, got "
                             f"{self.project_every!r}, {self.project_sweeps!r}")
        if self.state != "velocity":
            raise ValueError("subspace: the strain band (project_strain) re-encodes positions "
                             "and needs --state velocity")

    def _check(self, save_every: int) -> int:
        """K in saved frames; a clear error when save_every does not divide K."""
        K = int(self.k_steps)
        if K < 1:
            raise ValueError(f"subspace: k_steps={self.k_steps} must be >= 1")
        if K % int(save_every):
            raise ValueError(
                f"subspace: --k-steps {K} is not a multiple of the dataset's save_every "
                f"{save_every}: a K-step model learns from saved frame f to frame f + "
                f"K / save_every; use K = {save_every * max(1, round(K / save_every))} (or "
                f"another multiple of {save_every}), or regenerate with a save_every that "
                f"divides {K}")
        if self.n_components is None and self.energy is None:
            self.energy = 0.9999
        if self.state not in STATES:
            raise ValueError(f"subspace: state must be one of {STATES}, got {self.state!r}")
        for name in ("hidden", "batch_size", "unroll", "sample_stride", "basis_stride"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"subspace: {name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("epochs", "unroll_epochs", "depth"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"subspace: {name} must be >= 0, got {getattr(self, name)!r}")
        if int(self.epochs) + int(self.unroll_epochs) < 1:
            raise ValueError("subspace: epochs + unroll_epochs must be >= 1")
        self.check_projection()
        if not self.lr > 0 or self.noise < 0 or (self.unroll_lr is not None
                                                  and not self.unroll_lr > 0):
            raise ValueError(f"subspace: need lr > 0, unroll_lr > 0 and noise >= 0, got "
                             f"{self.lr}, {self.unroll_lr}, {self.noise}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"subspace: activation must be one of {sorted(_ACTIVATIONS)}")
        if not float(self.strain_weight) >= 0 or not 0.0 < float(self.strain_margin) < 1.0:
            raise ValueError(f"subspace: need strain_weight >= 0 and strain_margin in (0, 1) "
                             f"(a strain, e.g. 0.01), got {self.strain_weight!r}, "
                             f"{self.strain_margin!r}")
        return K // int(save_every)

    # ====================================================================== fitting
    def fit(self, data: FamilySplit, comm=None, *, checkpoint_dir: str | Path | None = None,
            threads: int | None = 1, log: Callable[[str], None] | None = None,
            basis_cache: str | Path | None = None) -> SubspaceModel:
        """Basis from the train scenes' positions, then the dynamics (see the module doc).
        `basis_cache`: a directory where the basis of this data is kept for other models."""
        k = self._check(data.save_every)
        if threads:
            torch.set_num_threads(int(threads))
        rank = 0 if comm is None else comm.Get_rank()
        say = (log or print) if rank == 0 else (lambda *a, **kw: None)
        ckdir = None if checkpoint_dir is None else Path(checkpoint_dir)
        dim = 3 * data.n_free
        self.family_ = data.family
        self.constants_ = list(data.constants)
        self.save_every_, self.dt_, self.width_ = data.save_every, data.dt, data.width
        self.n_free_ = data.n_free

        # ---- basis (cached in the checkpoint directory: a rerun after a kill skips it)
        self.basis_ = self._fit_basis(data, comm, dim, ckdir, basis_cache)
        C = self.basis_.n_components_
        say(f"  basis: {C} components ({self.basis_.method_}), energy "
            f"{self.basis_.energy_of(C):.6f}, fitted on {self.basis_.n_samples_} states")

        # ---- reduced trajectories of this rank's scenes
        train = self._reduce(data, data.train, k)
        val = self._reduce(data, data.val, k)
        self._fit_stats(train, k, comm)
        self._fit_dynamics(train, val, k, comm, ckdir, say)
        self.n_features_in_ = int(2 * C + 2 * len(self.time_inputs_) + len(self.constants_))
        self.n_outputs_ = int(self._n_out())
        return self

    def _n_out(self) -> int:
        C = self.basis_.n_components_
        return 2 * C if self.state == "velocity" else C

    def _step_consts(self) -> dict:
        """float32 constants of one model step in standardised state space (see `_advance`)."""
        C = self.basis_.n_components_
        f = np.float32
        if self.state == "velocity":
            return {"a": (self.d_std_ / self.s_std_).astype(f),
                    "b": (self.d_mean_ / self.s_std_).astype(f)}
        return {"sd": self.s_std_[C:].astype(f), "md": self.s_mean_[C:].astype(f),
                "se": self.d_std_.astype(f), "me": self.d_mean_.astype(f),
                "iq": (1.0 / self.s_std_[:C]).astype(f), "id": (1.0 / self.s_std_[C:]).astype(f)}

    def _advance(self, net, z, e0, e1, c, tc):
        """One model step in standardised state space (torch, batched).

        velocity: z' = z + out a + b (the state's change, de-standardised).
        history: with d = q(t) - q(t - K dt) and the predicted second difference e,
        q(t + K dt) = q(t) + d + e and the new difference is d + e."""
        out = net(torch.cat([z, e0, e1, c], dim=1))
        if self.state == "velocity":
            return z + out * tc["a"] + tc["b"]
        C = out.shape[1]
        step = z[:, C:] * tc["sd"] + tc["md"] + out * tc["se"] + tc["me"]
        return torch.cat([z[:, :C] + step * tc["iq"], (step - tc["md"]) * tc["id"]], dim=1)

    def _position_decode(self) -> tuple[np.ndarray, np.ndarray]:
        """float32 `(Uq, x0)` with free-vertex positions `x = x0 + z_q @ Uq` of a standardised
        state: the inference decode and the stability loss's."""
        C = self.basis_.n_components_
        U = self.basis_.components_
        return ((self.s_std_[:C, None] * U).astype(np.float32),
                (self.basis_.mean_ + self.s_mean_[:C] @ U).astype(np.float32))

    def _fingerprint(self, n_in: int, n_out: int) -> str:
        trained = {k: v for k, v in self.get_params().items() if k not in ROLLOUT_PARAMS}
        h = hashlib.sha256(json.dumps([trained, n_in, n_out, self.constants_,
                                       self.time_inputs_], sort_keys=True,
                                      default=str).encode())
        for a in (self.basis_.components_, self.s_mean_, self.s_std_, self.d_mean_,
                  self.d_std_, self.e_mean_, self.e_std_, self.c_mean_, self.c_std_):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
        return h.hexdigest()

    # ====================================================================== inference
    def _export(self) -> None:
        """numpy float32 copies of the network and the decode matrices (inference path)."""
        lin = [m for m in self.net_ if isinstance(m, torch.nn.Linear)]
        self._layers = [(m.weight.detach().numpy().T.astype(np.float32).copy(),
                         m.bias.detach().numpy().astype(np.float32).copy()) for m in lin]
        self._act = _np_act(self.activation)
        C = self.basis_.n_components_
        U = self.basis_.components_
        self._sc = {key: v.astype(np.float64) for key, v in self._step_consts().items()}
        # decode straight from the standardised state: x = x0 + z_q @ Uq, v = v0 + z_2 @ Uv
        self._Uq, self._x0 = self._position_decode()
        # ... and back (the strain band re-encodes positions): z_q = x @ Eq - eq
        self._Eq = (U / self.s_std_[:C, None]).T.astype(np.float32)
        self._eq = (U @ self.basis_.mean_ + self.s_mean_[:C]) / self.s_std_[:C]
        scale = 1.0 if self.state == "velocity" else 1.0 / (int(self.k_steps) * self.dt_)
        self._Uv = (scale * self.s_std_[C:, None] * U).astype(np.float32)
        self._v0 = (scale * self.s_mean_[C:] @ U).astype(np.float32)

    @property
    def n_components_(self) -> int:
        return self.basis_.n_components_

    def n_parameters(self) -> int:
        """Trainable parameters of the dynamics network."""
        return int(sum(p.numel() for p in self.net_.parameters()))

    def capacity(self) -> dict:
        """What the report's capacity sweep reads: components, K, width, depth, parameters."""
        return {"components": self.n_components_, "k_steps": int(self.k_steps),
                "hidden": int(self.hidden), "depth": int(self.depth),
                "parameters": self.n_parameters(),
                "basis_numbers": int(self.basis_.components_.size),
                "state_dim": 2 * self.n_components_, "state": self.state}

    def encode(self, x_rel: np.ndarray, v_rel: np.ndarray, x_prev: np.ndarray | None = None
               ) -> np.ndarray:
        """Standardised reduced state `z` (float64) of one pin-frame state `(D,)`; the
        `history` state also takes the positions K steps earlier (`x_prev`; None: the cloth
        was at rest there, as before a scene's first frame)."""
        U = self.basis_.components_
        q = (np.asarray(x_rel, np.float64) - self.basis_.mean_) @ U.T
        if self.state == "velocity":
            second = np.asarray(v_rel, np.float64) @ U.T
        else:
            qp = q if x_prev is None else (np.asarray(x_prev, np.float64) - self.basis_.mean_) @ U.T
            second = q - qp
        return (np.concatenate([q, second]) - self.s_mean_) / self.s_std_

    def standard_inputs(self, exo: np.ndarray) -> np.ndarray:
        """The used time inputs of `subspace.family.SceneInputs.at`, standardised, float32."""
        return ((np.asarray(exo)[self.time_inputs_] - self.e_mean_) / self.e_std_).astype(
            np.float32)

    def standard_constants(self, const: np.ndarray) -> np.ndarray:
        return ((np.asarray(const, np.float64) - self.c_mean_) / self.c_std_).astype(np.float32)

    def net_out(self, inp: np.ndarray) -> np.ndarray:
        """The network on one float32 input vector (numpy)."""
        h = inp
        last = len(self._layers) - 1
        for i, (W, b) in enumerate(self._layers):
            h = h @ W + b
            if i < last:
                h = self._act(h)
        return h

    def step(self, z: np.ndarray, e0: np.ndarray, e1: np.ndarray, c: np.ndarray) -> np.ndarray:
        """z(t + K dt) from z(t), standardised inputs at both ends and constants (the numpy
        twin of `_advance`)."""
        return self.advance_out(z, self.net_out(np.concatenate([z.astype(np.float32), e0, e1,
                                                                c])))

    def advance_out(self, z: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The new state from the network's output (float64 state, float32 output)."""
        k = self._sc
        if self.state == "velocity":
            return z + out * k["a"] + k["b"]
        C = out.shape[0]
        step = z[C:] * k["sd"] + k["md"] + out * k["se"] + k["me"]
        return np.concatenate([z[:C] + step * k["iq"], (step - k["md"]) * k["id"]])

    def decode(self, z: np.ndarray) -> np.ndarray:
        """Free-vertex positions `(D,)` float32, pin frame, of a standardised state."""
        C = self.basis_.n_components_
        return z[:C].astype(np.float32) @ self._Uq + self._x0

    def decode_velocity(self, z: np.ndarray) -> np.ndarray:
        """Free-vertex velocities `(D,)` float32, pin frame: the projected velocities, or the
        last K steps' mean velocity (`history`)."""
        C = self.basis_.n_components_
        return z[C:].astype(np.float32) @ self._Uv + self._v0

    # ====================================================================== storage
    def to_state(self) -> dict:
        """A plain dict of tensors (models.weights writes it; read back with weights_only)."""
        st = {"net." + k: v for k, v in self.net_.state_dict().items()}
        for k, a in self.basis_.to_arrays().items():
            st["basis." + k] = torch.from_numpy(np.asarray(a, np.float64))
        for k in ("s_mean_", "s_std_", "d_mean_", "d_std_", "e_mean_", "e_std_", "c_mean_",
                  "c_std_", "loss_weights_"):
            st["stats." + k] = torch.from_numpy(np.asarray(getattr(self, k), np.float64))
        st["stats.time_inputs_"] = torch.tensor(self.time_inputs_, dtype=torch.int64)
        return st

    def extra_meta(self) -> dict:
        """What model.json records beside the weights (swatch.models.store.save_model adds it)."""
        return {"family": self.family_, "constants": self.constants_,
                "time_inputs": [int(i) for i in self.time_inputs_],
                "save_every": int(self.save_every_), "dt": float(self.dt_),
                "width": float(self.width_), "n_free": int(self.n_free_),
                "basis": {"method": self.basis_.method_, "components": self.n_components_,
                          "energy": self.basis_.energy_of(self.n_components_),
                          "states": int(self.basis_.n_samples_),
                          "residual": float(self.basis_.residual_),
                          "total_variance": float(self.basis_.total_variance_),
                          "stride": int(self.basis_stride),
                          "cache": getattr(self, "basis_source_", None)},
                "capacity": self.capacity(), "best_epoch": int(self.best_epoch_)}

    @classmethod
    def from_state(cls, params: dict, state: dict, n_features: int, n_outputs: int,
                   meta: dict | None = None) -> SubspaceModel:
        meta = meta or {}
        est = cls(**{k: v for k, v in params.items() if k not in cls._LEGACY})
        basis = {k[6:]: v.numpy() for k, v in state.items() if k.startswith("basis.")}
        est.basis_ = PCABasis.from_arrays(
            {"n_components": params.get("n_components"), "energy": params.get("energy"),
             "method": params.get("basis_method", "auto"), "seed": params.get("seed", 0)},
            basis, meta["basis"]["method"])
        for k, v in state.items():
            if k.startswith("stats.") and k != "stats.time_inputs_":
                setattr(est, k[6:], v.numpy().astype(np.float64))
        est.time_inputs_ = [int(i) for i in state["stats.time_inputs_"].tolist()]
        C2 = 2 * est.basis_.n_components_
        est.constants_ = list(meta.get("constants", []))
        n_in = C2 + 2 * len(est.time_inputs_) + len(est.constants_)
        if n_in != int(n_features) or est._n_out() != int(n_outputs):
            raise ValueError(f"subspace weights: {n_in} inputs / {est._n_out()} outputs, "
                             f"model.json records {n_features} / {n_outputs}")
        net = build_net(n_in, est._n_out(), est.hidden, est.depth, est.activation)
        net.load_state_dict({k[4:]: v for k, v in state.items() if k.startswith("net.")},
                            strict=True)
        net.eval()
        est.net_ = net
        missing = [k for k in ("family", "save_every", "dt", "width", "n_free", "basis",
                               "constants") if k not in meta]
        if missing:  # a record without them cannot say which cloth, grid or time step it is
            raise ValueError(f"subspace model.json lacks {', '.join(missing)}")
        est.family_ = meta["family"]
        est.save_every_ = int(meta["save_every"])
        est.dt_ = float(meta["dt"])
        est.width_ = float(meta["width"])
        est.n_free_ = int(meta["n_free"])
        est.best_epoch_ = int(meta.get("best_epoch", -1))
        est.history_ = list(meta.get("training", {}).get("history", []))
        est.n_features_in_, est.n_outputs_ = int(n_features), int(n_outputs)
        est._export()
        return est
