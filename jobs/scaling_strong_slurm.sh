#!/usr/bin/env bash
# Slurm template: strong scaling, the same case on 1, 2, 4, ... ranks.
#
#   sbatch --nodes=4 --ntasks-per-node=32 jobs/scaling_strong_slurm.sh [CASE] [OUTDIR]
#
# CASE: a gimp_par.bench name (dam_break_a40 ... dam_break_a320) or a case file; default
# dam_break_a320 with PER_CELL=2 (819,200 particles, 1.6 M cells). Runs the benchmark on
# every power of two up to SLURM_NTASKS inside one allocation (so every point sees the
# same nodes), then writes OUTDIR/scaling.{md,csv,png} with gimp_par.scaling.
# Edit the #SBATCH lines for your cluster. Bind ranks to cores (MPI busy-waits: an
# oversubscribed core slows a solve 10x or more).
#SBATCH --job-name=gimp_par-strong
#SBATCH --time=01:00:00
#SBATCH --exclusive
#SBATCH --output=gimp_par-strong-%j.log
set -euo pipefail
case_name=${1:-dam_break_a320}
out=${2:-runs/scaling-strong-${SLURM_JOB_ID:-local}}
root=${SLURM_SUBMIT_DIR:-$(pwd)}
py=${GIMP_PAR_VENV:-$root/.venv}/bin/python
ntasks=${SLURM_NTASKS:-2}
mkdir -p "$out/strong"
n=1
while [ "$n" -le "$ntasks" ]; do
  srun --ntasks="$n" --cpu-bind=cores "$py" -m gimp_par.bench "$case_name" \
    --per-cell "${PER_CELL:-2}" --steps "${STEPS:-10}" --warmup "${WARMUP:-3}" \
    --json "$out/strong/n$n.json" > "$out/strong/n$n.txt"
  n=$((n * 2))
done
"$py" -m gimp_par.scaling --strong "$out/strong" --out "$out"
