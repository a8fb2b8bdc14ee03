"""gimp_par.tools.plot: the rasteriser, the frames, the animation and the dam-break
comparison of a coarse dam break run in process (one rank, a few seconds)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT
from mpi4py import MPI
from PIL import Image

from gimp_par.config.case import load_case
from gimp_par.run import rundir
from gimp_par.run.output import RunOutput, prepare_run_dir, read_snapshot
from gimp_par.run.simulation import Simulation
from gimp_par.tools import plot, validate

pytestmark = pytest.mark.serial_only  # the tool runs on one process

COARSE = ["grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.1",
          "output.interval=0.05"]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished coarse Martin & Moyce dam break to t = 0.1 s: 200 particles, 3 snapshots."""
    comm = MPI.COMM_WORLD
    case = load_case(ROOT / "cases/dam_break_cfl.toml", COARSE)
    run_dir = prepare_run_dir(comm, tmp_path_factory.mktemp("plot") / "run", overwrite=False)
    sim = Simulation(case, comm)
    out = RunOutput(comm, run_dir, case.source_text, {"overrides": json.dumps(COARSE)},
                    case.nx_cells, case.ny_cells, case.grid.cell_size)
    sim.connect(out)
    sim.run(progress=False)
    out.finish("completed", f"{sim.loop.step} steps")
    sim.destroy()
    return run_dir


def _copy(run: Path, to: Path, status: str) -> Path:
    """A copy of the run whose run.json says `status`."""
    shutil.copytree(run, to, ignore=shutil.ignore_patterns("plots"))
    info = json.loads((to / "run.json").read_text())
    info.update(status=status, message="non_finite: the pressure is nan")
    (to / "run.json").write_text(json.dumps(info))
    return to


def test_splat_puts_each_particles_value_on_its_square_of_pixels() -> None:
    """k x k pixels nearest each particle get its value, overlaps their mean, the rest
    nan; a particle over the edge keeps the pixels inside, one outside is dropped."""
    r = plot.Raster(nx=10, ny=6, pixel=0.1, k=3)
    x = np.array([0.25, 0.75, 0.45, 0.02, 5.0])
    y = np.array([0.15, 0.45, 0.15, 0.55, 0.3])
    v = np.array([1.0, 5.0, 3.0, 7.0, 100.0])
    image = plot.splat(x, y, v, r)
    want = np.full((6, 10), np.nan)
    want[0:3, 1:4] = 1.0   # (0.25, 0.15): pixel (j 1, i 2) and its ring
    want[3:6, 6:9] = 5.0   # (0.75, 0.45)
    want[0:3, 3:6] = 3.0   # (0.45, 0.15) overlaps the first in column 3
    want[0:3, 3] = 2.0
    want[4:6, 0:2] = 7.0   # (0.02, 0.55): its square's left column and top row are outside
    np.testing.assert_array_equal(image, want)
    one = plot.splat(x[:1], y[:1], v[:1], plot.Raster(10, 6, 0.1, 1))
    assert one[1, 2] == 1.0 and np.isnan(one).sum() == 59


def test_the_square_is_the_particle_spacing_in_pixels() -> None:
    assert plot.Raster.of_tank(0.584, 0.584, 0.00365, 800) == plot.Raster(800, 800, 0.00073, 5)
    assert plot.Raster.of_tank(1.0, 0.5, 1e-4, 100).k == 1
    assert plot.Raster.of_tank(1.0, 0.5, 0.9, 100).k == plot.MAX_SPLAT
    assert plot.Raster.of_tank(1.0, 0.25, 0.01, 100).ny == 25


def test_the_chosen_times_are_the_nearest_snapshots() -> None:
    times = [0.0, 0.05, 0.1, 0.15, 0.2]
    assert plot.nearest_snapshots(times, [0.12, 0.01, 0.04, 9.0]) == [0, 1, 2, 4]
    assert plot.nearest_snapshots(times, None, 3) == [0, 2, 4]
    assert plot.nearest_snapshots(times[:2], None) == [0, 1]


def test_plot_writes_the_frames_the_animation_and_the_front(
        run: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "plots"
    assert plot.main([str(run), "--out", str(out), "--format", "gif", "--pixels", "400"]) == 0
    printed = capsys.readouterr().out.split()
    snaps = rundir.snapshot_paths(run)
    times = [read_snapshot(s)["time"] for s in snaps]
    frames = [out / f"frame_pressure_t{t:.4f}.png" for t in times]
    assert printed == [str(p) for p in [*frames, out / "pressure.gif", out / "front.png",
                                        out / "height.png", out / "clustering.png"]]
    for png in frames:
        with Image.open(png) as im:
            rgb = np.asarray(im.convert("RGB"), dtype=np.uint32).reshape(-1, 3)
        colours = np.unique(rgb[:, 0] << 16 | rgb[:, 1] << 8 | rgb[:, 2])
        assert rgb.shape[0] > 400 * 400 and colours.size > 20
    with Image.open(out / "pressure.gif") as gif:
        assert gif.n_frames == len(snaps) == 3
    assert (out / "front.png").stat().st_size > 10_000


def test_one_colour_scale_the_range_over_the_chosen_frames(run: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture) -> None:
    snaps = rundir.snapshot_paths(run)
    p = [read_snapshot(s)["particles"] for s in snaps[1:]]
    res = plot.plot_run(run, tmp_path / "a", times=[0.05, 0.1], pixels=200,
                        animation="none")
    assert res.scale == (min(q["p"].min() for q in p), max(q["p"].max() for q in p))
    assert [f.name for f in res.files[:2]] == [f"frame_pressure_t{t:.4f}.png" for t in
                                               (read_snapshot(s)["time"] for s in snaps[1:])]
    speed = plot.plot_run(run, tmp_path / "b", field="speed", times=[0.1], vmax=2.0,
                          animation="gif")  # at the default 800 pixels
    u = read_snapshot(snaps[-1])["particles"]
    assert speed.scale == (float(np.hypot(u["u"], u["v"]).min()), 2.0)
    assert speed.files[1].name == "speed.gif"
    with capsys.disabled():
        print(f"\n  animation of {len(snaps)} snapshots (coarse run): {speed.animation_s:.2f} s")


def test_a_failed_run_is_refused_in_one_line_and_plotted_with_partial(
        run: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    failed = _copy(run, tmp_path / "failed", "failed")
    assert plot.main([str(failed), "--no-animation", "--pixels", "200"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("gimp_par.plot: error: ")
    assert "the run failed (non_finite" in err and "--partial plots the 3 snapshot(s)" in err
    assert not (failed / "plots").exists()
    assert plot.main([str(failed), "--partial", "--no-animation", "--times", "0.1",
                      "--pixels", "200"]) == 0
    assert len(list((failed / "plots").glob("frame_pressure_t*.png"))) == 1
    assert (failed / "plots" / "front.png").is_file()
    (failed / "case.toml").unlink()
    assert plot.main([str(failed), "--partial"]) == 2
    assert "case.toml" in capsys.readouterr().err


def test_only_a_martin_moyce_dam_break_gets_the_front(run: Path, tmp_path: Path) -> None:
    assert validate.dam_break_geometry(run) == validate.run_geometry(run)
    other = _copy(run, tmp_path / "wide", "completed")
    case = (other / "case.toml").read_text()
    (other / "case.toml").write_text(case.replace("x = [0.0, 0.146]", "x = [0.0, 0.2]"))
    assert validate.dam_break_geometry(other) is None
    res = plot.plot_run(other, tmp_path / "p", times=[0.0], pixels=200, animation="none")
    assert not any(f.name == "front.png" for f in res.files)


def test_rasterising_a_million_particles(capsys: pytest.CaptureFixture) -> None:
    """The time to rasterise 1 M particles at 800 pixels across (printed, not asserted)."""
    rng = np.random.default_rng(1)
    n = 1_000_000
    x, y = rng.uniform(0.0, 0.584, n), rng.uniform(0.0, 0.292, n)
    v = rng.uniform(0.0, 3000.0, n)
    raster = plot.Raster.of_tank(0.584, 0.584, np.sqrt(0.584 * 0.292 / n), 800)
    t0 = time.perf_counter()
    image = plot.splat(x, y, v, raster)
    elapsed = time.perf_counter() - t0
    assert np.isfinite(image[:390]).mean() > 0.9 and np.isnan(image[410:]).all()
    with capsys.disabled():
        print(f"\n  rasterise 1 M particles ({raster.nx} x {raster.ny} pixels, k = {raster.k}): "
              f"{elapsed:.3f} s")


def test_mp4_without_ffmpeg_is_refused_before_anything_is_drawn(
        run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(SystemExit) as exit_:
        plot.main([str(run), "--out", str(tmp_path / "p"), "--format", "mp4"])
    assert exit_.value.code == 2 and not (tmp_path / "p").exists()
