#!/usr/bin/env bash
# Slurm template: a long gimp_par run that survives the time limit by checkpoint + requeue.
#
#   sbatch --ntasks=64 jobs/run_slurm.sh cases/dam_break.toml runs/dam_break [--set ...]
#
# Slurm sends SIGTERM (here 120 s before the limit, --signal) to the tasks: gimp_par
# finishes its step, writes checkpoints/ckpt_<step>.h5, records "stopped" in run.json
# and exits with code 4; this script then requeues the job, and the next start continues with --restart latest.
# Edit the #SBATCH lines (partition, account, time) for your cluster; the environment
# is the project's .venv (bash scripts/bootstrap.sh on the cluster, or module-provided
# MPI/PETSc with the same Python packages).
#SBATCH --job-name=gimp_par
#SBATCH --time=04:00:00
#SBATCH --signal=TERM@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=gimp_par-%j.log
set -uo pipefail
case_file=${1:?usage: sbatch jobs/run_slurm.sh CASE.toml RUN_DIR [gimp_par options]}
run_dir=${2:?usage: sbatch jobs/run_slurm.sh CASE.toml RUN_DIR [gimp_par options]}
shift 2
root=${SLURM_SUBMIT_DIR:-$(pwd)}
py=${GIMP_PAR_VENV:-$root/.venv}/bin/python
launcher=${GIMP_PAR_LAUNCHER:-srun}
if compgen -G "$run_dir/checkpoints/ckpt_*.h5" > /dev/null; then
  args=(--restart latest --out "$run_dir" "$@")      # a requeued job continues
else
  args=("$case_file" --out "$run_dir" "$@")
fi
echo "+ $launcher $py -m gimp_par ${args[*]}"
$launcher "$py" -m gimp_par "${args[@]}"
code=$?
# gimp_par exits with 4 after the checkpoint; the launcher, itself signalled, may report
# another code, so run.json's status is what decides
if grep -q '"status": "stopped"' "$run_dir/run.json" 2>/dev/null && [ -n "${SLURM_JOB_ID:-}" ]; then
  echo "gimp_par stopped with a checkpoint: requeueing job $SLURM_JOB_ID"
  scontrol requeue "$SLURM_JOB_ID"
fi
exit "$code"
