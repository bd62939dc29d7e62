import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def pytest_collection_modifyitems(config, items):
    """Under `--with-mpi` on more than one rank, run only `@pytest.mark.mpi` tests.

    pytest-mpi 0.6 runs unmarked tests too when `--with-mpi --only-mpi` are combined; those
    tests (some launch their own mpiexec) must run once, in the serial pass.
    """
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
