#!/usr/bin/env bash
# One-command, idempotent set-up of the gimp_par stack on Debian 12 / Python 3.11.
#
#   system: MPICH, OpenBLAS, parallel HDF5 (apt, only what is missing)
#   venv:   .venv (override with GIMP_PAR_VENV), with numpy, numba, mpi4py and h5py
#           built against MPICH, PETSc + petsc4py built from source, and gimp_par itself
#   numba:  the kernels compiled once into their cache (a 2-rank dam break of 0.01 s)
#
# Cold (nothing installed, empty pip cache) on the 2-core CI machine kind: 677 s after
# apt on 2026-12-18, PETSc's build most of it (371-491 s); apt adds about a minute.
# A second run finds everything in place and takes seconds; pip's wheel cache makes a
# re-install on the same machine fast too. Versions come from scripts/constraints.txt.
# Not Debian's python3-petsc4py & co. (3.18, too old, and all on OpenMPI; README): they
# pull in openmpi-bin, which switches the mpi/mpirun alternatives (plain `mpiexec`) to
# OpenMPI (priority 50 against MPICH's 40); gimp_par's scripts call mpiexec.mpich.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${GIMP_PAR_VENV:-$root/.venv}
constraints=$root/scripts/constraints.txt
# each line carries the seconds since the start, so a cold install shows where it goes
log() { printf '[bootstrap %4ds] %s\n' "$SECONDS" "$*" >&2; }

# 1. system packages ----------------------------------------------------------------
apt_pkgs=(build-essential pkg-config mpich libmpich-dev libopenblas-dev libhdf5-mpich-dev)
missing=()
for p in "${apt_pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  log "installing system packages: ${missing[*]}"
  sudo_cmd=(); [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# 2. virtual environment -------------------------------------------------------------
if [ ! -x "$venv/bin/python" ]; then
  log "creating virtual environment $venv"
  python3 -m venv "$venv"
fi
py=$venv/bin/python
pipi() { PIP_FIND_LINKS= "$py" -m pip install -q --disable-pip-version-check -c "$constraints" "$@"; }

have() { "$py" - "$@" <<'PY' 2>/dev/null
import importlib, sys
for name in sys.argv[1:]:
    importlib.import_module(name)
PY
}

if ! have numpy numba cython pkgconfig; then
  log "installing numpy, numba and build tools"
  pipi -U pip setuptools wheel packaging
  pipi numpy numba cython pkgconfig
fi
# The Cython extensions (mpi4py, petsc4py, h5py) compile without debug information:
# Python's own CFLAGS carry -g, which on petsc4py's one large C file adds a third to
# the compile (petsc4py measured alone: 284 s with -g0 against 385 s; the same -O3 code)
nodebug="${CFLAGS:-} -g0"
# petsc4py and h5py are thin wrappers around C libraries (PETSc and HDF5, built -O3):
# their own code compiled at -O1 builds in 125 s instead of 290 s (petsc4py) and 89 s
# instead of 128 s (h5py), and gimp_par runs as fast on it (measured alternately,
# 2026-12-18: the fast preset 0.94-0.97 s against 0.92-1.00 s, the README's main job
# 12.7-12.9 s against 12.9-15.5 s, GAMG at a/h = 80 5.57-5.62 s against 5.58-5.67 s)
wrapper="$nodebug -O1"
if ! have mpi4py; then
  log "building mpi4py against MPICH (about 1 min cold)"
  CFLAGS=$nodebug MPICC=mpicc.mpich CC=mpicc.mpich pipi --no-binary mpi4py mpi4py
fi
if ! have petsc; then
  log "building PETSc from source (about 8 min cold)"
  PETSC_CONFIGURE_OPTIONS="--with-fc=0 --with-cxx=0 --with-cuda=0 --with-cudac=0 --with-x=0 --with-debugging=0 COPTFLAGS=-O3" \
    MPICC=mpicc.mpich pipi petsc
fi
if ! have petsc4py; then
  # without build isolation: in an isolated build environment pip fetches the newest
  # PETSc of the range petsc4py asks for (the constraints do not reach it) and builds it a
  # second time, with Fortran and the default options (measured: about 8 min more)
  log "building petsc4py (about 2 min cold)"
  CFLAGS=$wrapper pipi --no-build-isolation petsc4py
fi
if ! "$py" -c 'import h5py, sys; sys.exit(0 if h5py.get_config().mpi else 1)' 2>/dev/null; then
  log "building parallel h5py against MPICH's HDF5 (about 1.5 min cold)"
  CFLAGS=$wrapper HDF5_MPI=ON HDF5_PKGCONFIG_NAME=hdf5-mpich H5PY_SETUP_REQUIRES=0 \
    CC=mpicc.mpich pipi --no-build-isolation --no-binary h5py h5py
fi
if ! have matplotlib pytest ruff hypothesis; then
  log "installing matplotlib, pytest, ruff, hypothesis"
  pipi matplotlib pytest ruff hypothesis
fi
# libmpi_yield: lets waiting ranks yield their core, for runs with more ranks than cores
# (scripts/mpirun.sh; a second with a C compiler)
yield_lib=$venv/lib/libmpi_yield.so
if [ ! -f "$yield_lib" ] || [ "$root/scripts/mpi_yield.c" -nt "$yield_lib" ]; then
  log "building libmpi_yield (scripts/mpi_yield.c)"
  mpicc.mpich -O2 -shared -fPIC -o "$yield_lib" "$root/scripts/mpi_yield.c"
fi
# gimp_par itself, editable, without touching the pinned stack
installed_at=$(cd / && "$py" -c 'import gimp_par, os; print(os.path.dirname(os.path.dirname(gimp_par.__file__)))' 2>/dev/null || true)
if [ "$installed_at" != "$root" ]; then
  log "installing gimp_par (editable)"
  "$py" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e "$root"
fi
# the numba kernels, compiled once into numba's cache (the __pycache__ folders next to
# them), so that the first run does not pay for it: a 2-rank dam break of 0.01 s
if ! ls "$root"/gimp_par/kernels/__pycache__/*.nbi > /dev/null 2>&1; then
  log "compiling the numba kernels once (about 40-70 s cold on 2 cores)"
  warm=$(mktemp -d)
  if ! (cd "$root" && mpiexec.mpich -n 2 "$py" -m gimp_par cases/dam_break_preset.toml \
        --set preset=fast --set time.end=0.01 --quiet --out "$warm/run") > "$warm/log" 2>&1; then
    cat "$warm/log" >&2
    exit 1
  fi
  rm -rf "$warm"
fi
log "ready: $venv (${SECONDS}s)"
