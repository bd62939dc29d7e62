"""MPI plumbing shared by every stage: the communicator, abort-on-error, dynamic work.

Stages take a communicator argument; `world()` is only called at the command-line edge. A
failure on one rank must end the whole job with that rank's message, never a hang: every
command runs under `abort_on_error`, which prints the traceback tagged with the rank and calls
`Abort`. Work is handed out dynamically through a one-sided atomic counter (`WorkCounter`), so
a rank that finishes early simply takes the next item: no master rank idles.
"""

from __future__ import annotations

import contextlib
import os
import sys
import traceback
from collections.abc import Iterator

from mpi4py import MPI


def world() -> MPI.Comm:
    """COMM_WORLD (a correct single-rank communicator when run without mpiexec)."""
    return MPI.COMM_WORLD


@contextlib.contextmanager
def abort_on_error(comm: MPI.Comm) -> Iterator[None]:
    """Run a block; on an exception print it with the rank and abort every rank.

    With a single rank the exception propagates normally (clear error, normal exit code).
    `SystemExit` (argparse, explicit exits) is left alone on every rank.
    """
    try:
        yield
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - any failure must end all ranks
        if comm.Get_size() == 1:
            raise
        msg = "".join(traceback.format_exception(exc))
        sys.stderr.write(f"[rank {comm.Get_rank()}/{comm.Get_size()}] error:\n{msg}")
        sys.stderr.flush()
        comm.Abort(1)


class WorkCounter:
    """A shared counter: `next()` atomically returns 0, 1, 2, ... across all ranks.

    Uses an MPI window on rank 0 with `Fetch_and_op` (passive target), so handing out an item
    needs no cooperation from any other rank. Create and `free()` collectively.
    """

    def __init__(self, comm: MPI.Comm):
        self.comm = comm
        itemsize = MPI.INT64_T.Get_size()
        size = itemsize if comm.Get_rank() == 0 else 0
        self.win = MPI.Win.Allocate(size, itemsize, comm=comm)
        if comm.Get_rank() == 0:
            self.win.Lock(0)
            self.win.Put([bytearray(itemsize), MPI.BYTE], 0)
            self.win.Unlock(0)
        comm.Barrier()
        import numpy as np

        self._one = np.ones(1, dtype=np.int64)
        self._out = np.zeros(1, dtype=np.int64)

    def next(self) -> int:
        self.win.Lock(0)
        self.win.Fetch_and_op([self._one, MPI.INT64_T], [self._out, MPI.INT64_T], 0, 0,
                              MPI.SUM)
        self.win.Unlock(0)
        return int(self._out[0])

    def free(self) -> None:
        self.comm.Barrier()
        self.win.Free()


def dynamic_items(comm: MPI.Comm, n_items: int) -> Iterator[int]:
    """Yield the item indices this rank takes, handed out dynamically across ranks."""
    counter = WorkCounter(comm)
    try:
        while True:
            i = counter.next()
            if i >= n_items:
                break
            yield i
    finally:
        counter.free()


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (rank 0 picks it, then broadcasts)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rank_env_threads() -> None:
    """Keep each rank on one thread unless the user set otherwise (ranks are the parallelism)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, "1")
