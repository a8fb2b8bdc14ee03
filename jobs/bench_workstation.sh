#!/usr/bin/env bash
# Step benchmark on a workstation: the named dam breaks on 1 and 2 ranks.
#
#   bash jobs/bench_workstation.sh [OUTDIR]            # default OUTDIR = runs/bench
#
# Environment (all optional):
#   CASES    named cases, default "dam_break_a40 dam_break_a80 dam_break_a160"
#            (add dam_break_a320, and PER_CELL=2 for ~0.2M / ~0.8M particles)
#   RANKS    rank counts, default "1 2"
#   STEPS    measured steps, default 50;  WARMUP  warm-up steps, default 5
#   PER_CELL particles per cell each way, default 1
#   EXTRA    further arguments for gimp_par.bench (e.g. PETSc options)
# Writes OUTDIR/<case>[_pcK]_n<ranks>.json and .txt (the printed table); each command
# is echoed before it runs. Stops at the first failing run.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
out=${1:-runs/bench}
cases=${CASES:-"dam_break_a40 dam_break_a80 dam_break_a160"}
ranks=${RANKS:-"1 2"}
steps=${STEPS:-50}
warmup=${WARMUP:-5}
per_cell=${PER_CELL:-1}
py=${GIMP_PAR_VENV:-$root/.venv}/bin/python
mpiexec=${MPIEXEC:-mpiexec.mpich}
mkdir -p "$out"
suffix=""
[ "$per_cell" != 1 ] && suffix="_pc$per_cell"
for c in $cases; do
  for n in $ranks; do
    stem="$out/${c}${suffix}_n${n}"
    # shellcheck disable=SC2086  # EXTRA is a word list on purpose
    cmd=("$mpiexec" -n "$n" "$py" -m gimp_par.bench "$c" --steps "$steps" --warmup "$warmup"
         --per-cell "$per_cell" --json "$stem.json" ${EXTRA:-})
    echo "+ ${cmd[*]}"
    "${cmd[@]}" | tee "$stem.txt"
  done
done
echo "results in $out"
