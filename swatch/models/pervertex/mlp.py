"""Torch (CPU) MLP, trained data-parallel across MPI ranks.

Equivalence with one rank by construction: the global row order is the concatenation of the
ranks' rows in rank order; every epoch draws ONE permutation of all N rows from
default_rng([seed, epoch]), and global batch b is the same set of rows whatever the rank count.
Each rank computes the summed squared error of the batch rows it holds, gradients are summed
across ranks (mpi4py Allreduce, backend="mpi", the default; or torch.distributed's gloo
all_reduce, backend="gloo") and divided by the GLOBAL batch size, so every rank applies the
same step as a single rank would, up to float32 summation order. Ranks start from the same
seeded weights (then broadcast from rank 0) and hold identical models throughout.

Default by measurement (`swatch bench train`, 2 ranks on this 2-core machine): gloo gave
1.23-1.74x over five runs (cause not isolated: its localhost transport, with two compute
ranks on two cores), mpi4py's Allreduce 1.75-1.89x in the same runs. For gloo,
the process group is initialised from the MPI ranks: rank 0 picks a free port and broadcasts
it with mpi4py; the address is $MASTER_ADDR, else 127.0.0.1 when all ranks share a host, else rank
0's host name. A checkpoint (model + optimiser state + epoch, torch format read back with
weights_only=True) is written atomically after every epoch; a rerun of the same fit resumes
from it and ends bit-identical to an uninterrupted run.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from swatch.learn.scaling import Standardizer, check_xy
from swatch.learn.torchfit import (  # noqa: F401 (shared by every torch model)
    _ACTIVATIONS,
    CHECKPOINT_NAME,
    _flat,
    _read_checkpoint,
    _Reducer,
    _resume_checkpoint,
    _unflat_,
    _write_checkpoint,
    build_net,
    run_epoch,
    stop_after_epoch,
)


class MLPRegressor:
    """Per-vertex MLP on standardised features/targets; `predict` maps raw to raw."""

    kind = "mlp"

    def __init__(self, hidden: int = 128, depth: int = 3, activation: str = "relu",
                 lr: float = 1e-3, weight_decay: float = 0.0, batch_size: int = 4096,
                 epochs: int = 20, schedule: str = "cosine", seed: int = 0,
                 backend: str = "mpi"):
        self.hidden = hidden
        self.depth = depth
        self.activation = activation
        self.lr = lr
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.epochs = epochs
        self.schedule = schedule
        self.seed = seed
        self.backend = backend

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in (
            "hidden", "depth", "activation", "lr", "weight_decay", "batch_size", "epochs",
            "schedule", "seed", "backend")}

    def _check(self) -> None:
        if self.schedule not in ("cosine", "constant"):
            raise ValueError(f"schedule must be 'cosine' or 'constant', got {self.schedule!r}")
        for name in ("hidden", "batch_size", "epochs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if int(self.depth) < 0 or not self.lr > 0:
            raise ValueError(f"need depth >= 0 and lr > 0, got {self.depth!r}, {self.lr!r}")

    def _lr_at(self, step: int, total: int) -> float:
        if self.schedule == "constant":
            return float(self.lr)
        return float(self.lr) * 0.5 * (1.0 + math.cos(math.pi * step / max(total, 1)))

    def fit(self, X, Y, comm=None, stats: dict | None = None, *,
            checkpoint_dir: str | Path | None = None, threads: int | None = 1,
            on_epoch: Callable[[int, float], None] | None = None,
            init_from: MLPRegressor | None = None,
            on_batch: Callable[[int, int, int], None] | None = None,
            should_stop: Callable[[], int] | None = None) -> MLPRegressor:
        """Train; `checkpoint_dir` enables per-epoch checkpoints and resume; `on_epoch(epoch,
        train_mse)` is called on every rank after each epoch (logging, tests); `init_from` (a
        fitted MLP of the same shape) warm-starts the weights (fresh optimiser), as the
        pushforward rounds of `swatch train` do. `on_batch(epoch, step, steps)` after every
        batch (progress); `should_stop()` (collective, e.g. `swatch.core.signals.agreed`) after each
        epoch's checkpoint: a non-zero answer raises `swatch.core.signals.Preempted` on every rank,
        the checkpoint kept for the rerun."""
        X, Y = check_xy(X, Y)
        self._check()
        if threads:
            torch.set_num_threads(int(threads))
        sc = Standardizer.from_fit(X, Y, comm, stats)
        rank = 0 if comm is None else comm.Get_rank()
        counts = [X.shape[0]] if comm is None else comm.allgather(X.shape[0])
        n_total, offset = int(sum(counts)), int(sum(counts[:rank]))
        if n_total == 0:
            raise ValueError("MLP fit: no training rows on any rank")
        n_out = Y.shape[1]
        Xs = torch.from_numpy(sc.tx(X, np.float32))
        Ts = torch.from_numpy(sc.ty(Y, np.float32))
        torch.manual_seed(int(self.seed))
        net = build_net(X.shape[1], n_out, self.hidden, self.depth, self.activation)
        params = list(net.parameters())
        for p in params:  # a rank holding no row of a batch still contributes (zero) grads
            p.grad = torch.zeros_like(p)
        opt = torch.optim.AdamW(params, lr=float(self.lr), weight_decay=float(self.weight_decay))
        if init_from is not None:
            net.load_state_dict(init_from.net_.state_dict())
        fingerprint = self._fingerprint(n_total, X.shape[1], n_out, sc,
                                        None if init_from is None else init_from.net_)
        ckpt = None if checkpoint_dir is None else Path(checkpoint_dir) / CHECKPOINT_NAME
        start_epoch, history = 0, []
        reducer = _Reducer(comm, self.backend)
        try:
            state = _resume_checkpoint(ckpt, comm, fingerprint, net, opt)
            if state is not None:
                start_epoch, history = int(state["epoch"]) + 1, list(state["history"])
            with torch.no_grad():  # identical start on every rank, whatever the seeding did
                flat = reducer.broadcast_(_flat([p.data for p in params]))
                _unflat_(flat, [p.data for p in params])
            B = int(self.batch_size)
            steps = math.ceil(n_total / B)
            total = steps * int(self.epochs)
            lo, hi = offset, offset + X.shape[0]
            def batch_loss(gb, s):  # this rank's rows of global batch s
                local = torch.from_numpy(gb[(gb >= lo) & (gb < hi)] - lo)
                sse = torch.zeros(())
                if local.numel():
                    err = net(Xs[local]) - Ts[local]
                    sse = (err * err).sum()
                    (sse / (gb.size * n_out)).backward()
                return sse, local.numel() * n_out

            for epoch in range(start_epoch, int(self.epochs)):
                perm = np.random.default_rng([int(self.seed), epoch]).permutation(n_total)
                net.train()
                sse_epoch, _ = run_epoch(
                    params, opt, reducer, perm, B, batch_loss,
                    lambda s, e=epoch: self._lr_at(e * steps + s, total),
                    on_batch=None if on_batch is None else
                    (lambda s, n, e=epoch: on_batch(e, s, n)))
                history.append(sse_epoch / (n_total * n_out))
                if ckpt is not None:
                    _write_checkpoint(ckpt, comm, {
                        "model": net.state_dict(), "optimizer": opt.state_dict(),
                        "epoch": epoch, "history": history, "fingerprint": fingerprint})
                if on_epoch is not None:
                    on_epoch(epoch, history[-1])
                if should_stop is not None and epoch + 1 < int(self.epochs):
                    stop_after_epoch(should_stop(), ckpt, f"epoch {epoch + 1} of {self.epochs}")
        finally:
            reducer.close()
        net.eval()
        self.net_ = net
        self.scaler_ = sc
        self.history_ = history
        self.n_features_in_ = X.shape[1]
        self.n_outputs_ = n_out
        self.n_samples_ = n_total
        self.n_steps_ = steps * int(self.epochs)
        return self

    def _fingerprint(self, n, n_in, n_out, sc: Standardizer, init=None) -> str:
        h = hashlib.sha256(json.dumps([self.get_params(), n, n_in, n_out],
                                      sort_keys=True, default=str).encode())
        for a in sc.to_arrays().values():
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
        if init is not None:
            for t in init.state_dict().values():
                h.update(t.detach().numpy().tobytes())
        return h.hexdigest()

    def predict(self, X, batch: int = 65536) -> np.ndarray:
        X = check_xy(X, n_features=self.n_features_in_)
        Z = self.scaler_.tx(X, np.float32)
        out = np.empty((X.shape[0], self.n_outputs_), np.float64)
        with torch.no_grad():
            for s in range(0, X.shape[0], batch):
                out[s:s + batch] = self.net_(torch.from_numpy(Z[s:s + batch])).numpy()
        return self.scaler_.inv_y(out)

    def parameters_vector(self) -> np.ndarray:
        """All weights as one float array (for equality checks across runs)."""
        return _flat([p.detach() for p in self.net_.parameters()]).numpy().copy()

    # -- store (torch state_dict, read back with weights_only=True; see swatch.models.weights) --
    def to_state(self) -> dict:
        state = {"net." + k: v for k, v in self.net_.state_dict().items()}
        for k, a in self.scaler_.to_arrays().items():
            state[k] = torch.from_numpy(np.asarray(a, np.float64))
        state["history"] = torch.tensor(self.history_, dtype=torch.float64)
        return state

    @classmethod
    def from_state(cls, params: dict, state: dict, n_features: int, n_outputs: int
                   ) -> MLPRegressor:
        est = cls(**params)
        net = build_net(n_features, n_outputs, est.hidden, est.depth, est.activation)
        sd = {k[4:]: v for k, v in state.items() if k.startswith("net.")}
        net.load_state_dict(sd, strict=True)  # shape/key mismatch -> RuntimeError naming keys
        net.eval()
        est.net_ = net
        est.scaler_ = Standardizer.from_arrays({k: v.numpy() for k, v in state.items()
                                                if k.startswith("scaler_")})
        est.history_ = [float(v) for v in state.get("history", torch.zeros(0))]
        est.n_features_in_, est.n_outputs_ = n_features, n_outputs
        return est
