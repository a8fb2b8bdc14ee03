"""gimp_par.tools.convergence on synthetic runs: the difference of two runs' curves at the
compared points and the observed order of a refinement sequence."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT

from gimp_par.tools import convergence

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only


def fake_run(where: Path, name: str, h: float, error: float) -> Path:
    """A finished dam-break run at cell size h whose front and height are the smooth
    curves below times (1 + error)."""
    d = where / name
    d.mkdir()
    (d / "case.toml").write_text((ROOT / "cases/dam_break_cfl.toml").read_text())
    over = [f"grid.cell_size={h!r}", f"particles.spacing={h!r}", "time.end=0.4"]
    (d / "run.json").write_text(json.dumps({"status": "completed",
                                            "provenance": {"overrides": json.dumps(over)}}))
    t = np.linspace(0.0, 0.4, 161)
    front = (0.146 + 2.0 * t ** 2) * (1 + error)
    height = (0.292 - 0.5 * t) * (1 + error)
    rows = "\n".join(f"{a:.17g},{b:.17g},{c:.17g}" for a, b, c in zip(t, front, height,
                                                                     strict=True))
    (d / "timeseries.csv").write_text("time,front,height\n" + rows + "\n")
    return d


def test_difference_and_observed_order(tmp_path: Path) -> None:
    """Runs whose curves are off by C h^2 give differences C h^2 from the exact one and an
    observed order of 2 from successive differences (no reference needed)."""
    hs = (0.0146, 0.0073, 0.00365)
    dirs = [fake_run(tmp_path, f"r{k}", h, 50.0 * h * h) for k, h in enumerate(hs)]
    exact = fake_run(tmp_path, "exact", 0.001825, 0.0)
    runs = [convergence.load_run(d)[0] for d in dirs]
    ref = convergence.load_run(exact)[0]
    for r, h in zip(runs, hs, strict=True):
        df, dh = convergence.difference(r, ref)
        assert df == pytest.approx(50.0 * h * h, rel=1e-9)
        assert dh == pytest.approx(50.0 * h * h, rel=1e-9)
    # successive differences are relative to the finer run, (1 + C h^2): 2 to 0.3%
    ((pf, ph),) = convergence.observed_orders(runs)
    assert pf == pytest.approx(2.0, abs=0.006) and ph == pytest.approx(2.0, abs=0.006)
    assert runs[0].h == 0.0146 and runs[0].dt_label == "CFL 0.5"
    assert convergence.main([str(d) for d in dirs] + ["--reference", str(exact)]) == 0


def test_compared_points_end_where_the_front_meets_the_wall() -> None:
    """Front points only while T <= 3.2, height points only while tau <= 3."""
    ft, ht = convergence.compared_times(0.146, 2.0, 9.8)
    assert ft.size > 5 and ht.size > 5
    assert ft[-1] * math.sqrt(2.0 * 9.8 / 0.146) <= 3.2
    assert ht[-1] * math.sqrt(9.8 / 0.146) <= 3.0


def test_a_run_that_ends_early_is_refused(tmp_path: Path) -> None:
    """A run cut short (its series stops before its time.end) and a finished run whose
    time.end comes before the last compared point are both refused, each saying why."""
    d = fake_run(tmp_path, "short", 0.0073, 0.0)
    text = (d / "timeseries.csv").read_text().splitlines()
    (d / "timeseries.csv").write_text("\n".join(text[:40]) + "\n")
    with pytest.raises(ValueError, match="the run stopped early"):
        convergence.load_run(d)
    assert convergence.main([str(d)]) == 2
    info = json.loads((d / "run.json").read_text())
    end = float(text[39].split(",")[0])
    info["provenance"]["overrides"] = json.dumps([*json.loads(
        info["provenance"]["overrides"]), f"time.end={end!r}"])
    (d / "run.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="before the last compared point"):
        convergence.load_run(d)
    assert convergence.main([str(d)]) == 2
