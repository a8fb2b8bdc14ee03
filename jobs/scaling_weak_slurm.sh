#!/usr/bin/env bash
# Slurm template: weak scaling, the dam break growing with the rank count.
#
#   sbatch --nodes=4 --ntasks-per-node=32 jobs/scaling_weak_slurm.sh [WEAK_AH] [OUTDIR]
#
# On N ranks the dam break has a/h = round(WEAK_AH * sqrt(N)) (default WEAK_AH = 160:
# 409,600 cells and 51,200 particles per rank), N = 1, 2, 4, ... up to SLURM_NTASKS.
# The tank is 4 a/h cells wide, at most 20000, so a/h <= 5000. Then gimp_par.scaling.
#SBATCH --job-name=gimp_par-weak
#SBATCH --time=01:00:00
#SBATCH --exclusive
#SBATCH --output=gimp_par-weak-%j.log
set -euo pipefail
weak_ah=${1:-160}
out=${2:-runs/scaling-weak-${SLURM_JOB_ID:-local}}
root=${SLURM_SUBMIT_DIR:-$(pwd)}
py=${GIMP_PAR_VENV:-$root/.venv}/bin/python
ntasks=${SLURM_NTASKS:-2}
mkdir -p "$out/weak"
n=1
while [ "$n" -le "$ntasks" ]; do
  ah=$("$py" -c "import math; print(round($weak_ah * math.sqrt($n)))")
  h=$("$py" -c "print(repr(0.146 / $ah))")
  srun --ntasks="$n" --cpu-bind=cores "$py" -m gimp_par.bench "$root/cases/dam_break_cfl.toml" \
    --set "grid.cell_size=$h" --set "particles.spacing=$h" \
    --steps "${STEPS:-10}" --warmup "${WARMUP:-3}" \
    --json "$out/weak/n$n.json" > "$out/weak/n$n.txt"
  n=$((n * 2))
done
"$py" -m gimp_par.scaling --weak "$out/weak" --out "$out"
