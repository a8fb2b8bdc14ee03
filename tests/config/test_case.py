"""Case files: parsing, every class of bad input, overrides, the generated schema doc.

Pure Python, no MPI; files are written only under pytest's tmp_path, so the module can
run on several ranks at once.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from gimp_par.config.case import apply_overrides, load_case, main, parse_case
from gimp_par.config.model import Block, Case
from gimp_par.config.presets import PRESETS
from gimp_par.config.pressure_solvers import GAMG
from gimp_par.config.schema_doc import schema_markdown
from gimp_par.errors import CaseError

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only

ROOT = Path(__file__).resolve().parents[2]
CASES = ROOT / "cases"

MINIMAL = """\
[tank]
width = 0.1
height = 0.08
[grid]
cell_size = 0.01
[[fluid.blocks]]
x = [0, 0.05]
y = [0, 0.04]
[time]
end = 0.5
dt = 1e-3
"""


def parse(extra: str = "", base: str = MINIMAL, **kw) -> Case:
    """MINIMAL plus `extra` (TOML appended at the end)."""
    return parse_case(base + extra, **kw)


def error(text: str, overrides: tuple[str, ...] = ()) -> CaseError:
    with pytest.raises(CaseError) as info:
        parse_case(text, "t.toml", overrides)
    return info.value


def replaced(old: str, new: str) -> str:
    assert old in MINIMAL
    return MINIMAL.replace(old, new)


def assert_names(err: CaseError, key: str, value: str) -> None:
    """The message starts with the key and contains the offending value."""
    msg = str(err)
    assert msg.startswith(f"{key} = "), msg
    assert value in msg, msg
    assert err.key == key


# ---------------------------------------------------------------------------- good cases


def test_dam_break_matches_the_paper():
    c = load_case(CASES / "dam_break.toml")
    assert c.name == "dam_break"
    assert (c.tank.width, c.tank.height) == (0.584, 0.584)
    assert (c.nx_cells, c.ny_cells) == (160, 160)
    assert c.tank.walls == c.tank.walls.__class__("free-slip", "free-slip", "free-slip", "open")
    assert c.grid.cell_size == c.particles.spacing == 0.00365
    assert c.particles.per_cell == 1
    assert c.fluid.blocks == (Block(0.0, 0.146, 0.0, 0.292),)
    assert c.n_particles == 40 * 80
    assert (c.fluid.density, c.fluid.viscosity) == (1000.0, 0.0)
    assert c.physics.gravity == (0.0, -9.8)
    m = c.method
    # the paper's 2.4 makes the particle lattice unstable (docs/method.md): 2.7
    assert (m.alpha, m.beta, m.sph_radius, m.air_density_ratio) == (0.9, 0.1, 2.7, 1e-3)
    assert c.time.dt == 5e-5 and c.time.cfl is None and c.time.fixed_dt
    assert c.time.end == 2.0
    assert (c.output.interval, c.output.timeseries_interval) == (0.05, 0.0025)
    assert [p.name for p in c.probes] == ["right_wall_bottom", "left_wall_bottom"]
    assert c.has_gravity and not c.has_viscosity
    assert c.viscous_dt_limit == math.inf
    assert c.source_text == (CASES / "dam_break.toml").read_text()
    assert c.overrides == ()


def test_dam_break_cfl_differs_only_in_the_step():
    """The same scene and method parameters; the step, and the scheme with its derived
    pressure fit radius, band, wall beta ramp and P2G ("paper" for the paper's case, the
    default "rate" for CFL)."""
    a = load_case(CASES / "dam_break.toml")
    b = load_case(CASES / "dam_break_cfl.toml")
    assert b.time.dt is None and b.time.cfl == 0.5 and b.time.dt_max == math.inf
    assert not b.time.fixed_dt
    assert (a.method.scheme, b.method.scheme) == ("paper", "rate")
    assert (a.method.pressure_fit_radius, b.method.pressure_fit_radius) == (2.7, 2.0)
    assert (a.method.pressure_band, b.method.pressure_band) == (0, 4)
    assert (a.method.wall_beta_width, b.method.wall_beta_width) == (1.5, 0.0)
    assert (a.method.affine_p2g, b.method.affine_p2g) == (False, True)
    assert dataclasses.replace(a.method, scheme="rate", pressure_fit_radius=2.0,
                               pressure_band=4, wall_beta_width=0.0,
                               affine_p2g=True) == b.method
    same = ("tank", "grid", "particles", "fluid", "physics", "output", "probes",
            "pressure")
    for field in same:
        assert getattr(a, field) == getattr(b, field), field


def test_hydrostatic():
    c = load_case(CASES / "hydrostatic.toml")
    assert (c.nx_cells, c.ny_cells) == (40, 60)
    assert c.time.cfl == 0.5 and c.time.end == 1.0
    assert c.n_particles == 1600
    (p,) = c.probes
    assert p.x == 0.1 and p.y < c.grid.cell_size


def test_defaults():
    c = parse_case(MINIMAL)
    assert c.name == "case" and c.description == ""
    assert c.tank.walls.top == "open" and c.tank.walls.left == "free-slip"
    assert c.particles.spacing == 0.01 and c.particles.per_cell == 1
    assert c.fluid.density == 1000.0 and c.fluid.blocks[0].u == 0.0
    assert c.physics.gravity == (0.0, -9.8)
    # an open tank under scheme "rate": the pressure band of 4 cells by default, no beta
    # ramp at walls, the affine P2G
    assert c.method == c.method.__class__("rate", 0.9, 0.1, 2.7, 2.0, 1e-3, 0.0,
                                          pressure_band=4, affine_p2g=True)
    closed = parse_case(MINIMAL, "<closed>", ["tank.walls.top=free-slip"])
    assert closed.method.pressure_band == 0
    paper = parse_case(MINIMAL, "<paper>", ["method.scheme=paper"])
    assert paper.method.pressure_band == 0
    assert paper.method.wall_beta_width == 1.5  # the paper raises beta near walls
    assert not paper.method.affine_p2g  # the paper's P2G spreads a constant velocity
    assert c.time.dt_max == math.inf and c.time.dt_min == 1e-9
    assert c.output.interval == 0.5 / 20
    assert c.output.timeseries_interval == 0.5 / 200
    assert c.output.particles and c.output.grid and c.output.progress_interval == 5.0
    assert c.probes == () and c.pressure.petsc_options == ()
    assert GAMG.options[0] == ("ksp_type", "cg")


def test_default_name_is_the_file_stem(tmp_path):
    f = tmp_path / "my-case.v2.toml"
    f.write_text(MINIMAL)
    assert load_case(f).name == "my-case.v2"
    bad = tmp_path / "bad name.toml"
    bad.write_text(MINIMAL)
    assert_names(pytest.raises(CaseError, load_case, bad).value, "name", "'bad name'")
    bad.write_text('name = "fine"\n' + MINIMAL)
    assert load_case(bad).name == "fine"


def test_timeseries_default_follows_interval():
    assert parse("[output]\ninterval = 0.001\n").output.timeseries_interval == 0.001
    assert parse("[output]\ninterval = 0\n").output.timeseries_interval == 0.5 / 200


def test_ints_are_floats_and_options_become_strings():
    c = parse('[pressure.petsc_options]\nksp_rtol = 1e-10\nksp_max_it = 50\n'
              'ksp_monitor = true\npc_type = "gamg"\n[physics]\ngravity = [0, -10]\n')
    assert c.pressure.petsc_options == (("ksp_rtol", "1e-10"), ("ksp_max_it", "50"),
                                        ("ksp_monitor", "true"), ("pc_type", "gamg"))
    assert c.physics.gravity == (0.0, -10.0) and isinstance(c.physics.gravity[0], float)


def test_particles_per_cell_and_lattice():
    c = parse("[particles]\nspacing = 0.0025\n")
    assert c.particles.per_cell == 4 and c.lattice_shape == (40, 32)
    assert c.n_particles == 20 * 16
    # a block edge through lattice centres: each centre belongs to neither or one block
    b = Block(0.0, 0.015, 0.0, 0.01)
    assert b.lattice_range(0.01) == (0, 1, 0, 1)


def test_several_blocks_touching_is_fine():
    c = parse("[[fluid.blocks]]\nx = [0.05, 0.1]\ny = [0, 0.02]\nvelocity = [1, -2]\n")
    assert len(c.fluid.blocks) == 2 and c.fluid.blocks[1].v == -2.0


def test_viscosity():
    c = parse("[fluid]\nviscosity = 1e-3\n")
    assert c.has_viscosity
    assert c.viscous_dt_limit == pytest.approx(0.25 * 0.01**2 * 1000 / 1e-3)


def test_dataclasses_are_frozen():
    c = load_case(CASES / "dam_break.toml")
    for obj, field in ((c, "name"), (c.tank, "width"), (c.tank.walls, "top"),
                       (c.time, "dt"), (c.method, "alpha"), (c.fluid.blocks[0], "x0"),
                       (c.probes[0], "x"), (c.pressure, "petsc_options")):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(obj, field, 1)
    hash(c)


def test_parsing_is_deterministic():
    text = (CASES / "dam_break.toml").read_text()
    assert parse_case(text, "a.toml") == parse_case(text, "a.toml")


# ---------------------------------------------------------------------------- bad input


def test_unknown_key_top_level():
    e = error("colour = 'blue'\n" + MINIMAL)
    assert_names(e, "colour", "'blue'")
    assert "allowed at top level" in str(e) and "tank" in str(e)


@pytest.mark.parametrize("extra, key", [
    ("[tank.walls]\nfront = 'open'\n", "tank.walls.front"),
    ("[method]\ngamma = 0.5\n", "method.gamma"),
    ("[output]\nevery = 0.5\n", "output.every"),
    ("[pressure]\nrtol = 0.5\n", "pressure.rtol"),
])
def test_unknown_key_nested(extra, key):
    e = error(MINIMAL + extra)
    assert_names(e, key, "0.5" if "0.5" in extra else "'open'")
    assert "unknown key; allowed in [" in str(e)


def test_unknown_key_in_block():
    e = error(MINIMAL.replace("y = [0, 0.04]", "y = [0, 0.04]\ncolour = 3"))
    assert_names(e, "fluid.blocks[0].colour", "3")
    assert "x, y, velocity" in str(e)


@pytest.mark.parametrize("old, new, key, value", [
    ("width = 0.1", 'width = "wide"', "tank.width", "'wide'"),
    ("dt = 1e-3", "dt = [1e-3]", "time.dt", "[0.001]"),
    ("x = [0, 0.05]", "x = [0, 0.05, 0.1]", "fluid.blocks[0].x", "[0, 0.05, 0.1]"),
    ("x = [0, 0.05]", "x = 0.05", "fluid.blocks[0].x", "0.05"),
    ("[tank]\nwidth = 0.1\nheight = 0.08\n", "tank = 3\n", "tank", "3"),
    ("end = 0.5", "end = inf", "time.end", "inf"),
])
def test_wrong_type(old, new, key, value):
    e = error(replaced(old, new))
    assert_names(e, key, value)
    assert "expected" in str(e)


def test_wrong_type_string_for_bool():
    e = error(MINIMAL + "[output]\nparticles = 'yes'\n")
    assert_names(e, "output.particles", "'yes'")
    assert "expected bool" in str(e)


@pytest.mark.parametrize("old, new, key", [
    ("width = 0.1", "width = true", "tank.width"),
    ("y = [0, 0.04]", "y = [false, 0.04]", "fluid.blocks[0].y"),
])
def test_bool_is_not_a_number(old, new, key):
    e = error(replaced(old, new))
    assert_names(e, key, "True" if "true" in new else "False")
    assert "got a bool" in str(e) or "element 1 is a bool" in str(e)


def test_bool_petsc_value_is_fine_but_table_is_not():
    e = error(MINIMAL + "[pressure.petsc_options]\nksp_rtol = [1]\n")
    assert_names(e, "pressure.petsc_options.ksp_rtol", "[1]")


RANGE_CASES = [
    # (section, key, bad value)
    ("fluid", "density", "0"),
    ("fluid", "viscosity", "-1"),
    ("physics", "gravity", "[0, -2000]"),
    ("method", "alpha", "1.5"),
    ("method", "beta", "-0.1"),
    ("method", "sph_radius", "1.0"),
    ("method", "sph_radius", "4.5"),
    ("method", "air_density_ratio", "0"),
    ("method", "air_density_ratio", "0.2"),
    ("method", "wall_beta_width", "6"),
    ("output", "interval", "-1"),
    ("output", "timeseries_interval", "0"),
    ("output", "progress_interval", "0"),
    ("time", "dt_max", "0"),
    ("time", "dt_min", "-0.001"),
]


@pytest.mark.parametrize("section, key, value", RANGE_CASES)
def test_out_of_range_simple(section, key, value):
    # MINIMAL ends inside [time]; other sections are appended as new tables
    table = "" if section == "time" else f"[{section}]\n"
    e = error(MINIMAL + f"{table}{key} = {value}\n")
    assert_names(e, f"{section}.{key}", value.replace("[0, -2000]", "-2000"))
    assert "must be" in str(e)


@pytest.mark.parametrize("old, new, key, value", [
    ("width = 0.1", "width = -0.1", "tank.width", "-0.1"),
    ("height = 0.08", "height = 0", "tank.height", "0"),
    ("cell_size = 0.01", "cell_size = 0", "grid.cell_size", "0"),
    ("end = 0.5", "end = 2e6", "time.end", "2000000.0"),
    ("end = 0.5", "end = 0", "time.end", "0"),
    ("dt = 1e-3", "dt = 0", "time.dt", "0"),
    ("dt = 1e-3", "dt = 1.0", "time.dt", "1.0"),  # dt > end
    ("dt = 1e-3", "cfl = 5", "time.cfl", "5"),
    ("dt = 1e-3", "cfl = 0", "time.cfl", "0"),
    ("y = [0, 0.04]", "y = [0, 0.04]\nvelocity = [1001, 0]", "fluid.blocks[0].velocity",
     "1001"),
    ("x = [0, 0.05]", "x = [0.05, 0.0]", "fluid.blocks[0].x", "[0.05, 0.0]"),
])
def test_out_of_range_in_base(old, new, key, value):
    e = error(replaced(old, new))
    assert_names(e, key, value)


def test_dt_min_above_dt_max_in_cfl_mode():
    e = error(replaced("dt = 1e-3", "cfl = 0.5\ndt_min = 1e-2\ndt_max = 1e-3"))
    assert_names(e, "time.dt_min", "0.01")
    assert "time.dt_max" in str(e)


def test_viscous_limit_with_fixed_dt():
    # limit = 0.25 * 0.01^2 * 1000 / 1 = 0.025 s
    e = error(replaced("dt = 1e-3", "dt = 0.05") + "[fluid]\nviscosity = 1.0\n")
    assert_names(e, "time.dt", "0.05")
    assert "viscous limit" in str(e) and "0.025" in str(e)
    parse_case(replaced("dt = 1e-3", "cfl = 1") + "[fluid]\nviscosity = 1.0\n")


def test_required_key_missing():
    e = error(replaced("width = 0.1\n", ""))
    assert_names(e, "tank.width", "<missing>")
    assert "required" in str(e)
    e = error(replaced("[grid]\ncell_size = 0.01\n", ""))
    assert_names(e, "grid", "<missing>")


@pytest.mark.parametrize("old, new, which", [
    ("cell_size = 0.01", "cell_size = 0.03", "tank.width"),
    ("height = 0.08", "height = 0.085", "tank.height"),
])
def test_cell_size_not_dividing_tank(old, new, which):
    e = error(replaced(old, new))
    assert_names(e, "grid.cell_size", "0.03" if "0.03" in new else "0.01")
    assert which in str(e) and "integer" in str(e)


def test_cell_count_limits():
    text = replaced("cell_size = 0.01", "cell_size = 0.04")
    e = error(text.replace("width = 0.1", "width = 0.12").replace("0.08", "0.16"))
    assert_names(e, "grid.cell_size", "0.04")
    assert "tank.width / grid.cell_size = 3 cells" in str(e) and "4 to 20000" in str(e)
    e = error(replaced("width = 0.1", "width = 200.01"))
    assert_names(e, "grid.cell_size", "0.01")
    assert "20001 cells" in str(e)


def test_cell_size_within_1e9_relative_is_accepted():
    c = parse_case(replaced("width = 0.1", "width = 0.10000000001"))
    assert c.nx_cells == 10


@pytest.mark.parametrize("spacing", ["0.003", "0.002", "0.02", "0.0075"])
def test_spacing_not_dividing_cell_size(spacing):
    e = error(MINIMAL + f"[particles]\nspacing = {spacing}\n")
    assert_names(e, "particles.spacing", spacing)
    assert "integer 1 to 4" in str(e)


@pytest.mark.parametrize("old, new, key, value", [
    ("x = [0, 0.05]", "x = [0.05, 0.11]", "fluid.blocks[0].x", "[0.05, 0.11]"),
    ("x = [0, 0.05]", "x = [-0.01, 0.05]", "fluid.blocks[0].x", "[-0.01, 0.05]"),
    ("y = [0, 0.04]", "y = [0.02, 0.09]", "fluid.blocks[0].y", "[0.02, 0.09]"),
])
def test_block_outside_tank(old, new, key, value):
    e = error(replaced(old, new))
    assert_names(e, key, value)
    assert "inside the tank" in str(e)


def test_block_at_the_wall_within_tolerance():
    c = parse_case(replaced("x = [0, 0.05]", "x = [-1e-13, 0.1000000000001]"))
    assert c.fluid.blocks[0].x0 == -1e-13


def test_blocks_overlapping():
    e = error(MINIMAL + "[[fluid.blocks]]\nx = [0.06, 0.1]\ny = [0, 0.02]\n"
              "[[fluid.blocks]]\nx = [0.04, 0.07]\ny = [0.03, 0.06]\n")
    assert_names(e, "fluid.blocks[2]", "0.04")
    assert "overlaps fluid.blocks[0]" in str(e)


def test_block_without_lattice_point():
    # centres at 0.005, 0.015, ...: [0.006, 0.014] holds none
    e = error(MINIMAL + "[[fluid.blocks]]\nx = [0.056, 0.064]\ny = [0.05, 0.07]\n")
    assert_names(e, "fluid.blocks[1]", "0.056")
    assert "no particle lattice point" in str(e)


def test_no_blocks():
    e = error(MINIMAL.replace("[[fluid.blocks]]\nx = [0, 0.05]\ny = [0, 0.04]\n", ""))
    assert_names(e, "fluid.blocks", "<missing>")
    e = error(MINIMAL.replace("[[fluid.blocks]]\nx = [0, 0.05]\ny = [0, 0.04]\n",
                              "[fluid]\nblocks = []\n"))
    assert_names(e, "fluid.blocks", "[]")


def test_both_dt_and_cfl():
    e = error(MINIMAL + "cfl = 0.5\n")
    assert_names(e, "time.cfl", "0.5")
    assert "give exactly one of time.dt and time.cfl" in str(e)


def test_neither_dt_nor_cfl():
    e = error(replaced("dt = 1e-3\n", ""))
    assert_names(e, "time.dt", "<missing>")
    assert "give exactly one of time.dt and time.cfl" in str(e)


def test_bad_wall_type():
    e = error(MINIMAL + "[tank.walls]\nleft = 'slip'\n")
    assert_names(e, "tank.walls.left", "'slip'")
    assert '"free-slip", "no-slip", "open"' in str(e)


@pytest.mark.parametrize("point", ["[0.2, 0.01]", "[0.05, -0.01]"])
def test_probe_outside_tank(point):
    e = error(MINIMAL + f"[probes]\ngauge = {point}\n")
    assert_names(e, "probes.gauge", point.split(", ")[1].rstrip("]"))
    assert "inside the tank" in str(e)


def test_probe_bad_name_and_type():
    e = error(MINIMAL + '[probes]\n"gauge 1" = [0.05, 0.01]\n')
    assert_names(e, "probes.gauge 1", "'gauge 1'")
    assert "[A-Za-z0-9_]+" in str(e)
    e = error(MINIMAL + "[probes]\ngauge = 0.05\n")
    assert_names(e, "probes.gauge", "0.05")


@pytest.mark.parametrize("name", ['"-ksp_rtol"', '"ksp.rtol"', "pressure_ksp_rtol"])
def test_bad_petsc_option_name(name):
    e = error(MINIMAL + f"[pressure.petsc_options]\n{name} = 1e-8\n")
    shown = name.strip('"')
    assert e.key == f"pressure.petsc_options.{shown}"
    assert shown in str(e)


@pytest.mark.parametrize("item", ["method.alpha", "=0.5", "method..alpha=0.5",
                                  ".alpha=1", "a b=1", "fluid.blocks[3].x=[0,1]",
                                  "tank.width.x=1"])
def test_bad_override_syntax(item):
    e = error(MINIMAL, (item,))
    assert_names(e, "--set", repr(item))


def test_override_not_a_list():
    with pytest.raises(CaseError) as info:
        parse_case(MINIMAL, overrides="method.alpha=0.5")
    assert info.value.key == "--set"


def test_toml_syntax_error():
    e = error(MINIMAL + "[method]\nalpha 0.5\n")
    assert_names(e, "t.toml", "'alpha 0.5'")
    assert "line 13" in str(e) and "column" in str(e)


def test_toml_syntax_error_from_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[tank\nwidth = 1\n")
    with pytest.raises(CaseError) as info:
        load_case(f)
    assert info.value.key == str(f) and "line 1" in str(info.value)


def test_missing_file(tmp_path):
    f = tmp_path / "nope.toml"
    with pytest.raises(CaseError) as info:
        load_case(f)
    assert_names(info.value, "case file", str(f))
    assert "cannot be read" in str(info.value)


def test_not_utf8(tmp_path):
    f = tmp_path / "latin.toml"
    f.write_bytes(b"description = '\xe9'\n")
    with pytest.raises(CaseError) as info:
        load_case(f)
    assert "UTF-8" in str(info.value)


# ---------------------------------------------------------------------------- overrides


def test_overrides_nested_and_typed():
    c = parse_case(MINIMAL, overrides=("tank.walls.top=no-slip", "method.alpha=0.5",
                                       "output.particles=false", "physics.gravity=[0, -1]",
                                       "name=other", 'description="a b"',
                                       "fluid.blocks[0].velocity=[1, 0]",
                                       "pressure.petsc_options.ksp_rtol=1e-6"))
    assert c.tank.walls.top == "no-slip" and c.method.alpha == 0.5
    assert c.output.particles is False and c.physics.gravity == (0.0, -1.0)
    assert c.name == "other" and c.description == "a b"
    assert c.fluid.blocks[0].u == 1.0
    assert c.pressure.petsc_options == (("ksp_rtol", "1e-06"),)
    assert c.overrides[0] == "tank.walls.top=no-slip"
    assert c.source_text == MINIMAL


def test_override_then_validation_error():
    e = error(MINIMAL, ("method.alpha=2",))
    assert_names(e, "method.alpha", "2")
    e = error(MINIMAL, ("method.alfa=0.5",))
    assert_names(e, "method.alfa", "0.5")


def test_override_switches_dt_and_cfl():
    c = parse_case(MINIMAL, overrides=("time.cfl=0.5",))
    assert c.time.cfl == 0.5 and c.time.dt is None
    cfl_case = (CASES / "dam_break_cfl.toml").read_text()
    c = parse_case(cfl_case, overrides=("time.dt=1e-4",))
    assert c.time.dt == 1e-4 and c.time.cfl is None
    c = parse_case(MINIMAL, overrides=("time.cfl=0.5", "time.dt=2e-3"))
    assert c.time.dt == 2e-3 and c.time.cfl is None


def test_apply_overrides_on_a_dict():
    data: dict = {"a": {"b": 1}}
    assert apply_overrides(data, ["a.c.d=x y", "a.b=2", "e=[1, 2]"]) is data
    assert data == {"a": {"b": 2, "c": {"d": "x y"}}, "e": [1, 2]}


# ---------------------------------------------------------------------------- docs


def test_schema_doc_is_up_to_date():
    committed = (ROOT / "docs" / "case_schema.md").read_text()
    assert committed == schema_markdown(), (
        "docs/case_schema.md is stale: python -m gimp_par.case --doc > docs/case_schema.md")


def test_doc_entry_point_and_validate(capsys):
    assert main(["--doc"]) == 0
    assert capsys.readouterr().out == schema_markdown()
    assert main([str(CASES / "hydrostatic.toml")]) == 0
    assert "hydrostatic: ok" in capsys.readouterr().out
    assert main([str(CASES / "hydrostatic.toml"), "--set", "method.beta=3"]) == 2
    assert "method.beta = 3" in capsys.readouterr().err


def test_doc_covers_every_key():
    doc = schema_markdown()
    for key in ("`width`", "`cell_size`", "`spacing`", "`alpha`", "`wall_beta_width`",
                "`dt_min`", "`timeseries_interval`", "[[fluid.blocks]]", "ksp_type=cg",
                "pc_type=gamg", "ksp_rtol=1e-8", "time.cfl=X"):
        assert key in doc, key


# ------------------------------------------------------------------ presets
PRESET_BASE = """\
preset = "{name}"
[tank]
width = 0.584
height = 0.584
[[fluid.blocks]]
x = [0.0, 0.146]
y = [0.0, 0.292]
[time]
end = 0.4
"""


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_fills_what_the_case_leaves_out(name):
    ps = PRESETS[name]
    c = parse_case(PRESET_BASE.format(name=name))
    assert c.preset == name
    assert c.nx_cells == 4 * ps.resolution  # a/h = resolution: 0.584 m = 4 a
    assert c.grid.cell_size == pytest.approx(0.146 / ps.resolution, rel=1e-12)
    assert c.particles.spacing == c.grid.cell_size
    assert (c.time.cfl, c.time.dt, c.time.dt_max) == (ps.cfl, None, ps.dt_max)
    assert (c.method.alpha, c.method.beta) == (ps.alpha, ps.beta)
    assert dict(c.preset_values) == {
        "grid.cell_size": c.grid.cell_size, "time.cfl": ps.cfl, "time.dt_max": ps.dt_max,
        "method.alpha": ps.alpha, "method.beta": ps.beta,
    }


def test_case_keys_and_overrides_win_over_the_preset():
    text = PRESET_BASE.format(name="fast") + "dt = 1e-4\n[grid]\ncell_size = 0.00365\n"
    c = parse_case(text, overrides=["method.beta=0.5"])
    assert c.grid.cell_size == 0.00365 and c.time.dt == 1e-4 and c.time.cfl is None
    assert c.time.dt_max == math.inf  # the schema default: the preset's step keys need no dt/cfl
    assert c.method.beta == 0.5 and c.method.alpha == PRESETS["fast"].alpha
    assert dict(c.preset_values) == {"method.alpha": PRESETS["fast"].alpha}
    # a preset chosen on the command line
    c = parse_case(PRESET_BASE.format(name="fast"), overrides=["preset=accurate"])
    assert c.preset == "accurate" and c.nx_cells == 4 * PRESETS["accurate"].resolution
    # no preset: nothing is filled in
    assert parse(extra="").preset == "" and parse(extra="").preset_values == ()


def test_preset_errors_name_the_key():
    e = error(PRESET_BASE.format(name="quick"))
    assert e.key == "preset" and '"fast"' in str(e)
    e = error(PRESET_BASE.format(name="fast").replace("height = 0.584", "height = 0.5"))
    assert e.key == "grid.cell_size" and 'set by preset = "fast"' in str(e)
    # blocks that cannot be read leave the cell size unset: a clear required-key error
    e = error(PRESET_BASE.format(name="fast").replace("x = [0.0, 0.146]", 'x = "wide"'))
    assert e.key in ("grid.cell_size", "fluid.blocks[0].x")


def test_preset_case_file():
    c = load_case(CASES / "dam_break_preset.toml")
    assert c.preset == "balanced" and (c.nx_cells, c.ny_cells) == (160, 160)
    assert c.time.cfl == PRESETS["balanced"].cfl and c.time.dt is None


@pytest.mark.parametrize(("extra", "key"), [
    ("surface_amplitude = 0.01\n", "fluid.blocks[0].surface_wavelength"),
    ("surface_amplitude = 0.05\nsurface_wavelength = 0.1\n", "fluid.blocks[0].surface_amplitude"),
    ("surface_amplitude = -0.01\n", "fluid.blocks[0].surface_amplitude"),
    ("velocity_gradient = [1.0, 0.0, 0.0, 0.0]\n", "fluid.blocks[0].velocity_gradient"),
    ("velocity_gradient = [1.0, 0.0, 0.0]\n", "fluid.blocks[0].velocity_gradient"),
    ("velocity_gradient = [0.0, 2000.0, 0.0, 0.0]\n", "fluid.blocks[0].velocity_gradient"),
])
def test_wavy_block_errors(extra, key):
    text = MINIMAL.replace("y = [0, 0.04]\n", "y = [0, 0.04]\n" + extra)
    e = error(text)
    assert e.key == key


def test_linear_velocity_field_is_seeded():
    """velocity_gradient adds `grad . (x - centre)` to the uniform velocity; the rotation
    [0, -w, w, 0] seeds what angular_velocity = w does."""
    import numpy as np
    from mpi4py import MPI

    from gimp_par.run.simulation import Simulation

    def seeded(extra):
        text = MINIMAL.replace("y = [0, 0.04]\n", "y = [0, 0.04]\nvelocity = [0.1, 0.2]\n"
                               + extra)
        sim = Simulation(parse_case(text), MPI.COMM_SELF)
        p = sim.parts
        out = p.x.copy(), p.y.copy(), p.u.copy(), p.v.copy()
        sim.destroy()
        return out

    x, y, u, v = seeded("velocity_gradient = [0.5, 2.0, -3.0, -0.5]\n")
    b = parse_case(MINIMAL).fluid.blocks[0]
    dx, dy = x - 0.5 * (b.x0 + b.x1), y - 0.5 * (b.y0 + b.y1)
    assert np.allclose(u, 0.1 + 0.5 * dx + 2.0 * dy, rtol=0, atol=1e-15)
    assert np.allclose(v, 0.2 - 3.0 * dx - 0.5 * dy, rtol=0, atol=1e-15)
    rot = seeded("velocity_gradient = [0.0, -4.0, 4.0, 0.0]\n")
    ang = seeded("angular_velocity = 4.0\n")
    assert all(np.allclose(a, b, rtol=0, atol=1e-15) for a, b in zip(rot, ang, strict=True))


def test_wavy_block_counts_particles_below_the_top():
    text = MINIMAL.replace("y = [0, 0.04]\n",
                           "y = [0, 0.04]\nsurface_amplitude = 0.01\nsurface_wavelength = 0.1\n")
    c = parse_case(text)
    b = c.fluid.blocks[0]
    assert (b.amplitude, b.wavelength, b.y_max) == (0.01, 0.1, 0.05)
    # 5 columns at x = 0.005 ... 0.045: tops 0.04 + 0.01 cos(2 pi x / 0.1)
    import numpy as np
    xs = (np.arange(5) + 0.5) * 0.01
    tops = 0.04 + 0.01 * np.cos(2 * np.pi * xs / 0.1)
    assert c.n_particles == int(sum(np.sum((np.arange(5) + 0.5) * 0.01 < t) for t in tops))


@pytest.mark.parametrize(("extra", "key", "words"), [
    ("[[obstacles]]\nx = [0.065, 0.08]\ny = [0, 0.02]\n", "obstacles[0].x", "cell faces"),
    ("[[obstacles]]\nx = [0.0, 0.02]\ny = [0, 0.02]\n", "obstacles[0]", "overlaps"),
    ("[[obstacles]]\nx = [0.06, 0.2]\ny = [0, 0.02]\n", "obstacles[0].x", "inside the tank"),
    ("[[obstacles]]\nx = [0.06, 0.08]\n", "obstacles[0].y", "required"),
])
def test_obstacle_errors(extra, key, words):
    e = error(MINIMAL + extra)
    assert e.key == key and words in str(e)


def test_obstacle_cells():
    c = parse_case(MINIMAL + "[[obstacles]]\nx = [0.06, 0.08]\ny = [0, 0.02]\n")
    o = c.obstacles[0]
    assert (o.i0, o.i1, o.j0, o.j1) == (6, 8, 0, 2)
    assert parse(extra="").obstacles == ()
