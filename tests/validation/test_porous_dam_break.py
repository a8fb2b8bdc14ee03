"""The crushed-rock porous dam break of Lin (1998) (cases/porous_dam_break.toml) and its
check (`python -m gimp_par.checks porous_dam_break`).

- A coarse copy (45 x 30 cells of 0.89/45 m, 2 x 2 particles per cell) to t = 0.75 s:
  it runs, keeps every particle and its mass (the tank loses water only through the open
  top, and none leaves), stays finite and inside the tank, the water enters the dam and
  the reservoir falls by what the measurements allow, with loose bounds taken from the
  data (not from a run). Without the dam (`porous[0].porosity=1`: no resistance) the
  same run fails them: the reservoir is at 0.19 m at 0.35 s, and at 0.75 s the surge
  has run 0.54 m up the far wall.
- The check on synthetic snapshots: the measured surface itself passes, the same raised
  by 3 cm fails every time, and a run whose snapshots miss a measured time is refused.

Serial only: what it checks does not depend on the rank count (the captured snapshot
particles are one rank's arrays), and tests/run/test_ranks.py compares porous dam breaks
across rank counts.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import ROOT, Rows
from mpi4py import MPI

from gimp_par.config.case import load_case
from gimp_par.run.simulation import Simulation
from gimp_par.tools import checks, free_surface
from gimp_par.tools import porous_dam_break as pdb

pytestmark = pytest.mark.serial_only

CASE = "cases/porous_dam_break.toml"
H_COARSE = 0.89 / 45  # 0.89 m is 44.5 cells of 0.02 m: the nearest size that divides it
COARSE = [f"grid.cell_size={H_COARSE!r}", f"particles.spacing={H_COARSE / 2!r}",
          f"tank.height={30 * H_COARSE!r}", "time.end=0.75"]

# Loose bounds from the measured profiles (gimp_par/refdata/lin1998_..._CR35.csv), m:
# the reservoir's mean level over x < 0.2 m (measured 0.271-0.277 at 0.35 s, 0.239-0.262
# at 0.75 s; 0.35 m at rest), and the surface inside the dam at x = 0.45 m (measured 0.145
# at 0.35 s, 0.200 at 0.75 s; the layer is 0.025 m deep).
RESERVOIR = {0.35: (0.22, 0.32), 0.75: (0.19, 0.30)}
IN_DAM = {0.35: (0.07, 0.22), 0.75: (0.12, 0.27)}
DOWNSTREAM_MAX = 0.08  # x >= 0.65 m at 0.75 s: measured 0.018-0.036 (the dam holds it back)


class Snapshots(Rows):
    """Rows that also keep each snapshot's particle centres and velocities (this rank's)."""

    def __init__(self) -> None:
        super().__init__()
        self.snaps: dict[float, dict[str, np.ndarray]] = {}

    def write_snapshot(self, index: int, time: float, step: int, particles: dict,
                       grid: dict) -> None:
        self.snaps[float(time)] = {k: np.array(particles[k]) for k in ("x", "y", "u", "v")}


def test_coarse_copy_runs_conserves_mass_and_fills_the_dam(comm: MPI.Comm) -> None:
    case = load_case(ROOT / CASE, COARSE)
    out = Snapshots()
    sim = Simulation(case, comm, out)
    n0 = sim.parts.n
    sim.run(progress=False)
    sim.destroy()
    rows = out.rows
    assert rows[-1]["time"] == pytest.approx(0.75)
    mass = np.array([r["mass"] for r in rows])
    assert np.all(np.abs(mass / mass[0] - 1.0) < 1e-12)
    assert all(r["removed"] == 0 and r["particles"] == n0 for r in rows)
    for t in (0.35, 0.75):
        t_snap = min(out.snaps, key=lambda s: abs(s - t))
        assert abs(t_snap - t) <= pdb.SNAPSHOT_TIME_TOLERANCE
        p = out.snaps[t_snap]
        assert all(np.all(np.isfinite(p[k])) for k in p)
        assert np.all((p["x"] >= 0) & (p["x"] <= case.tank.width))
        assert np.all((p["y"] >= 0) & (p["y"] <= case.tank.height))
        centres, eta = free_surface.surface_profile(p["x"], p["y"], case.grid.cell_size,
                                                    case.tank.width,
                                                    0.5 * case.particles.spacing)
        level = float(np.mean(eta[centres < 0.2]))
        lo, hi = RESERVOIR[t]
        assert lo < level < hi, (t, level)
        lo, hi = IN_DAM[t]
        in_dam = float(free_surface.profile_at(centres, eta, np.array([0.45]))[0])
        assert lo < in_dam < hi, (t, in_dam)
        if t == 0.75:
            assert float(np.max(eta[centres >= 0.65])) < DOWNSTREAM_MAX


def test_case_is_the_experiment() -> None:
    case = load_case(ROOT / CASE)
    assert (case.tank.width, case.tank.height) == (0.89, 0.58)
    assert [(b.x0, b.x1, b.y0, b.y1) for b in case.fluid.blocks] == [
        (0.0, 0.29, 0.0, 0.35), (0.29, 0.89, 0.0, 0.025)]
    z = case.porous[0]
    assert (z.x0, z.x1, z.y0, z.y1, z.porosity, z.closure, z.d50) == (
        0.30, 0.59, 0.0, 0.58, 0.49, "jensen", 0.0159)
    # Jensen et al.'s coefficients: alpha 500, beta 2, KC 128, gamma_p 0.34, nu = 1e-6
    n, d, nu = 0.49, 0.0159, 1.0e-6
    assert z.linear == pytest.approx(500.0 * (1 - n) ** 2 / n ** 3 * nu / d ** 2)
    assert z.quadratic == pytest.approx(2.0 * (1 + 7.5 / 128) * (1 - n) / (n ** 3 * d))
    assert z.added_mass == pytest.approx(0.34 * (1 - n) / n)
    ref = pdb.load_profiles()
    assert sorted(ref) == [0.35, 0.75, 1.15, 1.55, 1.95]  # the t = 0 polyline left out
    for t in ref:  # every measured time is a snapshot time
        assert math.isclose(t / case.output.interval, round(t / case.output.interval))
    assert case.time.end >= 1.95 and case.time.dt_max <= pdb.SNAPSHOT_TIME_TOLERANCE


def _write_run(run: Path, times: list[float], raise_by: float = 0.0) -> None:
    """A fake finished run of the case (cell 0.01 m, spacing 0.005 m) with one snapshot
    per time whose particles fill each lattice column up to the measured surface
    (interpolated; the layer's 0.025 m where the data has no point), plus raise_by (m)."""
    run.mkdir()
    text = (ROOT / CASE).read_text()
    (run / "case.toml").write_text(text)
    (run / "run.json").write_text(json.dumps({"status": "completed",
                                              "provenance": {"overrides": "[]"}}))
    (run / "timeseries.csv").write_text("time,mass,removed\n0.0,112.8,0\n2.0,112.8,0\n")
    (run / "snapshots").mkdir()
    ref = pdb.load_profiles()
    s = 0.005
    xs = (np.arange(178) + 0.5) * s
    for k, t in enumerate(times):
        x_ref, eta_ref = ref[min(ref, key=lambda m: abs(m - t))]
        top = np.interp(xs, x_ref, eta_ref) + raise_by
        layers = np.floor(top / s + 0.5).astype(int)  # the top within s/2 of the surface
        x = np.repeat(xs, layers)
        y = np.concatenate([(np.arange(m) + 0.5) * s for m in layers])
        with h5py.File(run / "snapshots" / f"snap_{k:06d}.h5", "w") as f:
            f.attrs.update({"time": t, "step": k, "index": k, "provenance": "{}",
                            "case_toml": text})
            g = f.create_group("particles")
            g["x"], g["y"] = x, y
            f.create_group("grid")


def test_check_passes_the_data_fails_a_raised_surface_refuses_missing_times(
        tmp_path: Path) -> None:
    times = [0.35, 0.75, 1.15, 1.55, 1.9525]  # a snapshot 2.5 ms late is the nearest
    _write_run(tmp_path / "same", times)
    assert checks.main(["porous_dam_break", str(tmp_path / "same")]) == 0
    res = json.loads((tmp_path / "same" / "checks.json").read_text())
    assert res["kind"] == "porous_dam_break" and res["t1.95_snapshot_s"] == 1.9525
    for t in ("0.35", "0.75", "1.15", "1.55", "1.95"):
        assert res["figures"][f"t{t}_rms_m"]["value"] < 0.003  # the lattice's rounding
        assert res["figures"][f"t{t}_rms_m"]["tolerance"] == 0.015
    assert (tmp_path / "same" / pdb.PLOT_FILE).stat().st_size > 0

    _write_run(tmp_path / "high", times, raise_by=0.03)
    assert checks.main(["porous_dam_break", str(tmp_path / "high")]) == 1
    f = json.loads((tmp_path / "high" / "checks.json").read_text())["figures"]
    assert all(v["value"] == pytest.approx(0.03, abs=0.003) and not v["met"]
               for v in f.values())

    _write_run(tmp_path / "late", [0.35, 0.75, 1.16, 1.55, 1.95])  # 10 ms off at 1.15 s
    assert checks.main(["porous_dam_break", str(tmp_path / "late")]) == 2

    # several runs in one plot (the validation page's figure); a bad run is refused
    both = tmp_path / "both.png"
    assert pdb.main([str(both), str(tmp_path / "same"), str(tmp_path / "high")]) == 0
    assert both.stat().st_size > 0
    assert pdb.main([str(both), str(tmp_path / "late")]) == 2
    assert pdb.main([str(both)]) == 2
