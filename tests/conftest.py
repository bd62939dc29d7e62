import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


# the longest files start first, longest first (one core, `--durations`, the 60 slowest
# tests of a 924 s pass summed per file: preemption 206 s, pipeline 126 s, rollout 97 s, then
# 64-15 s), so the xdist workers of jobs/test.sh, handed whole files in this order, end
# together instead of one running a long file alone at the end
_FIRST = ("test_preemption.py", "test_pipeline.py", "test_rollout.py", "test_reliability.py",
          "test_bad_input.py", "test_evaluate.py", "test_train_mpi.py", "test_cli.py",
          "test_generate_mpi.py", "test_forcenet.py", "test_dataset_mpi.py", "test_subspace.py")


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
