"""What every torch model here shares: the MLP body, the gradient reducer over MPI ranks
(mpi4py Allreduce or torch.distributed gloo initialised from the MPI ranks), flat parameter
vectors, and atomic checkpoints a rerun resumes from (torch format read back with
weights_only=True).

Data-parallel equivalence with one rank (`swatch.models.pervertex.mlp`, forcenet, subspace):
every epoch draws one permutation of all items from `default_rng([seed, epoch])`, global
batch b is the same items whatever the rank count, each rank sums the loss of the items it
holds, and the reducer sums the gradients before every rank applies the same step.

Default backend by measurement (`swatch bench train`, 2 ranks on this 2-core machine): gloo
gave 1.23-1.74x over five runs (cause not isolated: its localhost transport, with two compute
ranks on two cores), mpi4py's Allreduce 1.75-1.89x in the same runs. For gloo, rank 0 picks a
free port and broadcasts it with mpi4py; the address is $MASTER_ADDR, else 127.0.0.1 when all
ranks share a host, else rank 0's host name.
"""

from __future__ import annotations

import io
import os
import socket
from pathlib import Path

import torch
from torch import nn

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU, "gelu": nn.GELU}
CHECKPOINT_NAME = "checkpoint.pt"


def build_net(n_in: int, n_out: int, hidden: int, depth: int, activation: str) -> nn.Sequential:
    """`depth` hidden layers of `hidden` units (depth 0 is a linear map)."""
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(int(depth)):
        layers += [nn.Linear(width, int(hidden)), _ACTIVATIONS[activation]()]
        width = int(hidden)
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


class _Reducer:
    """Sums a flat float32 tensor over ranks: gloo process group, mpi4py, or nothing."""

    def __init__(self, comm, backend: str):
        self.comm, self.backend, self.owned = comm, backend, False
        self.size = 1 if comm is None else comm.Get_size()
        if self.size == 1:
            self.backend = "none"
            return
        if backend == "mpi":
            return
        if backend != "gloo":
            raise ValueError(f"backend must be 'gloo' or 'mpi', got {backend!r}")
        import torch.distributed as dist

        if dist.is_initialized():
            if dist.get_world_size() != self.size:
                raise RuntimeError("a torch.distributed group of another size is already active")
            return
        from swatch.core.mpi import free_port

        rank = comm.Get_rank()
        port = comm.bcast(free_port() if rank == 0 else None, root=0)
        hosts = comm.allgather(socket.gethostname())
        addr = os.environ.get("MASTER_ADDR") or ("127.0.0.1" if len(set(hosts)) == 1
                                                 else hosts[0])
        os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = addr, str(port)
        dist.init_process_group("gloo", init_method=f"tcp://{addr}:{port}", rank=rank,
                                world_size=self.size)
        self.owned = True

    def sum_(self, flat: torch.Tensor) -> torch.Tensor:
        if self.backend == "none":
            return flat
        if self.backend == "mpi":
            from mpi4py import MPI

            buf = flat.numpy()
            self.comm.Allreduce(MPI.IN_PLACE, buf, op=MPI.SUM)
            return flat
        import torch.distributed as dist

        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        return flat

    def broadcast_(self, flat: torch.Tensor) -> torch.Tensor:
        if self.backend == "none":
            return flat
        if self.backend == "mpi":
            self.comm.Bcast(flat.numpy(), root=0)
            return flat
        import torch.distributed as dist

        dist.broadcast(flat, src=0)
        return flat

    def close(self) -> None:
        if self.owned:
            import torch.distributed as dist

            dist.destroy_process_group()
            self.owned = False


def _flat(tensors) -> torch.Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def _unflat_(flat: torch.Tensor, tensors) -> None:
    i = 0
    for t in tensors:
        n = t.numel()
        t.copy_(flat[i:i + n].view_as(t))
        i += n


def _read_checkpoint(path: Path | None, comm) -> dict | None:
    """Rank 0 reads the bytes and broadcasts them (no shared file system needed)."""
    if path is None:
        return None
    rank = 0 if comm is None else comm.Get_rank()
    data = path.read_bytes() if rank == 0 and path.exists() else None
    if comm is not None and comm.Get_size() > 1:
        data = comm.bcast(data, root=0)
    if data is None:
        return None
    try:
        return torch.load(io.BytesIO(data), weights_only=True)
    except Exception as exc:
        raise ValueError(f"checkpoint {path} is unreadable ({type(exc).__name__}: {exc}); "
                         "delete it to start afresh") from None


def _resume_checkpoint(path: Path | None, comm, fingerprint: str, net, opt,
                       differs: str = "different data, stats or hyper-parameters"
                       ) -> dict | None:
    """This run's checkpoint loaded into `net` and `opt` (its whole state returned, or None
    if there is none); a checkpoint of another run (`fingerprint`) is refused by name."""
    state = _read_checkpoint(path, comm)
    if state is None:
        return None
    if state["fingerprint"] != fingerprint:
        raise ValueError(f"checkpoint {path} belongs to another training run ({differs}); "
                         "delete it or train into another --out")
    net.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    return state


def _write_checkpoint(path: Path, comm, state: dict) -> None:
    rank = 0 if comm is None else comm.Get_rank()
    if rank == 0:  # serialised in memory, written atomically (a full disk: one clean line)
        from swatch.core.atomic import write_bytes_atomic

        buf = io.BytesIO()
        torch.save(state, buf)
        write_bytes_atomic(path, buf.getvalue())
    if comm is not None and comm.Get_size() > 1:
        comm.Barrier()


def stop_after_epoch(sig: int, ckpt: Path | None, done: str) -> None:
    """Raise `Preempted` for a stop signal `sig` (0: none) agreed at an epoch boundary, after
    the epoch's checkpoint is written: the torch trainers' one way to end early (`done`, e.g.
    "epoch 3 of 40", is what the message says was finished)."""
    if sig:
        from swatch.core.signals import Preempted

        kept = f", checkpoint {ckpt} kept for the rerun" if ckpt else ""
        raise Preempted(f"{done} done{kept}", sig)


def run_epoch(params: list, opt, reducer: _Reducer, perm, batch_size: int, batch_loss,
              lr_at, *, per_count: bool = False, clip: float = 0.0, on_batch=None
              ) -> tuple[float, float]:
    """One epoch of data-parallel steps over the global batches of `perm` (the epoch's
    permutation of every item on every rank): what the MLP, forcenet and the subspace model
    share. For global batch s, `batch_loss(gb, s)` runs this rank's part of it (forward and
    backward of its own items, with its own scaling) and returns (the batch's loss sum, its
    item count) on this rank; the gradients and both sums are then summed over ranks in one
    reduction, divided by the global count if `per_count`, clipped to a global norm of `clip`
    if it is > 0, and every rank takes the same step at `lr_at(s)`. Returns the epoch's loss
    sum and count over every rank."""
    B = int(batch_size)
    steps = -(-len(perm) // B)
    loss, count = 0.0, 0.0
    for s in range(steps):
        gb = perm[s * B:(s + 1) * B]
        opt.zero_grad(set_to_none=False)
        lsum, n = batch_loss(gb, s)
        tail = [lsum.detach().reshape(1).to(params[0].dtype),
                torch.tensor([float(n)], dtype=params[0].dtype)]
        flat = reducer.sum_(_flat([p.grad for p in params] + tail))
        n_glob = float(flat[-1])
        _unflat_(flat[:-2] / n_glob if per_count else flat[:-2], [p.grad for p in params])
        loss += float(flat[-2])
        count += n_glob
        if clip and clip > 0:
            torch.nn.utils.clip_grad_norm_(params, float(clip))
        for g in opt.param_groups:
            g["lr"] = lr_at(s)
        opt.step()
        if on_batch is not None:
            on_batch(s, steps)
    return loss, count
