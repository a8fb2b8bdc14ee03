#!/usr/bin/env bash
# The whole test suite: lint, then pytest on 1 rank, then pytest under `mpiexec -n 2`, then
# the rank-count and band tests on 3 ranks (3 x 1) and the decomposition tests on 4 ranks
# (2 x 2; scripts/mpirun.sh lets the oversubscribed ranks yield their cores).
# Sets up the stack first (scripts/bootstrap.sh, seconds when it is in place).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/bootstrap.sh
venv=${GIMP_PAR_VENV:-$root/.venv}
py=$venv/bin/python
export PATH="$venv/bin:$PATH"
echo "== ruff"
"$venv/bin/ruff" check gimp_par tests
echo "== pytest, 1 rank"
"$py" -m pytest -q tests "$@"
echo "== pytest, 2 ranks (mpiexec -n 2)"
logdir=$(mktemp -d)
set +e
timeout 1200 mpiexec.mpich -n 2 bash scripts/rank_pytest.sh "$logdir" -q -m "not serial_only" tests "$@"
rc=$?
set -e
if [ $rc -ne 0 ]; then
  echo "== 2-rank pytest failed (exit $rc); rank 1 output:"
  cat "$logdir"/rank1.log || true
  exit $rc
fi
echo "== pytest, 3 ranks (3 x 1): the rank-count and band tests"
logdir=$(mktemp -d)
set +e
timeout 600 bash scripts/mpirun.sh -n 3 bash scripts/rank_pytest.sh "$logdir" -q -m "not serial_only" \
  tests/test_ranks.py tests/test_band.py "$@"
rc=$?
set -e
if [ $rc -ne 0 ]; then
  echo "== 3-rank pytest failed (exit $rc); rank 1 output:"
  cat "$logdir"/rank1.log || true
  exit $rc
fi
echo "== pytest, 4 ranks (2 x 2): the decomposition tests"
logdir=$(mktemp -d)
set +e
timeout 900 bash scripts/mpirun.sh -n 4 bash scripts/rank_pytest.sh "$logdir" -q -m "not serial_only" \
  tests/test_ranks.py tests/test_band.py tests/test_transfers_parallel.py tests/test_restart.py \
  tests/test_balance.py tests/test_direct_solver.py "$@"
rc=$?
set -e
if [ $rc -ne 0 ]; then
  echo "== 4-rank pytest failed (exit $rc); rank 1 output:"
  cat "$logdir"/rank1.log || true
fi
exit $rc
