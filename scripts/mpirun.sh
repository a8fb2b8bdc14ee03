#!/usr/bin/env bash
# mpiexec that stays fast with more ranks than cores.
#
#   bash scripts/mpirun.sh -n 4 .venv/bin/python -m gimp_par case.toml
#
# MPICH's progress engine spins while a rank waits; with more ranks than cores the
# spinning ranks starve the working ones (a 4-rank run on 2 cores: 20x slower). When
# -n exceeds the cores, this puts libmpi_yield (scripts/mpi_yield.c, built by
# scripts/bootstrap.sh into the venv) in front of MPICH, so that waiting ranks yield
# their core (docs/performance.md gives the measured cost). Otherwise it is plain
# mpiexec.mpich. GIMP_PAR_YIELD=1 forces the library on, 0 off.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${GIMP_PAR_VENV:-$root/.venv}
lib=$venv/lib/libmpi_yield.so
n=1
args=("$@")
for ((k = 0; k < ${#args[@]}; k++)); do
  case ${args[k]} in
    -n|-np) n=${args[k + 1]:-1} ;;
  esac
done
yield=${GIMP_PAR_YIELD:-auto}
if [ "$yield" = auto ]; then
  if [ "$n" -gt "$(nproc)" ]; then yield=1; else yield=0; fi
fi
if [ "$yield" = 1 ]; then
  if [ ! -f "$lib" ]; then
    echo "scripts/mpirun.sh: $lib is missing: run scripts/bootstrap.sh" >&2
    exit 2
  fi
  export LD_PRELOAD="$lib${LD_PRELOAD:+:$LD_PRELOAD}"
fi
exec mpiexec.mpich "$@"
