"""Checkpoint, restart and failure handling, end to end under mpiexec.

Serial-only: each test launches its own MPI jobs as subprocesses with timeouts, so a
hang fails the test instead of the suite.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import POROUS_DAM, THROUGH

from gimp_par.run.output import read_snapshot

ROOT = Path(__file__).resolve().parents[2]
MPIEXEC = shutil.which("mpiexec.mpich") or shutil.which("mpiexec")
# the coarse dam break (a/h = 10), 0.4 s (about 400 steps), a checkpoint every 0.1 s
CASE = [
    "cases/dam_break_cfl.toml",
    "--set", "grid.cell_size=0.0146", "--set", "particles.spacing=0.0146",
    "--set", "time.end=0.4", "--set", "output.interval=0.1",
    "--set", "output.timeseries_interval=0.01", "--set", "output.checkpoint_interval=0.1",
    "--quiet",
]

pytestmark = pytest.mark.serial_only


def command(args: list[str], nranks: int) -> list[str]:
    if nranks > 2:  # more ranks than the CI machine's cores: waiting ranks must yield
        return ["bash", str(ROOT / "scripts/mpirun.sh"), "-n", str(nranks), sys.executable,
                "-m", "gimp_par", *args]
    return [MPIEXEC, "-n", str(nranks), sys.executable, "-m", "gimp_par", *args]


def env(**extra: str) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT), **extra)


def run(args: list[str], nranks: int = 2, timeout: float = 240, **extra: str):
    return subprocess.run(command(args, nranks), capture_output=True, text=True,
                          timeout=timeout, env=env(**extra), cwd=ROOT)


def rows_without_wall_time(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "timeseries.csv").open() as f:
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(f)]


def final_particles(run_dir: Path) -> dict[str, np.ndarray]:
    """The last snapshot's particle fields, ordered by global id."""
    last = sorted((run_dir / "snapshots").glob("snap_*.h5"))[-1]
    parts = read_snapshot(last)["particles"]
    order = np.argsort(parts["gid"], kind="stable")
    return {k: v[order] for k, v in parts.items()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The uninterrupted 2-rank run."""
    out = tmp_path_factory.mktemp("ref") / "run"
    res = run([*CASE, "--out", str(out)])
    assert res.returncode == 0, res.stderr
    return out


def start_and_kill_after_first_checkpoint(out: Path, sig: int) -> subprocess.Popen:
    """Start the 2-rank run and send `sig`: SIGKILL once its first checkpoint is complete,
    another signal as soon as the time loop runs (its first time-series row)."""
    proc = subprocess.Popen(command([*CASE, "--out", str(out)], 2), env=env(), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 120

    def ready() -> bool:
        if sig == signal.SIGKILL:
            return bool(list((out / "checkpoints").glob("ckpt_*.h5")))
        ts = out / "timeseries.csv"
        return ts.is_file() and len(ts.read_text().splitlines()) >= 2

    while not ready():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "not ready within 120 s"
        time.sleep(0.01)
    if sig == signal.SIGKILL:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole job, as a node failure would
    else:
        proc.send_signal(sig)  # to mpiexec, as a batch system's time limit does
    return proc


def test_kill_9_then_restart_is_bit_identical(tmp_path: Path, reference: Path) -> None:
    out = tmp_path / "run"
    proc = start_and_kill_after_first_checkpoint(out, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert json.loads((out / "run.json").read_text())["status"] == "running"  # killed
    # every complete checkpoint is readable (a partial one can only be a *.tmp file)
    for ckpt in (out / "checkpoints").glob("ckpt_*.h5"):
        with h5py.File(ckpt, "r") as f:
            assert f.attrs["format"] == "gimp_par-checkpoint/2"
    res = run(["--restart", "latest", "--out", str(out), "--quiet"])
    assert res.returncode == 0, res.stderr
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "completed" and len(info["restarts"]) == 1
    assert rows_without_wall_time(out) == rows_without_wall_time(reference)
    a, b = final_particles(reference), final_particles(out)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    # the summary says which steps its wall time covers: those since the checkpoint
    done = re.search(r"done: t = \S+ s at step (\d+): (\d+) steps since the restart at "
                     r"t = (\S+) s", res.stderr)
    assert done, res.stderr
    step, since, t_ckpt = int(done[1]), int(done[2]), float(done[3])
    assert 0 < since < step and 0.0 < t_ckpt
    timing = json.loads((out / "timing.json").read_text())
    assert (timing["steps"], timing["steps_this_run"]) == (step, since)
    assert sum(timing["step_limits"].values()) == since


def test_sigterm_stops_cleanly_with_a_checkpoint_and_restart_matches(
    tmp_path: Path, reference: Path
) -> None:
    out = tmp_path / "run"
    proc = start_and_kill_after_first_checkpoint(out, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    info = json.loads((out / "run.json").read_text())
    # every rank exits with 4; MPICH's mpiexec, itself signalled, may report 0 instead,
    # so run.json is what job scripts check (jobs/run_slurm.sh)
    assert proc.returncode in (0, 4), err
    stop = re.search(r"stopped by signal 15 at t = \S+ s, step (\d+)", err)
    assert stop and int(stop.group(1)) % 50 == 0 and int(stop.group(1)) < 400, err
    assert info["status"] == "stopped" and "checkpoint" in info["message"], info
    res = run(["--restart", str(out), "--quiet"])
    assert res.returncode == 0, res.stderr
    assert rows_without_wall_time(out) == rows_without_wall_time(reference)
    a, b = final_particles(reference), final_particles(out)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_restart_a_two_rank_checkpoint_on_one_rank(tmp_path: Path, reference: Path) -> None:
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    first = sorted((out / "checkpoints").glob("ckpt_*.h5"))[0]
    res = run(["--restart", str(first), "--quiet"], nranks=1)
    assert res.returncode == 0, res.stderr
    _assert_close_to(reference, out, 2, 1)


@pytest.fixture(scope="module")
def reference4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The uninterrupted run on 4 ranks (a 2 x 2 process grid), to 0.2 s, with GAMG: on 8
    ranks "auto" would pick GAMG where 4 pick the direct solve (the rank limit), and this
    compares restarts, not solvers."""
    out = tmp_path_factory.mktemp("ref4") / "run"
    res = run([*CASE, "--set", "time.end=0.2", "--set", "pressure.solver=gamg",
               "--out", str(out)], nranks=4)
    assert res.returncode == 0, res.stderr
    return out


def _assert_close_to(ref: Path, out: Path, written: int, ranks: int) -> None:
    """`out` restarted on `ranks` ranks from a checkpoint of `ref` written on `written`
    ranks ends where `ref` does: same ids, positions within 1e-6 of the tank and the
    time series' front within 1e-6 (GAMG's answer depends on the split, and its
    tolerance is 1e-8 on the residual: docs/performance.md)."""
    info = json.loads((out / "run.json").read_text())
    assert info["restarts"][-1]["checkpoint_ranks"] == written
    assert info["restarts"][-1]["ranks"] == ranks
    a, b = final_particles(ref), final_particles(out)
    assert np.array_equal(a["gid"], b["gid"])
    scale = 0.584  # m, the tank
    for k in ("x", "y"):
        assert np.max(np.abs(a[k] - b[k])) <= 1e-6 * scale, k
    ra, rb = rows_without_wall_time(ref), rows_without_wall_time(out)
    assert len(ra) == len(rb)
    for r1, r2 in zip(ra, rb, strict=True):
        assert float(r1["front"]) == pytest.approx(float(r2["front"]), rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("ranks", [1, 2, 8])
def test_restart_a_four_rank_checkpoint_on_other_rank_counts(
    tmp_path: Path, reference4: Path, ranks: int
) -> None:
    out = tmp_path / "run"
    shutil.copytree(reference4, out)
    first = sorted((out / "checkpoints").glob("ckpt_*.h5"))[0]
    res = run(["--restart", str(first), "--quiet"], nranks=ranks)
    assert res.returncode == 0, res.stderr
    _assert_close_to(reference4, out, 4, ranks)


def test_restart_a_two_rank_checkpoint_on_four_ranks(tmp_path: Path, reference: Path) -> None:
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    last = sorted((out / "checkpoints").glob("ckpt_*.h5"))[-1]  # the shortest rest of the run
    res = run(["--restart", str(last), "--quiet"], nranks=4)
    assert res.returncode == 0, res.stderr
    _assert_close_to(reference, out, 2, 4)


def test_restart_refuses_another_case_and_a_missing_checkpoint(tmp_path: Path,
                                                               reference: Path) -> None:
    res = run(["--restart", "latest", "--out", str(tmp_path / "none")], nranks=1)
    assert res.returncode == 2 and "--restart" in res.stderr
    res = run(["cases/hydrostatic.toml", "--restart", str(reference)], nranks=1)
    assert res.returncode == 2 and "differs from the case" in res.stderr


def test_a_fault_on_rank_1_ends_the_job_with_its_message(tmp_path: Path) -> None:
    out = tmp_path / "run"
    t0 = time.monotonic()
    res = run([*CASE, "--out", str(out)], timeout=60, GIMP_PAR_INJECT_FAULT="1:20")
    assert time.monotonic() - t0 < 60
    assert res.returncode != 0
    assert "rank 1 failed" in res.stderr and "injected fault" in res.stderr
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "aborted" and info["message"].startswith("rank 1:"), info


def _through_args(tmp_path: Path) -> list[str]:
    """The inflow/outflow channel (helpers.THROUGH) to 0.3 s, a checkpoint every 0.1 s."""
    case = tmp_path / "through.toml"
    case.write_text(THROUGH)
    return [str(case), "--quiet", "--set", "time.end=0.3", "--set", "output.interval=0.1",
            "--set", "output.checkpoint_interval=0.1"]


def _restart_from_first_checkpoint(tmp_path: Path, args: list[str]):
    """Run `args` to the end, restart a copy from its first checkpoint; both runs match
    row for row. Returns the final particles of the run and of the restart."""
    ref, out = tmp_path / "ref", tmp_path / "run"
    res = run([*args, "--out", str(ref)])
    assert res.returncode == 0, res.stderr
    shutil.copytree(ref, out)
    first = sorted((out / "checkpoints").glob("ckpt_*.h5"))[0]
    res = run(["--restart", str(first), "--quiet"])
    assert res.returncode == 0, res.stderr
    assert rows_without_wall_time(out) == rows_without_wall_time(ref)
    return final_particles(ref), final_particles(out)


def test_restart_with_inflow_and_outflow_is_bit_identical(tmp_path: Path) -> None:
    """Inflow layers follow from the simulated time: a restart from the first checkpoint
    adds the same particles (ids included) and removes the same ones."""
    a, b = _restart_from_first_checkpoint(tmp_path, _through_args(tmp_path))
    assert a["gid"].max() >= 480  # inflowed ids follow the 480 initial ones (0..479)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


@pytest.mark.parametrize("scene", ["dam_break", "through", "dam_break_direct"])
def test_restart_with_a_pressure_band_is_bit_identical(tmp_path: Path, scene: str) -> None:
    """The band is rebuilt with each fresh preconditioner set-up (every 50 steps, where
    checkpoints fall), so a restart from the first checkpoint continues bit for bit; the
    channel also seeds the band at its inflow; the direct solve too."""
    band = ["--set", "method.pressure_band=3"]
    if scene == "dam_break_direct":
        band += ["--set", "pressure.solver=direct"]
    if scene == "through":
        args = [*_through_args(tmp_path), *band]
    else:
        args = [*CASE, "--set", "time.end=0.25", *band]
    a, b = _restart_from_first_checkpoint(tmp_path, args)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_restart_with_porous_zones_is_bit_identical(tmp_path: Path) -> None:
    """The porous fields follow from the case and the grid, the particles' pore-water
    mass from the checkpoint: a restart of the porous dam break continues bit for bit."""
    case = tmp_path / "porous_dam.toml"
    case.write_text(POROUS_DAM)
    args = [str(case), "--quiet", "--set", "time.end=0.3", "--set", "output.interval=0.1",
            "--set", "output.checkpoint_interval=0.1"]
    a, b = _restart_from_first_checkpoint(tmp_path, args)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
