"""Property-based tests (hypothesis): bad input never reaches a traceback.

Mutated and random case files and `--set` lists either parse to a `Case` or raise the
documented `CaseError` (one line `KEY = VALUE: what is allowed`); the command line turns
every such error into that line and exit code 2, on 1 and 2 ranks (a few subprocess
examples, the rest in process).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from gimp_par.config.case import apply_overrides, parse_case
from gimp_par.config.model import Case
from gimp_par.config.schema import BOOL, FLOAT, INT, PAIR, POLYGON, QUAD, SCHEMA, STR, Kind
from gimp_par.errors import CaseError

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only

ROOT = Path(__file__).resolve().parents[2]
BASE_TEXT = (ROOT / "cases" / "dam_break_cfl.toml").read_text()
BASE = tomllib.loads(BASE_TEXT)
# the base with water's viscosity and a porous zone, for the [[porous]] keys
POROUS_TEXT = BASE_TEXT.replace("viscosity = 0.0 ", "viscosity = 1.0e-3") + """
[[porous]]
x = [0.3, 0.584]
y = [0.0, 0.1]
porosity = 0.49
closure = "jensen"
d50 = 0.0159
alpha = 500
beta = 2
"""
assert POROUS_TEXT.count("viscosity = 1.0e-3") == 1

# every dotted key path of the base case (tables and leaves)
def _paths(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        p = f"{prefix}.{k}" if prefix else k
        out.append(p)
        if isinstance(v, dict):
            out += _paths(v, p)
    return out


PATHS = _paths(BASE) + ["fluid.blocks[0].x", "fluid.blocks[0].y", "fluid.blocks[0].velocity"]
NAMES = st.text(st.sampled_from("abcdefghijklmnopqrstuvwxyz_."), min_size=1, max_size=12)
SCALARS = st.one_of(
    st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(), st.text(max_size=8), st.none(),
)
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=3))


def _toml_literal(v: object) -> str:
    """`v` as the text of a `--set` value (TOML, or a bare string when it is not)."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) \
            else repr(v)
    if isinstance(v, str):
        return v
    if isinstance(v, list):
        return "[" + ", ".join(_toml_literal(x) or '""' for x in v) + "]"
    return str(v)


def _outcome(text: str, overrides: list[str]) -> Case | CaseError:
    try:
        return parse_case(text, "fuzz.toml", overrides)
    except CaseError as e:
        return e


def _check_error(e: CaseError) -> None:
    line = str(e)
    assert "\n" not in line and " = " in line and ": " in line, line
    assert line.startswith(e.key), line


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.one_of(st.sampled_from(PATHS), NAMES), VALUES), max_size=4))
def test_mutated_overrides_give_a_case_or_a_one_line_error(mutations) -> None:
    overrides = [f"{k}={_toml_literal(v)}" for k, v in mutations]
    result = _outcome(BASE_TEXT, overrides)
    if isinstance(result, CaseError):
        _check_error(result)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200))
def test_random_text_gives_a_case_or_a_one_line_error(text: str) -> None:
    result = _outcome(text, [])
    if isinstance(result, CaseError):
        _check_error(result)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(BASE_TEXT.splitlines()), st.integers(0, 200), st.text(max_size=6))
def test_edited_case_lines_give_a_case_or_a_one_line_error(line, pos, insert) -> None:
    """Insert random characters into one line of the base file."""
    lines = BASE_TEXT.splitlines()
    i = lines.index(line)
    p = min(pos, len(line))
    lines[i] = line[:p] + insert + line[p:]
    result = _outcome("\n".join(lines) + "\n", [])
    if isinstance(result, CaseError):
        _check_error(result)


def test_apply_overrides_rejects_malformed_keys() -> None:
    for bad in ("=1", "a..b=1", "a[x]=1", "noequals", "a.b[0=1"):
        with pytest.raises(CaseError):
            apply_overrides({}, (bad,))


# ---------------------------------------------------------------- each message class
def _leaf_keys() -> list[tuple[str, Kind]]:
    """(dotted key, kind) of every plain key of the schema the base case can hold: the
    tables, the first fluid block and the first porous zone of POROUS_TEXT (not the
    named entries)."""
    out = []
    for table in SCHEMA:
        if table.entry is not None or (table.array
                                       and table.path not in ("fluid.blocks", "porous")):
            continue
        prefix = f"{table.path}[0]" if table.array else table.path
        out += [(f"{prefix}.{k.name}" if prefix else k.name, k.kind) for k in table.keys]
    return out


# per kind: (value text, the reason the message must give)
BAD_VALUES = {
    FLOAT: [("nan", "must be finite, got nan"), ("-inf", "must be finite, got -inf"),
            ('"x"', "got a string"), ("true", "got a bool"), ("[1.0]", "got an array of 1")],
    PAIR: [("[0.0, nan]", "element 2 must be finite, got nan"),
           ("[inf, 0.0]", "element 1 must be finite, got inf"),
           ("[1.0, 2.0, 3.0]", "got an array of 3, not 2 numbers"),
           ('[1.0, "a"]', "element 2 is a string"), ("0.5", "got a float")],
    QUAD: [("[0.0, 0.0, 0.0, nan]", "element 4 must be finite, got nan"),
           ("[0.0, 0.0]", "got an array of 2, not 4 numbers")],
    POLYGON: [("[[0.0, 0.0], [1.0, nan], [0.0, 1.0]]",
               "vertex 2: element 2 must be finite, got nan"),
              ("[[0.0, 0.0], [1.0, 0.0]]", "got 2 vertices: a polygon needs 3 to 16"),
              ('"a"', "got a string"), ("[[0.0, 0.0], [1.0], [0.0, 1.0]]",
                                        "vertex 2: got an array of 1, not 2 numbers")],
    INT: [("1.5", "got a float (1.5)"), ('"3"', "got a string"), ("nan", "got a float")],
    BOOL: [("1", "got an int"), ('"yes"', "got a string")],
    STR: [("1", "got an int"), ("[1]", "got an array of 1")],
}
MESSAGE_CASES = [(key, kind.label, text, reason) for key, kind in _leaf_keys()
                 for text, reason in BAD_VALUES.get(kind, [])]


def test_every_kind_of_the_schema_has_its_bad_values() -> None:
    """The message classes below cover every kind a plain key of the schema has."""
    kinds = {kind for _, kind in _leaf_keys()}
    assert kinds <= set(BAD_VALUES), kinds - set(BAD_VALUES)
    assert len(MESSAGE_CASES) > 100


@pytest.mark.serial_only  # pure Python: nothing depends on the rank count
@pytest.mark.parametrize(("key", "label", "text", "reason"), MESSAGE_CASES,
                         ids=[f"{k}={t}" for k, _, t, _ in MESSAGE_CASES])
def test_a_bad_value_names_the_key_the_value_and_what_is_wrong(key, label, text, reason):
    """Each key, given a value of each wrong class (not finite, a string, a bool, an
    array of the wrong length, a float for an int...), is refused in one line that names
    the key, the value, the type it expects and the reason."""
    e = _outcome(POROUS_TEXT if key.startswith("porous[") else BASE_TEXT, [f"{key}={text}"])
    assert isinstance(e, CaseError), f"{key}={text} was accepted"
    _check_error(e)
    assert str(e).startswith(f"{key} = "), str(e)
    assert f"expected {label}: {reason}" in str(e), str(e)


# ---------------------------------------------------------------- command line, 1 and 2 ranks
MPIEXEC = shutil.which("mpiexec.mpich") or shutil.which("mpiexec")


@pytest.mark.serial_only
@pytest.mark.parametrize("nranks", [1, 2])
@settings(max_examples=6, deadline=None, suppress_health_check=[
    HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(PATHS), VALUES), min_size=1, max_size=2))
def test_command_line_bad_input_exits_2_with_one_line(tmp_path_factory, nranks, mutations):
    overrides = [f"{k}={_toml_literal(v)}" for k, v in mutations]
    assume(not any("\x00" in o for o in overrides))  # no command line carries a NUL
    result = _outcome(BASE_TEXT, overrides)
    assume(isinstance(result, CaseError))  # valid cases run elsewhere (and may be large)
    out = tmp_path_factory.mktemp("fuzz") / "run"
    args = ["cases/dam_break_cfl.toml", "--out", str(out)]
    for o in overrides:
        args += ["--set", o]
    res = subprocess.run([MPIEXEC, "-n", str(nranks), sys.executable, "-m", "gimp_par", *args],
                         capture_output=True, text=True, timeout=120, cwd=ROOT,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, res.stderr
    assert len(lines) == 1 and lines[0].startswith("gimp_par: error: "), res.stderr
    assert "Traceback" not in res.stderr
    assert not out.exists()
