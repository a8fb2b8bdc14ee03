"""End-to-end command-line runs under mpiexec (subprocesses with a timeout: a hang fails).

Serial-only: each test launches its own MPI job.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MPIEXEC = shutil.which("mpiexec.mpich") or shutil.which("mpiexec")
COARSE = [
    "--set",
    "grid.cell_size=0.0146",
    "--set",
    "particles.spacing=0.0146",
    "--set",
    "time.end=0.12",
    "--set",
    "output.interval=0.06",
    "--set",
    "output.timeseries_interval=0.01",
]

pytestmark = pytest.mark.serial_only


def run(args: list[str], nranks: int = 2, timeout: float = 240) -> subprocess.CompletedProcess:
    """`mpiexec -n nranks python -m gimp_par ARGS`, capturing output."""
    cmd = [MPIEXEC, "-n", str(nranks), sys.executable, "-m", "gimp_par", *args]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


def read_rows(path: Path) -> list[dict[str, float]]:
    with path.open() as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("method.alpha=1.5", "method.alpha"),
        ("tank.walls.left=sticky", "tank.walls.left"),
        ("grid.cell_size=0.005", "grid.cell_size"),
        ("method.bogus=1", "method.bogus"),
        ("time.end=-1", "time.end"),
    ],
)
def test_bad_case_exits_2_on_every_rank_and_writes_nothing(
    tmp_path: Path, override: str, key: str
) -> None:
    out = tmp_path / "run"
    res = run(["cases/dam_break_cfl.toml", "--out", str(out), "--set", override])
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr  # one line, printed once
    assert key in lines[0]
    assert override.split("=", 1)[1] in lines[0]
    assert not out.exists()


def test_a_whole_tank_direct_solve_too_big_is_refused_before_anything_is_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The whole tank's replicated direct solve is estimated before any allocation: on a
    machine that gives each rank 1 MiB (GIMP_PAR_RANK_MEMORY_MIB) the 40 x 40 tank is
    refused with one line naming the key, exit 2, no run directory; with 16 MiB it runs."""
    out = tmp_path / "run"
    args = ["cases/dam_break_cfl.toml", "--out", str(out), "--set", "pressure.solver=direct",
            "--set", "grid.cell_size=0.0146", "--set", "particles.spacing=0.0146",
            "--set", "time.end=0.01", "--set", "method.pressure_band=0", "--quiet"]
    monkeypatch.setenv("GIMP_PAR_RANK_MEMORY_MIB", "1")
    res = run(args)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert "pressure.solver = 'direct'" in lines[0] and "1600 unknowns" in lines[0]
    assert not out.exists()
    monkeypatch.setenv("GIMP_PAR_RANK_MEMORY_MIB", "16")
    assert run(args).returncode == 0


def test_a_case_too_big_for_the_machine_is_refused_before_anything_is_allocated(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """20000 x 20000 cells (50 million particles) on 2 ranks: refused in one line with the
    estimate per rank and what the machine gives, exit 2, no run directory, well within
    the time and memory that allocating it would take (the schema allows the case)."""
    out = tmp_path / "run"
    args = ["cases/dam_break.toml", "--out", str(out), "--set", "grid.cell_size=0.0000292",
            "--set", "particles.spacing=0.0000292"]
    res = run(args, timeout=60)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert "grid.cell_size = 2.92e-05: 20000 x 20000 cells" in lines[0]
    assert "MiB per rank on 2 rank(s)" in lines[0] and "this machine gives each rank" in lines[0]
    assert not out.exists()
    # a case that fits by default (about 13 MiB per rank), on a machine that gives 8
    small = ["cases/dam_break_cfl.toml", "--out", str(out), "--set", "time.end=0.002",
             "--set", "grid.cell_size=0.00365", "--set", "particles.spacing=0.00365"]
    monkeypatch.setenv("GIMP_PAR_RANK_MEMORY_MIB", "8")
    res = run(small)
    assert res.returncode == 2 and "more than the 8 MiB" in res.stderr, res.stderr
    assert not out.exists()
    monkeypatch.delenv("GIMP_PAR_RANK_MEMORY_MIB")
    assert run([*small, "--quiet"]).returncode == 0


def test_a_default_band_too_wide_for_the_ranks_is_refused(tmp_path: Path) -> None:
    """The default pressure band (4 cells) needs 5 cells per rank in each direction: a tank
    4 cells wide is refused with one line naming the key, exit 2, and no run directory."""
    out = tmp_path / "run"
    res = run(["cases/hydrostatic.toml", "--out", str(out), "--set", "tank.width=0.1",
               "--set", "fluid.blocks[0].x=[0.0, 0.1]", "--set", "grid.cell_size=0.025",
               "--set", "particles.spacing=0.025", "--set", "time.end=0.01"], nranks=1)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "method.pressure_band = 4" in lines[0], res.stderr
    assert not out.exists()


def test_unknown_option_and_missing_file(tmp_path: Path) -> None:
    res = run(["cases/dam_break_cfl.toml", "--out", str(tmp_path / "r"), "--bogus"])
    assert res.returncode == 2
    assert "--bogus" in res.stderr
    res = run([str(tmp_path / "nope.toml")])
    assert res.returncode == 2
    assert "nope.toml" in res.stderr


def test_existing_run_dir_needs_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    res = run(["cases/dam_break_cfl.toml", "--out", str(out), *COARSE])
    assert res.returncode == 2
    assert "--out" in res.stderr
    assert (out / "keep.txt").read_text() == "user data"


def test_run_writes_output_and_is_deterministic(tmp_path: Path) -> None:
    """Two 2-rank runs of the same case give identical time series; output is complete."""
    a, b = tmp_path / "a", tmp_path / "b"
    ra = run(["cases/dam_break_cfl.toml", "--out", str(a), *COARSE])
    assert ra.returncode == 0, ra.stderr
    rb = run(["cases/dam_break_cfl.toml", "--out", str(b), *COARSE])
    assert rb.returncode == 0, rb.stderr
    # compare the text of the rows (bit-identical numbers; nan == nan as text)
    with (a / "timeseries.csv").open() as fa, (b / "timeseries.csv").open() as fb:
        rows_a, rows_b = list(csv.DictReader(fa)), list(csv.DictReader(fb))
    skip = {"wall_time"}
    assert len(rows_a) == len(rows_b) > 5
    for x, y in zip(rows_a, rows_b, strict=True):
        assert {k: v for k, v in x.items() if k not in skip} == {
            k: v for k, v in y.items() if k not in skip
        }
    assert sorted(p.name for p in (a / "snapshots").iterdir()) == [
        "snap_000000.h5",
        "snap_000001.h5",
        "snap_000002.h5",
    ]
    for name in ("case.toml", "run.json", "gimp_par.xdmf", "timing.json"):
        assert (a / name).is_file()
    assert '"status": "completed"' in (a / "run.json").read_text()
    # rank 0 printed the modelled terms; rank 1 printed nothing of its own
    assert "leaves out: viscosity" in ra.stderr


@pytest.mark.parametrize("band", [0, 3])
def test_one_and_two_ranks_agree(tmp_path: Path, band: int) -> None:
    """The coarse dam break on 1 and 2 ranks: same front and height within solver
    tolerance, with the whole tank solved and with a pressure band."""
    one, two = tmp_path / "one", tmp_path / "two"
    extra = [*COARSE, "--set", f"method.pressure_band={band}"]
    r1 = run(["cases/dam_break_cfl.toml", "--out", str(one), *extra], nranks=1)
    assert r1.returncode == 0, r1.stderr
    r2 = run(["cases/dam_break_cfl.toml", "--out", str(two), *extra], nranks=2)
    assert r2.returncode == 0, r2.stderr
    s1, s2 = read_rows(one / "timeseries.csv"), read_rows(two / "timeseries.csv")
    assert len(s1) == len(s2)
    worst_front = max(abs(x["front"] - y["front"]) for x, y in zip(s1, s2, strict=True))
    worst_height = max(abs(x["height"] - y["height"]) for x, y in zip(s1, s2, strict=True))
    worst_ke = max(
        abs(x["kinetic_energy"] - y["kinetic_energy"]) / max(y["kinetic_energy"], 1e-12)
        for x, y in zip(s1, s2, strict=True)
    )
    print(
        f"1 vs 2 ranks: front {worst_front:.2e} m, height {worst_height:.2e} m, KE {worst_ke:.2e}"
    )
    # KSP rtol 1e-8: differences stay orders of magnitude below a cell (0.0146 m)
    assert worst_front <= 1e-6
    assert worst_height <= 1e-6
    assert worst_ke <= 1e-6
    assert s1[-1]["step"] == s2[-1]["step"]


def test_validation_report_of_a_coarse_run(tmp_path: Path) -> None:
    """The validation command reads a finished run (with its --set overrides), prints the
    error figures, and writes report.md, errors.json and the PNG plots."""
    import json

    from gimp_par.tools import validate

    out = tmp_path / "run"
    res = run(["cases/dam_break_cfl.toml", "--out", str(out), *COARSE, "--set", "time.end=0.4"])
    assert res.returncode == 0, res.stderr
    assert validate.main([str(out)]) == 0
    errs = json.loads((out / "report" / "errors.json").read_text())
    for key in ("front_mm_raw", "front_mm_shifted", "front_ko_raw", "height_mm_tau2"):
        assert 0.0 <= errs[key] < 1.0, (key, errs[key])
    assert errs["front_points_shifted"] >= 10
    for png in ("front.png", "height.png", "clustering.png", "pressure.png"):
        assert (out / "report" / png).stat().st_size > 10_000
    # the geometry comes from the run's overrides (the coarse cell size is not geometry,
    # but a changed column width must be honoured)
    geo = validate.run_geometry(out)
    assert geo.a == pytest.approx(0.146) and geo.n2 == pytest.approx(2.0)
