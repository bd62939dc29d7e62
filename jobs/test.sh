#!/usr/bin/env bash
# Install swatch into ./.venv and run the whole test suite: serial pass (including the tests
# that launch real mpiexec jobs), then an in-process 2-rank pass of the @pytest.mark.mpi tests.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q -e '.[mpich,test]'
# h5dump (the HDF5 C library's own reader) checks that default shards need no h5py filter;
# the test fails, not skips, without it
if ! command -v h5dump >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    (apt-get update -qq && apt-get install -y -qq hdf5-tools) >/dev/null
  else
    echo "warning: h5dump missing (apt-get install hdf5-tools): its test will fail" >&2
  fi
fi
.venv/bin/ruff check .
export OMP_NUM_THREADS=1
# the serial pass on SWATCH_TEST_WORKERS pytest-xdist workers (default 2, one a core of the
# 2-core CI machine; 1 runs in one process): whole files to a worker, so module fixtures are
# built once; on one core the pass took 15 min on the slowest machine seen, on two about half
W=${SWATCH_TEST_WORKERS:-2}
echo "== serial pass (pytest on $W worker(s); multi-rank jobs launched with .venv/bin/mpiexec)"
if [ "$W" -gt 1 ]; then
  .venv/bin/python -m pytest -q -n "$W" --dist loadfile tests
else
  .venv/bin/python -m pytest -q tests
fi
echo "== 2-rank pass (mpiexec -n 2 pytest --with-mpi --only-mpi; rank 0 reports)"
set +e
.venv/bin/mpiexec -n 2 sh -c 'if [ "${PMI_RANK:-0}" = 0 ]; then
    exec .venv/bin/python -m pytest -q --with-mpi --only-mpi -p no:cacheprovider tests
  else
    exec .venv/bin/python -m pytest -q --with-mpi --only-mpi -p no:cacheprovider tests >/dev/null
  fi'
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "2-rank pass collected no tests: failing (the MPI pass must not silently skip)" >&2
  exit 1
fi
exit "$rc"
