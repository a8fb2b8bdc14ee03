#!/usr/bin/env bash
# The whole test suite: lint, then pytest on 1 rank, then pytest under `mpiexec -n 2`.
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
fi
exit $rc
