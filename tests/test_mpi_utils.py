"""The MPI plumbing every stage relies on: dynamic work handout and abort-on-error."""

import textwrap

import pytest
from mpirun import run_mpi


@pytest.mark.mpi(min_size=2)
def test_dynamic_items_hand_out_each_item_once_collectively():
    from mpi4py import MPI

    from swatch.mpi import dynamic_items

    comm = MPI.COMM_WORLD
    mine = list(dynamic_items(comm, 37))
    everyone = comm.allgather(mine)
    flat = sorted(i for part in everyone for i in part)
    assert flat == list(range(37))


def test_dynamic_items_balance_uneven_work(tmp_path):
    """A slow rank takes fewer items: work is handed out on demand, not pre-split."""
    script = tmp_path / "work.py"
    script.write_text(textwrap.dedent("""
        import time
        from mpi4py import MPI
        from swatch.mpi import dynamic_items
        comm = MPI.COMM_WORLD
        mine = []
        for i in dynamic_items(comm, 40):
            mine.append(i)
            time.sleep(0.05 if comm.rank == 0 else 0.005)
        counts = comm.gather(len(mine))
        items = comm.gather(mine)
        if comm.rank == 0:
            flat = sorted(i for m in items for i in m)
            assert flat == list(range(40)), flat
            print("COUNTS", *counts)
    """))
    out = run_mpi(2, [str(script)], timeout=120).stdout
    slow, fast = map(int, out.split("COUNTS")[1].split())
    assert slow + fast == 40 and fast > 2 * slow


def test_exception_on_one_rank_ends_the_job_with_its_message(tmp_path):
    script = tmp_path / "fail.py"
    script.write_text(textwrap.dedent("""
        from mpi4py import MPI
        from swatch.mpi import abort_on_error
        comm = MPI.COMM_WORLD
        with abort_on_error(comm):
            if comm.rank == 1:
                raise OSError("disk full on rank one")
            comm.Barrier()  # rank 0 would wait forever without the abort
    """))
    proc = run_mpi(2, [str(script)], timeout=60, check=False)
    assert proc.returncode != 0
    assert "disk full on rank one" in proc.stderr and "[rank 1/2]" in proc.stderr


def test_an_error_every_rank_hits_is_printed_once_even_if_rank_zero_is_late(tmp_path):
    """Rank 1 gets there first; its non-zero exit aborts the job, but not before rank 0's
    one-line message is out (without the meeting in `collective_exit` it is lost)."""
    script = tmp_path / "late.py"
    script.write_text(textwrap.dedent("""
        import sys, time
        from mpi4py import MPI
        from swatch.mpi import collective_error
        comm = MPI.COMM_WORLD
        if comm.rank == 0:
            time.sleep(0.5)
            print("rank 0 result line")
        sys.exit(collective_error(comm, "demo", ValueError("bad key: wind.speeed")))
    """))
    proc = run_mpi(2, [str(script)], timeout=60, check=False)
    assert proc.returncode == 2
    assert proc.stderr.count("swatch demo: error: bad key: wind.speeed") == 1
    assert "rank 0 result line" in proc.stdout
