import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


# the longest files start first (one core, `--durations`: preemption 206 s, pipeline 126 s,
# rollout 97 s of a 924 s pass), so the xdist workers of jobs/test.sh, handed whole files in
# this order, end together instead of one running a long file alone at the end
_FIRST = ("test_preemption.py", "test_pipeline.py", "test_rollout.py")


def _file_rank(item) -> int:
    name = item.path.name
    return _FIRST.index(name) if name in _FIRST else len(_FIRST)


def pytest_collection_modifyitems(config, items):
    """Start the longest files first (order within a file is kept); under `--with-mpi` on
    more than one rank, run only `@pytest.mark.mpi` tests.

    pytest-mpi 0.6 runs unmarked tests too when `--with-mpi --only-mpi` are combined; those
    tests (some launch their own mpiexec) must run once, in the serial pass.
    """
    items.sort(key=_file_rank)  # stable
    if not config.getoption("--with-mpi", default=False):
        return
    from mpi4py import MPI

    if MPI.COMM_WORLD.Get_size() < 2:
        return
    keep = [it for it in items if it.get_closest_marker("mpi") is not None]
    dropped = [it for it in items if it.get_closest_marker("mpi") is None]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
    items[:] = keep
