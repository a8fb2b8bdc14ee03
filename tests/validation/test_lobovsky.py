"""Wall pressure probes and the Lobovsky et al. (2014) comparison (gimp_par.tools.checks lobovsky).

Runs on 1 rank and under `mpiexec -n 2`: the synthetic-field probe tests split the cells
between the ranks of the run themselves; the hydrostatic run uses the solver's split.
With the earlier reading (a coordinate beyond the last cell centre clamped to it, i.e. the
cell centre half a cell from the wall) the hydrostatic, stagnation, open-side and
hydrostatic-run tests fail; the split test passes with either reading.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT, Rows
from mpi4py import MPI

from gimp_par.config.case import load_case
from gimp_par.kernels.gimp import N_STATE_FIELDS, S_MC, S_P
from gimp_par.run.diagnostics import probe_pressures
from gimp_par.run.simulation import Simulation
from gimp_par.tools import checks
from gimp_par.tools.validate import load_reference

RHO, G, EPS = 1000.0, 9.81, 1e-3
NX, NY, H = 12, 10, 0.01  # cells, cell size (m): a 0.12 x 0.1 m tank
WIDTH, HEIGHT = NX * H, NY * H


def _bkind(top_open: bool = True, right_open: bool = False) -> np.ndarray:
    """Boundary face kinds [side, k]: walls on the left and bottom; the top open or a
    wall; the right side a wall or open (an outflow over its whole height)."""
    k = np.ones((4, max(NX, NY)), np.int64)
    if top_open:
        k[3, :] = 0
    if right_open:
        k[1, :] = 0
    return k


def _probe_on_split(comm: MPI.Comm, field, probes: list[tuple[str, float, float]],
                    gravity: tuple[float, float] = (0.0, -G), top_open: bool = True,
                    water_depth: float = HEIGHT, right_open: bool = False,
                    light: tuple[float, float] | None = None) -> dict[str, float]:
    """probe_pressures on a synthetic cell field p(x, y) (Pa), the columns split evenly
    over the ranks of comm with 2 ghost cells (as gimp_par.domain.grid does)."""
    size, rank = comm.Get_size(), comm.Get_rank()
    i0, i1 = rank * NX // size, (rank + 1) * NX // size
    gi0, gi1 = max(i0 - 2, 0), min(i1 + 2, NX)
    state = np.zeros((NY, gi1 - gi0, N_STATE_FIELDS))
    xc = (np.arange(gi0, gi1) + 0.5) * H
    yc = (np.arange(NY) + 0.5) * H
    X, Y = np.meshgrid(xc, yc)
    state[:, :, S_P] = field(X, Y)
    state[:, :, S_MC] = np.where(Y < water_depth, RHO * H * H, 0.0)
    return probe_pressures(comm, probes, state, (gi0, 0), (i0, i1, 0, NY), H, NX, NY,
                           bkind=_bkind(top_open, right_open), gravity=gravity,
                           rho_floor=EPS * RHO, light=light)


def _hydrostatic(depth: float):
    """Still water `depth` deep under the light phase, zero at the open top (Pa)."""
    def p(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        air = EPS * RHO * G * (HEIGHT - np.maximum(y, depth))
        return RHO * G * np.maximum(depth - y, 0.0) + air + 0.0 * x
    return p


def test_wall_probe_reads_hydrostatic_wall_pressure(comm: MPI.Comm) -> None:
    """Still water 0.07 m deep: a probe on the right wall, on the floor or in the corner reads
    rho g (H - z) + the light column exactly (the field is linear in the water); the cell
    centre half a cell away (the old reading) is rho g (h/2 - z) off below the first centre."""
    depth = 0.07
    exact = _hydrostatic(depth)
    probes = [("wall_3mm", WIDTH, 0.003), ("wall_30mm", WIDTH, 0.030),
              ("wall_0", WIDTH, 0.0), ("floor", 0.043, 0.0), ("left_1mm", 0.0, 0.001),
              ("interior", 0.0601, 0.0237), ("across_ranks", 0.06, 0.02)]
    got = _probe_on_split(comm, exact, probes, water_depth=depth)
    for name, x, y in probes:
        want = float(exact(np.array(x), np.array(y)))
        assert got[name] == pytest.approx(want, rel=1e-12, abs=1e-9), name
    # the cell centre next to the sensor is not the wall: the difference the test resolves
    assert abs(got["wall_3mm"] - float(exact(np.array(WIDTH - H / 2), np.array(H / 2)))) \
        == pytest.approx(RHO * G * (H / 2 - 0.003), rel=1e-9)
    assert got["floor"] - float(exact(np.array(0.045), np.array(H / 2))) \
        == pytest.approx(RHO * G * H / 2, rel=1e-9)


def test_wall_probe_reads_a_stagnation_peak(comm: MPI.Comm) -> None:
    """p = P0 - k (x - W)^2: the pressure of a jet stopped by the right wall, peaking on it
    with zero normal gradient (the wall-normal momentum balance, no gravity along x). The
    wall probe reads P0 exactly; the cell centre reads P0 - k h^2 / 4 and a linear
    extrapolation from the two centres P0 + 3 k h^2 / 8."""
    p0, k = 5000.0, 2.0e6

    def field(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return p0 - k * (x - WIDTH) ** 2 + 0.0 * y

    probes = [("wall", WIDTH, 0.05), ("quarter", WIDTH - H / 4, 0.05),
              ("centre", WIDTH - H / 2, 0.05)]
    got = _probe_on_split(comm, field, probes, gravity=(0.0, 0.0))
    assert got["wall"] == pytest.approx(p0, rel=1e-12)
    assert got["quarter"] == pytest.approx(p0 - k * (H / 4) ** 2, rel=1e-12)
    assert got["centre"] == pytest.approx(p0 - k * (H / 2) ** 2, rel=1e-12)


def test_probe_at_an_open_side_goes_to_zero(comm: MPI.Comm) -> None:
    """Above the last centre under an open top the reading falls linearly to p = 0 on the
    side (the solve's boundary condition); under a lid (a wall) it keeps the momentum
    balance, here the light phase's hydrostatic slope, and reads the field's value."""
    hydro = _hydrostatic(0.07)

    def exact(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return hydro(x, y) + 100.0  # a closed tank's level is arbitrary

    top = HEIGHT - H / 2
    p_top = float(exact(np.array(0.05), np.array(top)))
    got = _probe_on_split(comm, exact, [("top", 0.05, HEIGHT), ("near", 0.05, HEIGHT - H / 4)],
                          water_depth=0.07)
    assert got["top"] == 0.0
    assert got["near"] == pytest.approx(0.5 * p_top, rel=1e-12)
    lid = _probe_on_split(comm, exact, [("top", 0.05, HEIGHT)], top_open=False,
                          water_depth=0.07)
    assert lid["top"] == pytest.approx(100.0, rel=1e-9)


def test_probe_at_an_open_side_below_the_top_reads_the_light_phase(comm: MPI.Comm) -> None:
    """An open side below the open top holds the light phase's hydrostatic pressure
    `eps rho g (top - y)` (docs/method.md section 4): a probe on it, or between it and
    the last centre, reads that field exactly where the field is the light phase's;
    without the light phase's reference it would read 0 on the side."""
    hydro = _hydrostatic(0.07)
    light = (EPS * RHO, G * HEIGHT)  # ref: the potential -g.x of the open top
    probes = [("side", WIDTH, 0.09), ("quarter", WIDTH - H / 4, 0.085),
              ("corner", WIDTH, HEIGHT)]
    got = _probe_on_split(comm, hydro, probes, water_depth=0.07, right_open=True,
                          light=light)
    for name, x, y in probes:
        want = float(hydro(np.array(x), np.array(y)))
        assert got[name] == pytest.approx(want, rel=1e-12, abs=1e-12), name
    assert got["side"] == pytest.approx(EPS * RHO * G * (HEIGHT - 0.09), rel=1e-12)
    old = _probe_on_split(comm, hydro, probes[:1], water_depth=0.07, right_open=True)
    assert old["side"] == 0.0


def test_probe_reading_does_not_depend_on_the_split(comm: MPI.Comm) -> None:
    """Every probe reads the same on the run's ranks as on one rank alone."""
    def field(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return 1000.0 + 3e4 * x * x - 2e4 * y + 5e5 * x * y

    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(0, WIDTH, 40), rng.uniform(0, HEIGHT, 40)])
    pts = np.vstack([pts, [[WIDTH, 0.0], [0.0, 0.0], [WIDTH, HEIGHT], [0.06, 0.0]]])
    probes = [(f"p{n}", float(x), float(y)) for n, (x, y) in enumerate(pts)]
    split = _probe_on_split(comm, field, probes)
    alone = _probe_on_split(MPI.COMM_SELF, field, probes)
    assert split == pytest.approx(alone, rel=1e-14, abs=1e-12)


# cases/hydrostatic.toml (0.2 m of still water in a 0.2 x 0.3 m open tank) at h = 1 cm,
# 0.2 s, with probes on the wall, on the floor and at the cell centres half a cell away
HYDRO = ["grid.cell_size=0.01", "particles.spacing=0.01", f"physics.gravity=[0.0, -{G}]",
         "time.end=0.2", "output.timeseries_interval=0.02",
         "probes.wall_3mm=[0.2, 0.003]", "probes.wall_50mm=[0.2, 0.05]",
         "probes.centre_3mm=[0.195, 0.005]", "probes.floor=[0.1, 0.0]",
         "probes.floor_centre=[0.105, 0.005]"]


def test_wall_probe_in_a_hydrostatic_tank_run(comm: MPI.Comm) -> None:
    """A run of still water (0.2 m, h = 1 cm, 0.2 s, on the run's ranks): the wall and
    floor probes read rho g (H - z) + eps rho g (H_tank - H) within 0.3%, while the cell
    centres half a cell from them are off by rho g (h/2 - z) (0.8% and 2.5%)."""
    case = load_case(ROOT / "cases/hydrostatic.toml", HYDRO)
    out = Rows()
    sim = Simulation(case, comm, out)
    sim.run(progress=False)
    depth, air = 0.2, EPS * RHO * G * (0.3 - 0.2)
    for r in out.rows[1:]:
        for name, z in (("wall_3mm", 0.003), ("wall_50mm", 0.05), ("floor", 0.0)):
            want = RHO * G * (depth - z) + air
            assert abs(r[f"p_{name}"] - want) <= 3e-3 * want, (name, r["time"])
        # the cell centre is not the wall: the reading resolves the half cell
        assert r["p_wall_3mm"] - r["p_centre_3mm"] == pytest.approx(RHO * G * 0.002, rel=0.2)
        assert r["p_floor"] - r["p_floor_centre"] == pytest.approx(RHO * G * 0.005, rel=0.2)
    sim.destroy()


# -- the comparison tool (gimp_par.tools.checks lobovsky) on synthetic series -----------------

def test_first_crossing_and_window_mean() -> None:
    t = np.array([0.0, 1.0, 2.0, 2.0, 3.0, 4.0])
    y = np.array([0.0, 0.05, 0.05, 1.0, 1.0, 0.0])
    assert checks.first_crossing(t, y, 0.1) == 2.0  # the vertical step
    assert checks.first_crossing(t[:3], y[:3], 0.1) != checks.first_crossing(t[:3], y[:3], 0.1)
    assert checks.first_crossing(np.array([0.0, 1.0]), np.array([0.0, 0.4]), 0.1) \
        == pytest.approx(0.25)
    assert checks.window_mean(t, y, 1.0, 3.0) == pytest.approx(0.525)  # 0.05 then 1.0
    assert checks.window_mean(t, y, 3.0, 4.0) == pytest.approx(0.5)
    assert math.isnan(checks.window_mean(t, y, 3.0, 5.0))


def _write_run(run: Path, tstar: np.ndarray, p_star: dict[str, np.ndarray]) -> None:
    """A fake finished run of cases/lobovsky_2014.toml with the given probe series."""
    run.mkdir()
    (run / "case.toml").write_text((ROOT / "cases/lobovsky_2014.toml").read_text())
    (run / "run.json").write_text(json.dumps({"status": "completed",
                                              "provenance": {"overrides": "[]"}}))
    case = load_case(ROOT / "cases/lobovsky_2014.toml")
    air = {n: EPS * RHO * G * (case.tank.height - z) for n, z, _ in checks.LOBOVSKY_SENSORS}
    t = tstar / math.sqrt(G / 0.3)
    names = [n for n, _, _ in checks.LOBOVSKY_SENSORS]
    lines = ["time,removed," + ",".join(f"p_{n}" for n in names)]
    for k in range(t.size):
        vals = [p_star[n][k] * RHO * G * 0.3 + air[n] for n in names]
        lines.append(f"{float(t[k])!r},0," + ",".join(repr(float(v)) for v in vals))
    (run / "timeseries.csv").write_text("\n".join(lines) + "\n")


def _reference_series(tstar: np.ndarray, shift: float = 0.0, scale: float = 1.0
                      ) -> dict[str, np.ndarray]:
    """The measured curves, sampled at tstar (optionally delayed by `shift` and scaled)."""
    out = {}
    for name, _, fname in checks.LOBOVSKY_SENSORS:
        ref = load_reference(fname)
        out[name] = scale * np.interp(tstar - shift, ref[:, 0], ref[:, 1], left=0.0)
    return out


def test_lobovsky_check_passes_the_data_and_fails_a_delay_or_offset(tmp_path: Path) -> None:
    """The measured curves as a run pass (arrival within 0.5%, plateau within 0.5%); the same
    delayed by 10% of the arrival fails the arrival gate only, and 20% higher the plateau
    gate only. Exit codes 0 / 1, checks.json written."""
    tstar = np.arange(0.0, 5.8, 0.001 * math.sqrt(G / 0.3))
    _write_run(tmp_path / "same", tstar, _reference_series(tstar))
    assert checks.main(["lobovsky", str(tmp_path / "same")]) == 0
    res = json.loads((tmp_path / "same" / "checks.json").read_text())
    assert res["kind"] == "lobovsky"
    for name, _, _ in checks.LOBOVSKY_SENSORS:
        assert res["figures"][f"{name}_arrival_error"]["value"] < 0.005
        assert res["figures"][f"{name}_plateau_error"]["value"] < 0.005
    assert res["sensor1_arrival_ref"] == pytest.approx(2.4076, abs=1e-3)

    _write_run(tmp_path / "late", tstar, _reference_series(tstar, shift=0.25))
    assert checks.main(["lobovsky", str(tmp_path / "late")]) == 1
    res = json.loads((tmp_path / "late" / "checks.json").read_text())
    for name, _, _ in checks.LOBOVSKY_SENSORS:
        f = res["figures"]
        assert not f[f"{name}_arrival_error"]["met"] and f[f"{name}_plateau_error"]["met"]

    _write_run(tmp_path / "high", tstar, _reference_series(tstar, scale=1.2))
    assert checks.main(["lobovsky", str(tmp_path / "high")]) == 1
    f = json.loads((tmp_path / "high" / "checks.json").read_text())["figures"]
    for name, _, _ in checks.LOBOVSKY_SENSORS:
        assert f[f"{name}_arrival_error"]["met"]
        assert f[f"{name}_plateau_error"]["value"] == pytest.approx(0.2, abs=0.01)


def test_lobovsky_check_refuses_a_short_run_or_missing_sensor(tmp_path: Path) -> None:
    tstar = np.arange(0.0, 4.0, 0.01)
    _write_run(tmp_path / "short", tstar, _reference_series(tstar))
    assert checks.main(["lobovsky", str(tmp_path / "short")]) == 2
    case = load_case(ROOT / "cases/lobovsky_2014.toml", ["probes.sensor3=[1.6, 0.03]"])
    with pytest.raises(checks.CaseError, match="downstream wall"):
        checks.lobovsky_series(case, {"time": tstar})


def test_lobovsky_case_puts_the_probes_on_the_sensors() -> None:
    case = load_case(ROOT / "cases/lobovsky_2014.toml")
    assert [(p.x, p.y) for p in case.probes] == [(1.61, 0.003), (1.61, 0.03), (1.61, 0.08)]
    assert case.tank.walls.right == "free-slip" and case.tank.walls.top == "open"
    assert case.time.cfl > 0 and case.time.end * math.sqrt(G / 0.3) > checks.LOBOVSKY_PLATEAU[1]
