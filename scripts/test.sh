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
extra=("$@")
# run_leg N TIMEOUT LABEL TESTS...: pytest on N ranks (scripts/mpirun.sh: plain mpiexec
# unless N exceeds the cores), the tests not marked serial_only; rank 1's log on failure
run_leg() {
  local n=$1 limit=$2 label=$3
  shift 3
  echo "== pytest, $n ranks$label"
  local logdir rc
  logdir=$(mktemp -d)
  set +e
  timeout "$limit" bash scripts/mpirun.sh -n "$n" bash scripts/rank_pytest.sh "$logdir" -q \
    -m "not serial_only" "$@" "${extra[@]}"
  rc=$?
  set -e
  if [ $rc -ne 0 ]; then
    echo "== $n-rank pytest failed (exit $rc); rank 1 output:"
    cat "$logdir"/rank1.log || true
  fi
  return $rc
}
run_leg 2 1200 "" tests || exit $?
run_leg 3 600 " (3 x 1): the rank-count and band tests" tests/run/test_ranks.py tests/method/test_band.py \
  || exit $?
run_leg 4 900 " (2 x 2): the decomposition tests" tests/run/test_ranks.py tests/method/test_band.py \
  tests/domain/test_transfers_parallel.py tests/run/test_restart.py tests/domain/test_balance.py \
  tests/method/test_direct_solver.py
