#!/usr/bin/env bash
# Strong and weak scaling on a workstation with mpiexec, then the report.
#
#   bash jobs/scaling_workstation.sh [OUTDIR] [RANKS...]     # default runs/scaling, ranks 1 2
#
# Strong: the dam break at a/h = STRONG_AH (default 160: 51,200 particles, 409,600 cells)
# on every rank count. Weak: a/h = round(WEAK_AH * sqrt(N)) (default 80), so the cells
# per rank stay about constant. STEPS (default 10) measured steps after WARMUP (3).
# PER_CELL (default 1): K x K particles per cell in both (4 with STRONG_AH=160 is the
# million-particle configuration of docs/performance.md).
# Writes OUTDIR/strong/*.json, OUTDIR/weak/*.json and OUTDIR/scaling.{md,csv,png}.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
out=${1:-runs/scaling}
shift || true
ranks=("${@:-1 2}")
# shellcheck disable=SC2206  # split the default "1 2" into words
ranks=(${ranks[*]})
py=${GIMP_PAR_VENV:-$root/.venv}/bin/python
mpiexec=${MPIEXEC:-mpiexec.mpich}
steps=${STEPS:-10}
warmup=${WARMUP:-3}
strong_ah=${STRONG_AH:-160}
weak_ah=${WEAK_AH:-80}
per_cell=${PER_CELL:-1}
mkdir -p "$out/strong" "$out/weak"
for n in "${ranks[@]}"; do
  if [[ ! " 40 80 160 320 " =~ " $strong_ah " ]]; then
    echo "STRONG_AH must be 40, 80, 160 or 320" >&2; exit 2
  fi
  cmd=("$mpiexec" -n "$n" "$py" -m gimp_par.bench "dam_break_a$strong_ah"
       --per-cell "$per_cell" --steps "$steps" --warmup "$warmup" --json "$out/strong/n$n.json")
  echo "+ ${cmd[*]}"; "${cmd[@]}" > "$out/strong/n$n.txt"
  ah=$("$py" -c "import math; print(round($weak_ah * math.sqrt($n)))")
  h=$("$py" -c "print(repr(0.146 / $ah))")
  s=$("$py" -c "print(repr(0.146 / $ah / $per_cell))")
  # K x K per cell: the step is capped at 1e-3 / K s (the SPH term's limit, as the named
  # cases of gimp_par.bench)
  cap=()
  [ "$per_cell" != 1 ] && cap=(--set "time.dt_max=$("$py" -c "print(1e-3 / $per_cell)")")
  cmd=("$mpiexec" -n "$n" "$py" -m gimp_par.bench cases/dam_break_cfl.toml "${cap[@]}"
       --set "grid.cell_size=$h" --set "particles.spacing=$s"
       --steps "$steps" --warmup "$warmup" --json "$out/weak/n$n.json")
  echo "+ ${cmd[*]}   # a/h = $ah"; "${cmd[@]}" > "$out/weak/n$n.txt"
done
"$py" -m gimp_par.scaling --strong "$out/strong" --weak "$out/weak" --out "$out"
