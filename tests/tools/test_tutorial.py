"""docs/tutorial.md, run as written.

The tutorial's `toml` blocks are saved under the name on their first line, its `bash`
blocks run in order with `bash -euo pipefail`, verbatim, in one fresh directory (the
tutorial's "your own directory"; its paths are relative to it), with this interpreter's
directory first on PATH (`python` is the environment's) and PYTHONPATH at this
checkout. `mpiexec.mpich -n 2` is run as written: this test runs on one rank and
launches the 2-rank jobs itself, so it is serial-only. A block that exits non-zero or
runs past its timeout fails every test here; the tests then check what the tutorial
says the commands produce. `text` blocks are outputs shown to the reader, not run.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from gimp_par.config.case import load_case, parse_case
from gimp_par.errors import CaseError
from gimp_par.run.output import read_snapshot
from gimp_par.run.rundir import read_timeseries, snapshot_paths
from gimp_par.tools.study import load_study

pytestmark = pytest.mark.serial_only

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "tutorial.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```[ \t]*$", re.M | re.S)
KINDS = {"toml", "bash", "text"}
BLOCK_TIMEOUT_S = 180  # one block; the whole tutorial takes about 40 s


@dataclass(frozen=True)
class Block:
    kind: str
    code: str


@dataclass(frozen=True)
class Ran:
    code: str
    stdout: str
    stderr: str


def doc_blocks(text: str) -> list[Block]:
    """The fenced blocks of the tutorial, in order."""
    return [Block(m.group(1), m.group(2)) for m in FENCE.finditer(text)]


def file_name(block: Block) -> str:
    """The file a `toml` block is saved as: the name its first line gives."""
    m = re.fullmatch(r"# ([\w.-]+\.toml)(:.*)?", block.code.splitlines()[0])
    assert m, f"a toml block must start with '# NAME.toml': {block.code.splitlines()[0]!r}"
    return m.group(1)


def environment() -> dict[str, str]:
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    return dict(os.environ, PATH=path, PYTHONPATH=str(ROOT))


def run_block(code: str, cwd: Path, timeout: float = BLOCK_TIMEOUT_S) -> Ran:
    """Run one bash block; AssertionError if it fails or runs past `timeout` s (its whole
    process group is then killed, the MPI jobs with it)."""
    proc = subprocess.Popen(["bash", "-euo", "pipefail", "-c", code], cwd=cwd,
                            env=environment(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise AssertionError(f"timed out after {timeout} s:\n{code}\n{out}\n{err}") from None
    assert proc.returncode == 0, f"exit {proc.returncode}:\n{code}\n--- stdout\n{out}\n" \
                                 f"--- stderr\n{err}"
    return Ran(code, out, err)


@dataclass
class Tutorial:
    dir: Path
    blocks: list[Block]
    ran: list[Ran]

    def output_of(self, command: str) -> str:
        """stdout + stderr of the one bash block that contains `command`."""
        found = [r for r in self.ran if command in r.code]
        assert len(found) == 1, f"{len(found)} blocks contain {command!r}"
        return found[0].stdout + found[0].stderr

    def texts(self) -> str:
        """Every output block the tutorial shows, one text."""
        return "\n".join(b.code for b in self.blocks if b.kind == "text")

    def toml(self, name: str) -> str:
        (text,) = [b.code for b in self.blocks if b.kind == "toml" and file_name(b) == name]
        return text


@pytest.fixture(scope="module")
def tutorial(tmp_path_factory: pytest.TempPathFactory) -> Tutorial:
    """The whole tutorial, run once in a fresh directory."""
    where = tmp_path_factory.mktemp("tutorial")
    blocks = doc_blocks(DOC.read_text(encoding="utf-8"))
    ran = []
    for b in blocks:
        if b.kind == "toml":
            (where / file_name(b)).write_text(b.code, encoding="utf-8")
        elif b.kind == "bash":
            ran.append(run_block(b.code, where))
    return Tutorial(where, blocks, ran)


# -- the harness itself (no runs) -----------------------------------------------------


def test_the_doc_has_only_known_blocks_and_its_toml_files_are_valid(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocks = doc_blocks(DOC.read_text(encoding="utf-8"))
    kinds = [b.kind for b in blocks]
    assert set(kinds) <= KINDS, f"blocks of kind {set(kinds) - KINDS} would not be run"
    assert kinds.count("toml") == 2 and kinds.count("bash") >= 8
    for b in blocks:
        if b.kind == "toml":
            tomllib.loads(b.code)  # a TOML syntax error fails here
            (tmp_path / file_name(b)).write_text(b.code, encoding="utf-8")
    case = load_case(tmp_path / "obstacle.toml")  # every key validated (CaseError)
    assert case.name == "obstacle" and case.obstacles and case.output.checkpoint_interval > 0
    # the study's base is found next to the study file, whatever the cwd
    monkeypatch.chdir(ROOT)
    study = load_study(tmp_path / "obstacle_h.toml")  # every run's case validated too
    assert study.base == (tmp_path / "obstacle.toml").resolve() and len(study.runs) == 3
    assert not study.dam_break  # no Martin & Moyce figures with a block in the way


def test_a_wrong_case_key_is_refused_by_the_check() -> None:
    """What the test above relies on: a case with a key the schema lacks is an error."""
    text = doc_blocks(DOC.read_text(encoding="utf-8"))[0].code
    bad = text.replace("[grid]\n", "[grid]\ncels = 3\n")
    assert bad != text
    with pytest.raises(CaseError, match="cels"):
        parse_case(bad, "obstacle.toml")


def test_a_failing_command_fails_its_block(tmp_path: Path) -> None:
    with pytest.raises(AssertionError, match="exit 1"):
        run_block("true\nfalse\necho not reached", tmp_path)
    with pytest.raises(AssertionError, match="exit 3"):  # pipefail: not hidden by a pipe
        run_block("python -c 'raise SystemExit(3)' | cat", tmp_path)
    with pytest.raises(AssertionError, match="timed out"):
        run_block("sleep 30", tmp_path, timeout=0.5)


# -- what the tutorial says its commands produce --------------------------------------


def test_the_case_runs_on_two_ranks_as_written(tutorial: Tutorial) -> None:
    run = tutorial.dir / "runs" / "obstacle"
    assert (run / "case.toml").read_text(encoding="utf-8") == tutorial.toml("obstacle.toml")
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "completed" and info["n_ranks"] == 2
    out = tutorial.output_of("python -m gimp_par obstacle.toml\n")
    assert "case 'obstacle' on 2 rank(s), 80 x 80 cells, 800 particles" in out
    # the lines the tutorial shows word for word are the ones the run prints
    shown = tutorial.texts().splitlines()
    for prefix in ("  models: ", "  leaves out: ", '  pressure.solver = "auto" picked'):
        (line,) = [ln for ln in shown if ln.startswith(prefix)]
        assert line in out.splitlines(), (line, out)
    assert re.search(r"^done: t = 0\.4 s in \d+ steps, [\d.]+ s wall$", out, re.M), out
    assert re.search(r"^  steps by what bound them: cfl_grid \d+", out, re.M), out
    check = tutorial.output_of("python -m gimp_par.case obstacle.toml --ranks 2")
    assert check.startswith("obstacle: ok, 80 x 80 cells, 800 particles")


def test_the_pictures_are_written(tutorial: Tutorial) -> None:
    plots = tutorial.dir / "runs" / "obstacle" / "plots"
    frames = sorted(plots.glob("frame_pressure_t*.png"))
    assert len(frames) == 6
    animation = [p for p in (plots / "pressure.gif", plots / "pressure.mp4") if p.is_file()]
    assert len(animation) == 1
    speed = sorted(plots.glob("frame_speed_t*.png"))
    times = [float(p.stem.removeprefix("frame_speed_t")) for p in speed]
    assert len(times) == 2 and np.allclose(times, [0.15, 0.3], atol=0.01), times
    for p in [*frames, *speed]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    printed = tutorial.output_of("python -m gimp_par.plot runs/obstacle\n")
    assert all(str(p.relative_to(tutorial.dir)) in printed for p in [*frames, *animation])
    assert not (plots / "front.png").exists()  # no Martin & Moyce plots with a block


def test_the_xdmf_holds_the_fields_the_tutorial_names(tutorial: Tutorial) -> None:
    run = tutorial.dir / "runs" / "obstacle"
    root = ET.parse(run / "gimp_par.xdmf").getroot()
    steps = root.findall("./Domain/Grid/Grid")
    assert len(steps) == len(snapshot_paths(run)) >= 9
    doc = DOC.read_text(encoding="utf-8")
    for step in steps:
        grids = {g.get("Name"): g for g in step.findall("Grid")}
        assert set(grids) == {"particles", "cells"}
        fields = {n: {a.get("Name") for a in g.findall("Attribute")} for n, g in grids.items()}
        assert fields["particles"] == {"gid", "x", "y", "u", "v", "p", "rank"}
        assert fields["cells"] == {"mass", "pressure", "u", "v"}
        for item in step.iter("DataItem"):
            if item.get("Format") == "HDF":
                file, _, dataset = item.text.strip().partition(":")
                assert (run / file).is_file() and dataset.startswith(("/particles/", "/grid/"))
    for name in fields["particles"] | fields["cells"]:
        assert f"`{name}`" in doc, name  # the tutorial names every field there is


def test_the_study_runs_three_cell_sizes_and_the_convergence_table_is_printed(
    tutorial: Tutorial,
) -> None:
    study = tutorial.dir / "runs" / "obstacle_h"
    rows = (study / "results.csv").read_text().splitlines()
    assert len(rows) == 4
    for h in ("0.0292", "0.0146", "0.0073"):
        run = study / f"grid.cell_size={h}"
        info = json.loads((run / "run.json").read_text())
        assert info["status"] == "completed" and info["n_ranks"] == 2
        assert f"grid.cell_size={h}" in tutorial.output_of("--dry-run")
        assert load_case(run / "case.toml", [f"grid.cell_size={h}"]).grid.cell_size == float(h)
    assert all(",stable," in r for r in rows[1:]), rows
    out = tutorial.output_of("python -m gimp_par.convergence")
    assert out.startswith("reference: grid.cell_size=0.0073 (h = 0.0073 m, CFL 0.5)")
    assert "| run | h (m) | step | front vs reference | height vs reference |" in out
    row = r"^\| grid\.cell_size=(\S+) \| \S+ \| CFL 0\.5 \| ([\d.]+)% \| ([\d.]+)% \|$"
    table = re.findall(row, out, re.M)
    assert [h for h, _, _ in table] == ["0.0292", "0.0146"]
    front = [float(f) for _, f, _ in table]
    assert 0 < front[1] < front[0]  # the front converges (the tutorial says so)
    assert re.search(r"^observed order from h = 0\.0292, 0\.0146, 0\.0073: front -?[\d.]+, "
                     r"height -?[\d.]+$", out, re.M), out
    assert re.search(r"^least-squares order against the reference, front: -?[\d.]+$", out, re.M)
    assert (study / "convergence.png").read_bytes()[:4] == b"\x89PNG"


def test_the_restart_extends_the_run_and_matches_the_uninterrupted_one_bit_for_bit(
    tutorial: Tutorial,
) -> None:
    restarted = tutorial.dir / "runs" / "obstacle"
    whole = tutorial.dir / "runs" / "obstacle_0.6"
    info = json.loads((restarted / "run.json").read_text())
    assert info["status"] == "completed" and len(info["restarts"]) == 1
    r = info["restarts"][0]
    assert r["ranks"] == r["checkpoint_ranks"] == 2 and 0.0 < r["time"] < 0.4
    out = tutorial.output_of("--restart runs/obstacle")
    assert re.search(r"restart from \S+ckpt_\d{9}\.h5 \(t = [\d.]+ s, step \d+", out), out
    assert re.search(r"^done: t = 0\.6 s at step \d+: \d+ steps since the restart at "
                     r"t = 0\.3\d* s", out, re.M), out
    # the tutorial's own comparison printed its verdict ...
    printed = tutorial.output_of("python - <<'EOF'")
    assert "identical: True" in printed and "identical: False" not in printed
    # ... and, independently of its code: every row and every snapshot the same bits
    a, b = read_timeseries(restarted), read_timeseries(whole)
    assert a.keys() == b.keys() and a["time"][-1] == pytest.approx(0.6)
    for k in a:
        if k != "wall_time":
            assert np.array_equal(a[k], b[k], equal_nan=True), k
    sa, sb = snapshot_paths(restarted), snapshot_paths(whole)
    assert len(sa) == len(sb) == 13
    for x, y in zip(sa, sb, strict=True):
        pa, pb = read_snapshot(x), read_snapshot(y)
        assert pa["time"] == pb["time"] and pa["step"] == pb["step"]
        for k in pa["particles"]:
            assert np.array_equal(pa["particles"][k], pb["particles"][k]), (x.name, k)
        for k in pa["grid"]:
            assert np.array_equal(pa["grid"][k], pb["grid"][k]), (x.name, k)
