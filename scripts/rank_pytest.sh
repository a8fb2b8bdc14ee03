#!/usr/bin/env bash
# pytest under mpiexec: rank 0 reports on the terminal, other ranks to LOGDIR/rankN.log.
logdir=$1; shift
rank=${PMI_RANK:-${OMPI_COMM_WORLD_RANK:-0}}
if [ "$rank" != 0 ]; then
  exec python -m pytest "$@" > "$logdir/rank$rank.log" 2>&1
fi
exec python -m pytest "$@"
