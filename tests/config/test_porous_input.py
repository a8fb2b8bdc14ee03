"""The case input of porous zones (`[[porous]]`, issue 22): each closure's derived
coefficients against hand-computed values, every bad input refused in one line that
names the key (CaseError in process, exit code 2 from the commands), and `--set`
overrides of the zones (the memory estimate's porous fields: test_footprint.py).

Pure Python, no MPI in process; one command-line run on one rank.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gimp_par.config import case as case_module
from gimp_par.config.case import parse_case
from gimp_par.config.model import POROUS_CLOSURES, POROUS_COEFFICIENTS, Case, PorousZone
from gimp_par.config.schema import TABLES
from gimp_par.errors import CaseError

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only

ROOT = Path(__file__).resolve().parents[2]

# a 0.2 m x 0.1 m tank, water 0.05 m deep, a porous zone on the bottom to the right
BASE = """\
[tank]
width = 0.2
height = 0.1
[grid]
cell_size = 0.01
[fluid]
viscosity = 1.0e-3
[[fluid.blocks]]
x = [0, 0.2]
y = [0, 0.05]
[[obstacles]]
x = [0.0, 0.02]
y = [0.06, 0.08]
[time]
end = 0.5
dt = 1e-3
"""
NU = 1.0e-3 / 1000.0  # fluid.viscosity / fluid.density (m^2/s)


def zone(closure: str, coefficients: str, x: str = "[0.1, 0.2]", y: str = "[0.0, 0.037]",
         porosity: float = 0.49) -> str:
    """One [[porous]] table of `closure` with the TOML lines `coefficients`."""
    return (f'[[porous]]\nx = {x}\ny = {y}\nporosity = {porosity!r}\nclosure = "{closure}"\n'
            + coefficients)


def polygon_zone(polygon: str, coefficients: str = "d50 = 0.01\n", extra: str = "") -> str:
    """One [[porous]] table of closure "ergun" with the TOML `polygon` (and `extra` lines)."""
    return (f'[[porous]]\npolygon = {polygon}\nporosity = 0.4\nclosure = "ergun"\n'
            + extra + coefficients)


JENSEN = zone("jensen", "d50 = 0.0159\nalpha = 500\nbeta = 2\nkc = 128\ngamma_p = 0.34\n")
# a valid zone of each closure
VALID = {
    "jensen": JENSEN,
    "ergun": zone("ergun", "d50 = 0.01\n"),
    "olaflow": zone("olaflow", "d50 = 0.02\na = 50\nb = 1.2\n"),
    "kozeny-carman": zone("kozeny-carman", "d50 = 0.01\n"),
    "darcy-forchheimer": zone("darcy-forchheimer", "permeability = 1e-8\n"),
}


def porous(text: str, overrides: tuple[str, ...] = ()) -> tuple[PorousZone, ...]:
    return parse_case(BASE + text, "p.toml", overrides).porous


def error(text: str, overrides: tuple[str, ...] = ()) -> CaseError:
    with pytest.raises(CaseError) as info:
        parse_case(BASE + text, "p.toml", overrides)
    return info.value


def check_one_line(e: CaseError) -> None:
    """The documented form (tests/config/test_fuzz_input.py): one line `KEY = VALUE:
    what is allowed`, starting with the key."""
    line = str(e)
    assert "\n" not in line and " = " in line and ": " in line, line
    assert line.startswith(f"{e.key} = "), line


# ---------------------------------------------------------------- the derived coefficients


def test_no_porous_table_means_no_zones() -> None:
    assert parse_case(BASE).porous == ()
    assert parse_case(BASE, overrides=("porous=[]",)).porous == ()


def test_jensen() -> None:
    """Jensen et al. 2014 with their coefficients at n = 0.49, d50 = 15.9 mm, nu = 1e-6."""
    (z,) = porous(JENSEN)
    assert (z.x0, z.x1, z.y0, z.y1) == (0.1, 0.2, 0.0, 0.037)  # not on cell faces
    assert (z.porosity, z.closure, z.d50) == (0.49, "jensen", 0.0159)
    assert z.linear == pytest.approx(500 * 0.51**2 / 0.49**3 * 1e-6 / 0.0159**2, rel=1e-12)
    assert z.linear == pytest.approx(4.372480363863958, rel=1e-12)
    assert z.quadratic == pytest.approx(2 * (1 + 7.5 / 128) * 0.51 / (0.49**3 * 0.0159),
                                        rel=1e-12)
    assert z.added_mass == pytest.approx(0.34 * 0.51 / 0.49, rel=1e-12)


def test_jensen_defaults_no_kc_term_and_no_added_mass() -> None:
    (z,) = porous(zone("jensen", "d50 = 0.0159\nalpha = 500\nbeta = 2\n"))
    assert z.quadratic == pytest.approx(2 * 0.51 / (0.49**3 * 0.0159), rel=1e-12)
    assert z.added_mass == 0.0


def test_ergun() -> None:
    (z,) = porous(zone("ergun", "d50 = 0.01\nadded_mass = 0.5\n", porosity=0.4))
    assert z.linear == pytest.approx(150 * 0.36 / 0.064 * 1e-6 / 1e-4, rel=1e-12)  # 8.4375
    assert z.quadratic == pytest.approx(1.75 * 0.6 / (0.064 * 0.01), rel=1e-12)  # 1640.625
    assert (z.added_mass, z.d50) == (0.5, 0.01)
    (z,) = porous(zone("ergun", "d50 = 0.01\n", porosity=0.4))
    assert z.added_mass == 0.0


def test_olaflow_linear_term_has_the_cube_of_the_solid_fraction() -> None:
    (z,) = porous(zone("olaflow", "d50 = 0.02\na = 50\nb = 1.2\nc = 0.34\n", porosity=0.5))
    assert z.linear == pytest.approx(50 * 0.5**3 / 0.5**3 * 1e-6 / 0.02**2, rel=1e-12)  # 0.125
    assert z.quadratic == pytest.approx(1.2 * 0.5 / (0.5**3 * 0.02), rel=1e-12)  # 240
    assert z.added_mass == 0.34
    (z,) = porous(zone("olaflow", "d50 = 0.02\na = 50\nb = 1.2\n", porosity=0.5))
    assert z.added_mass == 0.0


def test_kozeny_carman_is_darcy_only() -> None:
    (z,) = porous(zone("kozeny-carman", "d50 = 0.01\n", porosity=0.4))
    k = 0.01**2 * 0.4**3 / (150 * 0.6**2)  # the permeability (m^2)
    assert z.linear == pytest.approx(1e-6 / k, rel=1e-12)
    assert (z.quadratic, z.added_mass) == (0.0, 0.0)
    (z,) = porous(zone("kozeny-carman", "d50 = 0.01\nadded_mass = 0.1\n", porosity=1.0))
    assert (z.linear, z.quadratic, z.added_mass) == (0.0, 0.0, 0.1)  # n = 1: no material


def test_darcy_forchheimer_explicit() -> None:
    (z,) = porous(zone("darcy-forchheimer",
                       "permeability = 1e-8\nforchheimer = 50\nadded_mass = 0.2\n"))
    assert z.linear == pytest.approx(1e-6 / 1e-8, rel=1e-12)
    assert (z.quadratic, z.added_mass, z.d50) == (50.0, 0.2, 0.0)
    (z,) = porous(zone("darcy-forchheimer", "permeability = 1e-8\n"))
    assert (z.quadratic, z.added_mass) == (0.0, 0.0)


def test_zones_may_hold_water_touch_each_other_and_obstacles() -> None:
    """A zone overlapping the fluid block is the point; zones sharing a side, or a side
    with an obstacle, do not overlap with positive area."""
    zs = porous(JENSEN + zone("ergun", "d50 = 0.01\n", x="[0.02, 0.1]", y="[0.0, 0.08]")
                + zone("ergun", "d50 = 0.01\n", x="[0.0, 0.02]", y="[0.08, 0.1]"))
    assert [z.closure for z in zs] == ["jensen", "ergun", "ergun"]
    assert isinstance(zs, tuple) and all(isinstance(z, PorousZone) for z in zs)


def test_a_polygon_zone_is_stored_counter_clockwise_with_its_bounding_rectangle() -> None:
    """Vertices given clockwise are stored counter-clockwise (the kernels' Green's theorem
    needs one orientation); x0 ... y1 is the polygon's bounding rectangle. A triangle
    whose bounding rectangle overlaps the obstacle's, but not the triangle itself, is
    accepted, as is a polygon sharing a side with a rectangular zone."""
    (z,) = porous(polygon_zone("[[0.04, 0.0], [0.1, 0.06], [0.16, 0.0]]"))  # clockwise
    assert z.polygon == ((0.16, 0.0), (0.1, 0.06), (0.04, 0.0))
    assert (z.x0, z.x1, z.y0, z.y1) == (0.04, 0.16, 0.0, 0.06)
    (_, z) = porous(zone("ergun", "d50 = 0.01\n", x="[0.0, 0.02]", y="[0.0, 0.02]")
                    + polygon_zone("[[0.0, 0.1], [0.04, 0.1], [0.04, 0.06]]"))
    assert z.polygon == ((0.04, 0.06), (0.04, 0.1), (0.0, 0.1))  # x + y >= 0.1: the
    # obstacle's corner (0.02, 0.08) lies on its hypotenuse
    zs = porous(JENSEN + polygon_zone("[[0.05, 0.0], [0.1, 0.0], [0.1, 0.037]]"))
    assert [len(z.polygon) for z in zs] == [0, 3]


def test_the_zone_is_frozen_and_the_case_field_defaults_to_none() -> None:
    (z,) = porous(JENSEN)
    with pytest.raises(AttributeError):
        z.porosity = 0.3  # type: ignore[misc]
    assert Case.__dataclass_fields__["porous"].default == ()
    assert list(Case.__dataclass_fields__)[-1] == "porous"  # appended: positions unchanged


def test_schema_and_closures_agree() -> None:
    """Every coefficient key of a closure is a key of [[porous]] and vice versa; every
    closure's name is a choice of `closure`."""
    keys = [k.name for k in TABLES["porous"].keys]
    assert keys[:5] == ["x", "y", "polygon", "porosity", "closure"]
    assert sorted(keys[5:]) == sorted(POROUS_COEFFICIENTS)
    closure = next(k for k in TABLES["porous"].keys if k.name == "closure")
    assert all(closure.check.ok(name) for name in POROUS_CLOSURES)
    assert "d50" in POROUS_CLOSURES["jensen"].required


# ---------------------------------------------------------------- overrides


def test_overrides_of_a_zone() -> None:
    (z,) = porous(JENSEN, ("porous[0].porosity=0.4", "porous[0].kc=1e9",
                           "porous[0].x=[0.05, 0.2]"))
    assert (z.porosity, z.x0) == (0.4, 0.05)
    assert z.quadratic == pytest.approx(2 * (1 + 7.5e-9) * 0.6 / (0.4**3 * 0.0159), rel=1e-12)
    # a whole zone added from the command line (an inline table)
    (z,) = porous("", ('porous=[{x = [0.1, 0.2], y = [0, 0.03], porosity = 0.4, '
                       'closure = "ergun", d50 = 0.01}]',))
    assert z.closure == "ergun" and z.y1 == 0.03


def test_bad_overrides_name_the_key() -> None:
    e = error(JENSEN, ("porous[0].porosity=1.5",))
    assert e.key == "porous[0].porosity" and "must be in (0, 1]" in str(e)
    e = error(JENSEN, ("porous[1].porosity=0.4",))  # there is one zone
    assert e.key == "--set" and "porous[1]: no such array element" in str(e)
    e = error(JENSEN, ("porous[0].closure=ergun",))  # jensen's keys stay
    assert e.key == "porous[0].alpha" and 'closure "ergun"' in str(e)


# ---------------------------------------------------------------- bad input

# ((the zones' text, --set overrides), the key of the message, words it must hold)
BAD = [
    (zone("jensen", "d50 = 0.0159\nalpha = 500\nbeta = 2\n", x="[0.1, 0.25]"),
     "porous[0].x", "must lie inside the tank, 0 <= x0 < x1 <= tank.width = 0.2"),
    (zone("jensen", "d50 = 0.0159\nalpha = 500\nbeta = 2\n", y="[-0.01, 0.05]"),
     "porous[0].y", "must lie inside the tank, 0 <= y0 < y1 <= tank.height = 0.1"),
    (JENSEN + zone("ergun", "d50 = 0.01\n", x="[0.05, 0.15]", y="[0.0, 0.01]"),
     "porous[1]", "overlaps porous[0] (x = [0.1, 0.2], y = [0.0, 0.037]) with positive area"),
    (zone("ergun", "d50 = 0.01\n", x="[0.01, 0.05]", y="[0.05, 0.07]"),
     "porous[0]", "overlaps obstacles[0] (x = [0.0, 0.02], y = [0.06, 0.08]) with positive "
     "area"),
    (zone("ergun", "d50 = 0.01\nalpha = 500\n"), "porous[0].alpha",
     'not a coefficient of closure "ergun", which takes d50 and optionally added_mass'),
    (zone("jensen", "d50 = 0.01\nalpha = 500\nbeta = 2\nadded_mass = 0.1\n"),
     "porous[0].added_mass", 'not a coefficient of closure "jensen", which takes alpha, '
     "beta, d50 and optionally kc, gamma_p"),
    (zone("darcy-forchheimer", "permeability = 1e-8\nd50 = 0.01\n"), "porous[0].d50",
     'not a coefficient of closure "darcy-forchheimer", which takes permeability and '
     "optionally forchheimer, added_mass"),
    (zone("jensen", "d50 = 0.0159\nbeta = 2\n"), "porous[0].alpha",
     'closure "jensen" needs alpha, beta, d50 (optionally kc, gamma_p)'),
    (zone("olaflow", "a = 50\nb = 1.2\n"), "porous[0].d50", 'closure "olaflow" needs a, b, d50'),
    (zone("darcy-forchheimer", "forchheimer = 1\n"), "porous[0].permeability",
     'closure "darcy-forchheimer" needs permeability'),
    ((JENSEN, ("porous[0].porosity=0",)), "porous[0].porosity", "must be in (0, 1]"),
    ((JENSEN, ("porous[0].closure=darcy",)), "porous[0].closure", 'one of "jensen", "ergun", '
     '"olaflow", "kozeny-carman", "darcy-forchheimer"'),
    ((JENSEN, ("porous[0].alpha=0",)), "porous[0].alpha", "must be > 0"),
    ((JENSEN, ("porous[0].beta=-1",)), "porous[0].beta", "must be >= 0"),
    ((JENSEN, ("porous[0].kc=0",)), "porous[0].kc", "must be > 0"),
    ((JENSEN, ("porous[0].x=[0.2, 0.1]",)), "porous[0].x", "low < high"),
    ((JENSEN, ("porous[0].d50=nan",)), "porous[0].d50", "must be finite"),
    ((JENSEN, ("porous[0].x=[0.1, 0.2, 0.3]",)), "porous[0].x", "not 2 numbers"),
    ((JENSEN, ("porous[0].grain=1",)), "porous[0].grain",
     "unknown key; allowed in [[porous]]: x, y"),
    ((JENSEN, ("porous[0].porosity=2.2e-313",)), "porous[0]",  # n^3 underflows to 0
     'the resistance coefficients of closure "jensen" overflow'),
    ((JENSEN, ("porous[0].d50=1.4e154",)), "porous[0]",  # d50^2 overflows
     'the resistance coefficients of closure "jensen" overflow'),
    ((VALID["darcy-forchheimer"], ("porous[0].permeability=1e-320",)), "porous[0]",
     'the resistance coefficients of closure "darcy-forchheimer" overflow'),
    # polygons
    (polygon_zone("[[0.05, 0.0], [0.15, 0.0], [0.1, 0.03]]", extra="x = [0.0, 0.1]\n"),
     "porous[0].polygon", "give either polygon or x and y (a rectangle), not both"),
    ('[[porous]]\nporosity = 0.4\nclosure = "ergun"\nd50 = 0.01\ny = [0.0, 0.01]\n',
     "porous[0]", "needs x and y (a rectangle) or polygon (its vertices)"),
    (polygon_zone("[[0.05, 0.0], [0.15, 0.0], [0.1, 0.01], [0.1, 0.04]]"),
     "porous[0].polygon", "must be convex (it turns the other way at vertex 3); split a "
     "concave zone into convex ones"),
    (polygon_zone("[[0.1, 0.09], [0.13, 0.0], [0.05, 0.06], [0.15, 0.06], [0.07, 0.0]]"),
     "porous[0].polygon", "must be convex (its sides cross: it winds 2 times round)"),
    (polygon_zone("[[0.05, 0.0], [0.1, 0.01], [0.15, 0.02]]"), "porous[0].polygon",
     "must have a positive area (its vertices lie on a line)"),
    (polygon_zone("[[0.05, 0.0], [0.25, 0.0], [0.1, 0.03]]"), "porous[0].polygon",
     "vertex 2 (0.25, 0.0) must lie inside the tank, 0 <= x <= tank.width = 0.2"),
    (JENSEN + polygon_zone("[[0.05, 0.0], [0.12, 0.0], [0.05, 0.03]]"), "porous[1]",
     "overlaps porous[0] (x = [0.1, 0.2], y = [0.0, 0.037]) with positive area"),
    (polygon_zone("[[0.0, 0.05], [0.03, 0.05], [0.0, 0.09]]"), "porous[0]",
     "overlaps obstacles[0] (x = [0.0, 0.02], y = [0.06, 0.08]) with positive area"),
    (polygon_zone("[[0.1, 0.0], [0.2, 0.0], [0.2, 0.05]]")
     + polygon_zone("[[0.12, 0.0], [0.2, 0.02], [0.2, 0.09]]"), "porous[1]",
     "overlaps porous[0] (its polygon [[0.1, 0.0], [0.2, 0.0], [0.2, 0.05]])"),
    (polygon_zone("[[0.05, 0.0], [0.15, 0.0]]"), "porous[0].polygon",
     "got 2 vertices: a polygon needs 3 to 16 [x, y] pairs"),
    (polygon_zone("[[0.05, 0.0], [0.15, nan], [0.1, 0.03]]"), "porous[0].polygon",
     "vertex 2: element 2 must be finite, got nan"),
    (polygon_zone("[0.05, 0.0, 0.15]"), "porous[0].polygon", "vertex 1: got a float"),
]
BAD += [((VALID[name], ("fluid.viscosity=0",)), "porous[0].closure",
         "the closure needs the fluid's viscosity")
        for name in POROUS_CLOSURES]  # every closure: its linear term needs nu


def _case_of(what: str | tuple[str, tuple[str, ...]]) -> tuple[str, tuple[str, ...]]:
    """(case text, overrides) of a BAD entry: its zones' text, or (zones, overrides)."""
    zones, overrides = (what, ()) if isinstance(what, str) else what
    return BASE + zones, overrides


IDS = [f"{i}-{k}" for i, (_, k, _) in enumerate(BAD)]


@pytest.mark.parametrize(("what", "key", "words"), BAD, ids=IDS)
def test_bad_input_names_the_key_and_what_is_wrong(what, key, words) -> None:
    text, overrides = _case_of(what)
    with pytest.raises(CaseError) as info:
        parse_case(text, "p.toml", overrides)
    e = info.value
    check_one_line(e)
    assert e.key == key and words in str(e), str(e)


def test_the_viscosity_message_suggests_water() -> None:
    e = error(JENSEN, ("fluid.viscosity=0",))
    assert str(e) == (
        "porous[0].closure = 'jensen': the closure needs the fluid's viscosity (nu = "
        "fluid.viscosity / fluid.density in its linear term), but fluid.viscosity = 0 (not "
        "modelled): give it, e.g. fluid.viscosity = 1.0e-3 (water, Pa s), which also models "
        "the viscous term")


@pytest.mark.parametrize(("what", "key", "words"), BAD, ids=IDS)
def test_bad_input_exits_2_from_the_case_command(tmp_path, capsys, what, key, words) -> None:
    text, overrides = _case_of(what)
    f = tmp_path / "p.toml"
    f.write_text(text)
    argv = [str(f)] + [a for o in overrides for a in ("--set", o)]
    assert case_module.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {key} = ") and words in err and "\n" not in err, err


MPIEXEC = shutil.which("mpiexec.mpich") or shutil.which("mpiexec")


def test_bad_input_exits_2_from_the_run_command(tmp_path) -> None:
    """The run's command line refuses a porous case in one line, exit code 2, writing
    nothing (one rank: every rank parses the same text, tests/run/test_cli.py)."""
    f = tmp_path / "p.toml"
    f.write_text(BASE + JENSEN)
    out = tmp_path / "run"
    res = subprocess.run([MPIEXEC, "-n", "1", sys.executable, "-m", "gimp_par", str(f), "--out",
                          str(out), "--set", "porous[0].gamma_p=-1"], capture_output=True,
                         text=True, timeout=120, cwd=ROOT,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, res.stderr
    assert lines == [lines[0]] and lines[0].startswith(
        "gimp_par: error: porous[0].gamma_p = -1: must be >= 0"), res.stderr
    assert not out.exists()


# porous key paths and values for the property test below
PATHS = [f"porous[0].{k.name}" for k in TABLES["porous"].keys] + ["porous", "porous[0]"]
SCALARS = st.one_of(st.integers(-3, 3), st.floats(allow_nan=True, allow_infinity=True),
                    st.booleans(), st.sampled_from([*POROUS_CLOSURES, "x", ""]))
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=3))


def _literal(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, list):
        return "[" + ", ".join(_literal(x) for x in v) + "]"
    return repr(v) if isinstance(v, float) else str(v) if not isinstance(v, str) else f'"{v}"'


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(PATHS), VALUES), max_size=4))
def test_mutated_zones_give_a_case_or_a_one_line_error(mutations) -> None:
    overrides = [f"{k}={_literal(v)}" for k, v in mutations]
    try:
        case = parse_case(BASE + JENSEN, "fuzz.toml", overrides)
    except CaseError as e:
        check_one_line(e)
    else:
        assert all(math.isfinite(z.linear) and math.isfinite(z.quadratic)
                   and z.linear >= 0 and z.quadratic >= 0 and z.added_mass >= 0
                   for z in case.porous)



def test_porous_zones_need_the_grid_based_sph_velocity() -> None:
    """Under sph_velocity_base = "particle" the SPH velocity v + dt (g - grad p / rho)
    would carry the particle past the implicit drag: refused with porous zones only."""
    e = error(JENSEN, ("method.sph_velocity_base=particle",))
    check_one_line(e)
    assert e.key == "method.sph_velocity_base" and "porous" in str(e)
    assert parse_case(BASE, "p.toml", ("method.sph_velocity_base=particle",)).porous == ()
