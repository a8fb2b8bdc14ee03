"""The case schema: every key's type, default, allowed values, meaning and unit.

One declarative table, `SCHEMA`, lists every TOML table and key. `validate` checks raw
TOML data against it (types, ranges, unknown keys, defaults) and returns the values by
dotted path; case.py builds the `Case` from them, schema_doc.py the reference
docs/case_schema.md. Pure and deterministic: the same data gives the same values or the
same `CaseError` on every rank.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gimp_par.config.model import MAX_POLYGON_VERTICES, POROUS_CLOSURES, SIDES, WALL_TYPES
from gimp_par.config.presets import PRESETS
from gimp_par.config.pressure_solvers import AUTO, CHOICES, DIRECT, GAMG
from gimp_par.errors import CaseError


class _Missing:
    def __repr__(self) -> str:
        return "<missing>"


MISSING = _Missing()
"""The value shown in a `CaseError` for a required key that is absent."""

REQUIRED = object()
"""Default marker of a required key."""


class _BadType(Exception):
    """A value a converter refuses, and why (`reason`: "must be finite, got nan",
    "got a string", "element 2 must be finite, got inf"...)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Kind:
    """A value type: its name in messages and the doc, and a converter (raises `_BadType`)."""

    label: str
    convert: Callable[[object], object]


def is_number(v: object) -> bool:
    """True for a TOML int or float (a bool is not a number)."""
    return isinstance(v, int | float) and not isinstance(v, bool)


def describe(v: object) -> str:
    """What a TOML value is, for messages: "a string", "a bool", "an array of 3"..."""
    if isinstance(v, list):
        return f"an array of {len(v)}"
    return {bool: "a bool", int: "an int", float: "a float", str: "a string",
            dict: "a table"}.get(type(v), type(v).__name__)


def _to_float(v: object) -> float:
    if not is_number(v):
        raise _BadType(f"got {describe(v)}")
    f = float(v)
    if not math.isfinite(f):
        raise _BadType(f"must be finite, got {f}")
    return f


def _to_int(v: object) -> int:
    if isinstance(v, float) and math.isfinite(v):
        raise _BadType(f"got a float ({v!r}): write a whole number without a point")
    if not isinstance(v, int) or isinstance(v, bool):
        raise _BadType(f"got {describe(v)}")
    return v


def _to_floats(v: object, n: int) -> tuple[float, ...]:
    if not isinstance(v, list):
        raise _BadType(f"got {describe(v)}")
    if len(v) != n:
        raise _BadType(f"got an array of {len(v)}, not {n} numbers")
    out = []
    for k, x in enumerate(v):
        try:
            out.append(_to_float(x))
        except _BadType as e:
            what = f"is {e.reason[4:]}" if e.reason.startswith("got ") else e.reason
            raise _BadType(f"element {k + 1} {what}") from None
    return tuple(out)


def _to_pair(v: object) -> tuple[float, float]:
    a, b = _to_floats(v, 2)
    return a, b


def _to_quad(v: object) -> tuple[float, float, float, float]:
    a, b, c, d = _to_floats(v, 4)
    return a, b, c, d


def _to_polygon(v: object) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, list):
        raise _BadType(f"got {describe(v)}")
    if not 3 <= len(v) <= MAX_POLYGON_VERTICES:
        raise _BadType(f"got {len(v)} vertices: a polygon needs 3 to "
                       f"{MAX_POLYGON_VERTICES} [x, y] pairs")
    out = []
    for k, xy in enumerate(v):
        try:
            out.append(_to_pair(xy))
        except _BadType as e:
            raise _BadType(f"vertex {k + 1}: {e.reason}") from None
    return tuple(out)


def _to_str(v: object) -> str:
    if not isinstance(v, str):
        raise _BadType(f"got {describe(v)}")
    return v


def _to_bool(v: object) -> bool:
    if not isinstance(v, bool):
        raise _BadType(f"got {describe(v)} (write true or false)")
    return v


def _to_option(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return v
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isfinite(v):
            return repr(v)
        raise _BadType(f"must be finite, got {v}")
    raise _BadType(f"got {describe(v)}")


FLOAT = Kind("float", _to_float)
INT = Kind("int", _to_int)
PAIR = Kind("[float, float]", _to_pair)
QUAD = Kind("[float, float, float, float]", _to_quad)
POLYGON = Kind("[[float, float], ...]", _to_polygon)
STR = Kind("string", _to_str)
BOOL = Kind("bool", _to_bool)
OPTION = Kind("string, int, float or bool", _to_option)


@dataclass(frozen=True)
class Check:
    """An allowed-values rule: `text` completes "must be ...", `ok` tests a value."""

    text: str
    ok: Callable[[object], bool]


def num(x: float) -> str:
    """`x` in short `%g` form for messages and the doc (`1e-9`, `0.5`, `1e6`)."""
    s = f"{x:g}"
    return s.replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def interval(lo: float, hi: float | None = None, lo_open: bool = False,
             hi_open: bool = False) -> Check:
    """Numbers in an interval; `hi=None` means no upper bound."""
    if hi is None:
        text = f"{'>' if lo_open else '>='} {num(lo)}"
    else:
        text = f"in {'(' if lo_open else '['}{num(lo)}, {num(hi)}{')' if hi_open else ']'}"

    def ok(v: object) -> bool:
        x = float(v)
        above = x > lo if lo_open else x >= lo
        below = hi is None or (x < hi if hi_open else x <= hi)
        return above and below

    return Check(text, ok)


POSITIVE = interval(0.0, lo_open=True)


def each_abs_le(bound: float) -> Check:
    """Every component of a pair (or quadruple) with |c| <= bound."""
    return Check(f"each |component| <= {num(bound)}",
                 lambda v: all(abs(c) <= bound for c in v))


def one_of(*choices: str) -> Check:
    """One of a fixed set of strings."""
    return Check("one of " + ", ".join(f'"{c}"' for c in choices), lambda v: v in choices)


def matches(pattern: str) -> Check:
    """A string matching a regular expression as a whole."""
    rx = re.compile(pattern)
    return Check(f"a string matching {pattern}", lambda v: rx.fullmatch(v) is not None)


INCREASING = Check("[low, high] with low < high", lambda v: v[0] < v[1])


@dataclass(frozen=True)
class Derived:
    """A default computed from values already resolved (and the source name)."""

    text: str
    compute: Callable[[dict[str, Any], str], object]


@dataclass(frozen=True)
class Key:
    """One key of the schema.

    `note` is extra "allowed" text for the rules checked across keys after the key pass.
    """

    name: str
    kind: Kind
    default: object
    doc: str
    unit: str = ""
    check: Check | None = None
    note: str = ""


@dataclass(frozen=True)
class Table:
    """A TOML table of the schema (`path` "" is the top level).

    `array`: an array of tables (`[[path]]`). `entry`: a free-form table whose keys are
    user-chosen names matching `name_pattern`, each value described by `entry`.
    """

    path: str
    doc: str
    keys: tuple[Key, ...] = ()
    required: bool = False
    array: bool = False
    entry: Key | None = None
    name_pattern: str = ""

    @property
    def parent(self) -> str:
        return self.path.rpartition(".")[0]

    @property
    def leaf(self) -> str:
        return self.path.rpartition(".")[2]

    @property
    def heading(self) -> str:
        if not self.path:
            return "Top level"
        return f"[[{self.path}]]" if self.array else f"[{self.path}]"


NAME_PATTERN = r"[A-Za-z0-9_.-]+"
IDENT_PATTERN = r"[A-Za-z0-9_]+"


def _default_name(values: dict[str, Any], source: str) -> str:
    if source.startswith("<"):
        return "case"
    return Path(source).stem


def _default_timeseries(values: dict[str, Any], source: str) -> float:
    end = float(values["time.end"])
    interval_ = float(values["output.interval"])
    return end / 200 if interval_ == 0.0 else min(interval_, end / 200)


def _default_fit_radius(values: dict[str, Any], source: str) -> float:
    if values["method.scheme"] == "paper":  # the paper's reading: the SPH radius
        return (float(values["method.sph_radius"]) * float(values["particles.spacing"])
                / float(values["grid.cell_size"]))
    return 2.0


def _default_wall_beta_width(values: dict[str, Any], source: str) -> float:
    # the paper raises beta near walls; "rate" has the SPH term meet the wall's push
    # (docs/convergence.md measures both)
    return 1.5 if values["method.scheme"] == "paper" else 0.0


def _default_affine_p2g(values: dict[str, Any], source: str) -> bool:
    # the paper's P2G is the particle's constant velocity; "rate" extends it affinely
    # (docs/method.md section 1, docs/validation.md "Taylor-Green vortex")
    return values["method.scheme"] != "paper"


# the pressure band of an open tank under scheme "rate" (docs/method.md, "Pressure band"):
# d = 4 changed the dam break's front and height by at most 0.05 points at a/h = 20, 40
# and 80 and ran 1.4-2.5 times faster (docs/study_pressure_band_results.md)
DEFAULT_PRESSURE_BAND = 4


def _default_band(values: dict[str, Any], source: str) -> int:
    if values["method.scheme"] == "paper":  # the paper solves every cell
        return 0
    is_open = (any(values[f"tank.walls.{side}"] == "open" for side in SIDES)
               or bool(values.get("outflows")))
    return DEFAULT_PRESSURE_BAND if is_open else 0


def _wall(side: str, default: str) -> Key:
    return Key(side, STR, default, f"Boundary condition of the {side} side.",
               check=one_of(*WALL_TYPES))


# the range key of inflow and outflow segments
_SEGMENT_RANGE = Key("range", PAIR, REQUIRED, "`[lo, hi]` along the side: y on the left and "
                     "right sides, x on the bottom and top.", "m", INCREASING,
                     note="inside the side, multiples of grid.cell_size")


def _closure_note(key: str) -> str:
    """Which closures of [[porous]] need or take the coefficient `key` (the doc's
    "allowed" text; case.py refuses it under any other closure)."""
    need = [f'"{c.name}"' for c in POROUS_CLOSURES.values() if key in c.required]
    take: dict[float, list[str]] = {}  # the closures that take it, by the value not given
    for c in POROUS_CLOSURES.values():
        for k, d in c.optional:
            if k == key:
                take.setdefault(d, []).append(f'"{c.name}"')
    parts = [f"required by closure{'s' if len(need) > 1 else ''} {', '.join(need)}"] \
        if need else []
    parts += [f"optional with {', '.join(names)} (not given: {num(d)})"
              for d, names in take.items()]
    return "; ".join(parts + ["refused by the other closures"])


def _coefficient(name: str, unit: str, check: Check, doc: str) -> Key:
    """A closure coefficient of [[porous]]: no schema default (case.py applies the
    closure's own, POROUS_CLOSURES, and refuses it under a closure that does not take it)."""
    return Key(name, FLOAT, None, doc, unit, check, note=_closure_note(name))


_JENSEN = "Jensen, Jacobsen & Christensen 2014, Coastal Eng. 84:56-72"
_OLAFLOW = ("olaFlow's UEqn.H, the solver of Higuera, Lara & Losada 2014, Coastal Eng. "
            "83:243-258")


SCHEMA: tuple[Table, ...] = (
    Table("", "Keys outside any table.", (
        Key("name", STR, Derived("the file stem", _default_name),
            "Run name (used for the run directory and in provenance).",
            check=matches(NAME_PATTERN)),
        Key("description", STR, "", "Free text, copied into the provenance."),
        Key("preset", STR, "", "A measured speed/accuracy preset (docs/study.md): it "
            "supplies grid.cell_size, time.cfl and time.dt_max, method.alpha and "
            "method.beta where the case leaves them out; \"\" = none.",
            check=one_of("", *PRESETS)),
    )),
    Table("tank", "The rectangular tank `[0, width] x [0, height]`; the origin is the "
          "bottom-left corner.", (
        Key("width", FLOAT, REQUIRED, "Tank width.", "m", POSITIVE),
        Key("height", FLOAT, REQUIRED, "Tank height.", "m", POSITIVE),
    ), required=True),
    Table("tank.walls", 'Boundary of each side. "free-slip": zero normal velocity; '
          '"no-slip": zero velocity; "open": open to the atmosphere, pressure 0 there.', (
        _wall("left", "free-slip"),
        _wall("right", "free-slip"),
        _wall("bottom", "free-slip"),
        _wall("top", "open"),
    )),
    Table("grid", "The background (staggered MAC) grid of square cells.", (
        Key("cell_size", FLOAT, REQUIRED, "Cell side `h`.", "m", POSITIVE,
            note="tank.width / h and tank.height / h integers (to 1e-9 relative), "
                 "4 to 20000 cells each way"),
    ), required=True),
    Table("particles", "The particle lattice: centres at `((k + 1/2) s, (m + 1/2) s)` "
          "from the tank origin; each particle's uGIMP domain is the square of side `s`.", (
        Key("spacing", FLOAT, Derived("grid.cell_size",
                                      lambda vals, _src: vals["grid.cell_size"]),
            "Particle spacing `s`.", "m", POSITIVE,
            note="grid.cell_size / s an integer 1 to 4 (to 1e-9 relative)"),
    )),
    Table("fluid", "Fluid properties.", (
        Key("density", FLOAT, 1000.0, "Density `rho`.", "kg/m^3", POSITIVE),
        Key("viscosity", FLOAT, 0.0, "Dynamic viscosity `mu`; 0 = not modelled.", "Pa s",
            interval(0.0)),
    )),
    Table("fluid.blocks", "Initial fluid rectangles, at least one. Each holds the lattice "
          "points that lie inside it (by more than 1e-9 s) and must hold at least one. "
          "Blocks must lie inside the tank (to 1e-12 * max(1 m, tank size)) and must not "
          "overlap with positive area. Messages number blocks from 0 (`fluid.blocks[0]`).", (
        Key("x", PAIR, REQUIRED, "`[x0, x1]`: the block's x range.", "m", INCREASING,
            note="inside [0, tank.width]"),
        Key("y", PAIR, REQUIRED, "`[y0, y1]`: the block's y range.", "m", INCREASING,
            note="inside [0, tank.height]"),
        Key("velocity", PAIR, (0.0, 0.0), "Initial velocity `[u, v]`.", "m/s",
            each_abs_le(1000.0)),
        Key("surface_amplitude", FLOAT, 0.0, "A wavy top: `y1 + A cos(2 pi (x - x0) / "
            "wavelength + phase)` (e.g. a standing wave); 0 = flat.", "m", interval(0.0),
            note="y0 < y1 - A, y1 + A <= tank.height"),
        Key("surface_wavelength", FLOAT, 0.0, "Wavelength of the wavy top.", "m",
            interval(0.0), note="> 0 when surface_amplitude > 0"),
        Key("surface_phase", FLOAT, 0.0, "Phase of the wavy top.", "rad",
            interval(-10.0, 10.0)),
        Key("angular_velocity", FLOAT, 0.0, "An initial rigid rotation about the block's "
            "centre `((x0 + x1)/2, (y0 + y1)/2)`, counter-clockwise, added to `velocity`: "
            "`u -= omega (y - yc)`, `v += omega (x - xc)`.", "rad/s", interval(-1000.0, 1000.0)),
        Key("velocity_gradient", QUAD, (0.0, 0.0, 0.0, 0.0), "An initial linear velocity "
            "field about the block's centre, `[du/dx, du/dy, dv/dx, dv/dy]`, added to "
            "`velocity` and the rotation: `u += du/dx (x - xc) + du/dy (y - yc)`, `v += "
            "dv/dx (x - xc) + dv/dy (y - yc)`: a shear (`[0, g, 0, 0]`), a strain (`[a, 0, "
            "0, -a]`), a rotation (`[0, -w, w, 0]`) or any mix.", "1/s", each_abs_le(1000.0),
            note="divergence-free: |du/dx + dv/dy| <= 1e-9 max |entry|"),
        Key("taylor_green_amplitude", FLOAT, 0.0, "An initial Taylor-Green vortex cell "
            "on the block's rectangle, added to the fields above: with `X = x - x0`, `Y = "
            "y - y0`, `W = x1 - x0`, `H = y1 - y0`, `u += U sin(pi X / W) cos(pi Y / H)`, "
            "`v -= U (H / W) cos(pi X / W) sin(pi Y / H)` (divergence-free, no flow "
            "through the rectangle's sides); 0 = none. A block that fills a closed "
            "free-slip tank without gravity then starts on an exact Navier-Stokes "
            "solution whose kinetic energy decays as `exp(-2 nu pi^2 (1/W^2 + 1/H^2) t)` "
            "(cases/taylor_green.toml, `python -m gimp_par.checks taylor_green`).", "m/s",
            interval(-1000.0, 1000.0)),
    ), required=True, array=True),
    Table("obstacles", "Solid rectangles inside the tank (walls for the grid and the "
          "particles: zero normal velocity, free slip); default none. Their sides must lie "
          "on cell faces (to 1e-9 relative) and they must not overlap a fluid block.", (
        Key("x", PAIR, REQUIRED, "`[x0, x1]`: the obstacle's x range.", "m", INCREASING,
            note="inside [0, tank.width], multiples of grid.cell_size"),
        Key("y", PAIR, REQUIRED, "`[y0, y1]`: the obstacle's y range.", "m", INCREASING,
            note="inside [0, tank.height], multiples of grid.cell_size"),
    ), array=True),
    Table("porous", "Zones of rigid porous material (a rubble mound, a gravel bed); default "
          "none. In a zone of porosity `n` the fluid's resistance per unit mass is `linear U "
          "+ quadratic |U| U` (m/s^2), `U = n u` the Darcy (superficial) velocity and `u` "
          "the pore velocity the particles carry, and the pore fluid's inertia is `(1 + "
          "added_mass) Du/Dt` (docs/method.md, \"Porous media\"). `closure` sets `linear` "
          "(1/s), `quadratic` (1/m) and `added_mass` from the keys it takes, with `nu = "
          "fluid.viscosity / fluid.density`. \"jensen\" (" + _JENSEN + ", as coded in "
          "porousInterIsoFoam and OpenFOAM's JensenEtAl2014): `linear = alpha (1-n)^2/n^3 "
          "nu/d50^2`, `quadratic = beta (1 + 7.5/kc) (1-n)/(n^3 d50)`, `added_mass = "
          "gamma_p (1-n)/n`. \"ergun\" (Ergun 1952, Chem. Eng. Prog. 48:89-94): `linear = "
          "150 (1-n)^2/n^3 nu/d50^2`, `quadratic = 1.75 (1-n)/(n^3 d50)`. \"olaflow\" ("
          + _OLAFLOW + "): `linear = a (1-n)^3/n^3 nu/d50^2`, `quadratic = b (1-n)/(n^3 "
          "d50)`, `added_mass = c`. \"kozeny-carman\" (Darcy's law only, with the "
          "Kozeny-Carman permeability `k = d50^2 n^3 / (150 (1-n)^2)`): `linear = nu / k` "
          "(0 at n = 1), `quadratic = 0`. \"darcy-forchheimer\" (explicit): `linear = nu / "
          "permeability`, `quadratic = forchheimer`. A coefficient key the closure does "
          "not take is an error, and every closure needs `fluid.viscosity > 0` (its linear "
          "term). Zones are rectangles (`x`, `y`) or convex polygons (`polygon`), inside "
          "the tank at any position (their sides need not lie on cell faces); they must not "
          "overlap each other or an obstacle with positive area, and may overlap fluid "
          "blocks (water inside the material). Messages number zones "
          "from 0 (`porous[0]`).", (
        Key("x", PAIR, None, "`[x0, x1]`: a rectangular zone's x range (with `y`; or give "
            "`polygon`).", "m", INCREASING, note="inside [0, tank.width], any position"),
        Key("y", PAIR, None, "`[y0, y1]`: a rectangular zone's y range (with `x`).", "m",
            INCREASING, note="inside [0, tank.height], any position"),
        Key("polygon", POLYGON, None, "The vertices `[[x, y], ...]` of a convex polygonal "
            "zone (a trapezoidal dam or mound; 3 to "
            f"{MAX_POLYGON_VERTICES} vertices in either order), instead of `x` and `y`.",
            "m", note="convex, of positive area, inside the tank"),
        Key("porosity", FLOAT, REQUIRED, "Porosity `n`: the share of the zone's volume "
            "the fluid may fill (1 = no material).", check=interval(0.0, 1.0, lo_open=True)),
        Key("closure", STR, REQUIRED, "The resistance closure (the table's text gives "
            "each one's coefficients and source).", check=one_of(*POROUS_CLOSURES)),
        _coefficient("d50", "m", POSITIVE, "Median grain diameter `d50` of the material, "
                     "the grain size of the jensen, ergun, olaflow and kozeny-carman "
                     "formulas."),
        _coefficient("alpha", "dimensionless", POSITIVE, "The linear (laminar) resistance "
                     "coefficient `alpha` of " + _JENSEN + " (`alpha` of OpenFOAM's "
                     "JensenEtAl2014 and porousInterIsoFoam), e.g. 500."),
        _coefficient("beta", "dimensionless", interval(0.0), "The quadratic (turbulent) "
                     "resistance coefficient `beta` of " + _JENSEN + " (`beta` of OpenFOAM's "
                     "JensenEtAl2014 and porousInterIsoFoam), e.g. 2."),
        _coefficient("kc", "dimensionless", POSITIVE, "The Keulegan-Carpenter number `KC = "
                     "U_max T / (n d50)` of an oscillatory flow in the quadratic term's "
                     "factor `1 + 7.5 / KC` (van Gent 1995, as in " + _JENSEN + "); inf = no "
                     "KC term (steady flow)."),
        _coefficient("gamma_p", "dimensionless", interval(0.0), "The added-mass "
                     "coefficient `gamma_p` of " + _JENSEN + ": `added_mass = gamma_p "
                     "(1-n)/n` (van Gent 1995 gives 0.34)."),
        _coefficient("a", "dimensionless", interval(0.0), "The linear resistance "
                     "coefficient `a` of " + _OLAFLOW + ": `linear = a (1-n)^3/n^3 nu/d50^2`."),
        _coefficient("b", "dimensionless", interval(0.0), "The quadratic resistance "
                     "coefficient `b` of " + _OLAFLOW + ": `quadratic = b (1-n)/(n^3 d50)`."),
        _coefficient("c", "dimensionless", interval(0.0), "The added-mass coefficient `c` "
                     "of " + _OLAFLOW + ": `added_mass = c` (its `(1 + c)/n ddt(rho U)`)."),
        _coefficient("added_mass", "dimensionless", interval(0.0), "The added-mass "
                     "coefficient `C_m` of the pore fluid's inertia `(1 + C_m) Du/Dt`, given "
                     "directly (the closures whose source has none: Ergun 1952, "
                     "Kozeny-Carman, Darcy-Forchheimer)."),
        _coefficient("permeability", "m^2", POSITIVE, "The intrinsic permeability `k` of "
                     "Darcy's law (Darcy 1856): `linear = nu / k`."),
        _coefficient("forchheimer", "1/m", interval(0.0), "Forchheimer's quadratic "
                     "coefficient (Forchheimer 1901), given directly: `quadratic = "
                     "forchheimer`."),
    ), array=True),
    Table("inflows", "Inflow segments of the tank's sides; default none. Fluid enters "
          "through the segment at the given speed, normal to the side: the segment's faces "
          "prescribe that velocity (walls for the pressure solve) and particles enter in "
          "layers one spacing apart, with the inflow speed and the fluid's density. The "
          "segment must lie on cell faces, next to fluid cells (not an obstacle's); segments "
          "on one side must not overlap; the tank needs an open side or an outflow for the "
          "fluid to leave or rise into.", (
        Key("side", STR, REQUIRED, "The side the fluid enters through.",
            check=one_of(*SIDES)),
        _SEGMENT_RANGE,
        Key("speed", FLOAT, REQUIRED, "Inflow speed into the tank, normal to the side.",
            "m/s", interval(0.0, 1000.0, lo_open=True)),
        Key("start", FLOAT, 0.0, "Time the inflow starts.", "s", interval(0.0)),
        Key("stop", FLOAT, math.inf, "Time the inflow stops (inf = never); the segment is "
            "a wall outside [start, stop).", "s", interval(0.0)),
    ), array=True),
    Table("outflows", "Outflow segments of wall sides; default none. The segment is open "
          "(pressure 0 at the boundary, as an open side) and particles whose centre "
          "crosses it leave the run. It must lie on cell faces of a wall side and must not "
          "overlap another segment.", (
        Key("side", STR, REQUIRED, "The side the fluid leaves through.",
            check=one_of(*SIDES)),
        _SEGMENT_RANGE,
    ), array=True),
    Table("physics", "Body force.", (
        Key("gravity", PAIR, (0.0, -9.8), "Gravity `[gx, gy]`.", "m/s^2",
            each_abs_le(1000.0)),
    )),
    Table("method", "Parameters of the numerical method (METHOD.md sections 3-5).", (
        Key("scheme", STR, "rate", "How the FLIP/PIC blend of eq. 4 acts in time: "
            "\"rate\" = at a fixed rate per unit time, so the answer does not depend on dt: "
            "each step keeps the FLIP fraction `alpha^(dt / t_c)`, `t_c = h / (U + "
            "sqrt(|g| h))` the step at CFL 1 (U the fastest particle); \"paper\" = once "
            "per step, `alpha` at any dt, as in the paper (more steps damp more: "
            "docs/convergence.md). The walls follow the same rule: under \"rate\" a wall "
            "face removes the particles' wall-relative velocity at the rate "
            "`min(1, dt / t_c)` per step, \"paper\" all of it at every step. The pressure "
            "fit radius, wall_beta_width, pressure_band and affine_p2g defaults differ too.",
            check=one_of("rate", "paper")),
        Key("alpha", FLOAT, 0.9, "FLIP fraction: `v_MPM = alpha v_FLIP + (1 - alpha) v_PIC`, "
            "per step at CFL 1 (scheme \"rate\") or per step (scheme \"paper\").",
            check=interval(0.0, 1.0)),
        Key("beta", FLOAT, 0.1, "MPM weight: `v = beta v_MPM + (1 - beta) v_SPH`.",
            check=interval(0.0, 1.0)),
        Key("sph_radius", FLOAT, 2.7, "SPH (quintic spline) influence radius. The paper's "
            "2.4 makes the square particle lattice linearly unstable under eq. 7 (still "
            "water drifts); 2.55-2.8 is stable (docs/method.md, section SPH radius).",
            "particle spacings", interval(1.5, 4.0)),
        Key("pressure_fit_radius", FLOAT, Derived(
            "2 (scheme \"rate\"); sph_radius x spacing / cell_size (scheme \"paper\")",
            _default_fit_radius),
            "Radius of the weighted least-squares fit of the cell pressures that gives each "
            "particle its pressure (docs/method.md section 6). From 1.5 cells every particle "
            "sees enough cell centres for a linear fit at any number of particles per cell; "
            "below it (the paper's reading at 4 x 4 particles per cell: 0.675) some particles "
            "get a mean or 0, and the run warns.", "cells", interval(0.5, 6.0)),
        Key("air_density_ratio", FLOAT, 1e-3, "`rho_min / rho`: the density floor of faces "
            "that receive no particle mass (the light phase).",
            check=interval(0.0, 0.1, lo_open=True)),
        Key("wall_beta_width", FLOAT, Derived(
            "0 (scheme \"rate\"); 1.5 (scheme \"paper\")", _default_wall_beta_width),
            "Width of the band near prescribed-velocity walls over which `beta` ramps up "
            "to 1 (the paper raises beta near walls). Under scheme \"rate\" the SPH term "
            "meets the wall's push in eq. 8 instead (docs/method.md section 6), and the "
            "ramp would leave the wall-normal velocity of the particles there without a "
            "damper once the wall no longer takes it away at every step.",
            "cells", interval(0.0, 5.0)),
        Key("affine_p2g", BOOL, Derived(
            "true (scheme \"rate\"); false (scheme \"paper\")", _default_affine_p2g),
            "P2G of each particle's velocity extended to the grid point by its velocity "
            "gradient, `u_p + C_p (x_I - x_p)`, C_p the least-squares gradient of the "
            "projected grid velocity over the points G2P reads (the affine P2G of APIC; "
            "FLIP's increments are kept). A linear field then reaches the grid exactly "
            "however the particles lie; with the paper's constant P2G, the disorder of the "
            "particles reads as grid-scale noise that the viscous term damps "
            "(docs/method.md section 1)."),
        Key("sph_velocity_base", STR, "grid", "What the SPH velocity of eq. 8 starts "
            "from: \"grid\" = v_MPM + S(v* - v^{n+1}) - dt <grad p>/rho, the grid's "
            "velocity before its pressure push (eq. 8 then blends two pressure gradients); "
            "\"particle\" = v_p^n + dt (g - <grad p>/rho) (METHOD.md's proposal). The paper "
            "gives no formula; docs/validation.md measures both.",
            check=one_of("particle", "grid")),
        Key("pressure_band", INT, Derived(
            "4 in an open tank (an open side or an outflow) under scheme \"rate\"; 0 in a "
            "closed tank and under scheme \"paper\"", _default_band),
            "Cells the pressure solve treats as unknowns: 0 = "
            "every cell (the paper); d >= 2 = only the cells within d cells of particle "
            "mass, the others held at the light phase's hydrostatic pressure with the "
            "light phase at rest there (not in the paper: docs/method.md, section "
            "Pressure band, measures the trade: d = 4 moves the dam break's front and height "
            "by at most 0.05 points and runs 1.4-2.5 times faster). Needs an open side or an "
            "outflow.",
            "cells", Check("0 or an integer in [2, 64]", lambda v: v == 0 or 2 <= v <= 64),
            note="each rank needs d + 1 cells per direction"),
    )),
    Table("time", "Duration and time step: give exactly one of `dt` (fixed step) and `cfl` "
          "(adaptive step).", (
        Key("end", FLOAT, REQUIRED, "Simulated end time.", "s",
            interval(0.0, 1e6, lo_open=True)),
        Key("dt", FLOAT, None, "Fixed time step.", "s", POSITIVE,
            note="<= time.end; with viscosity, <= 0.25 h^2 rho / mu (explicit viscous "
                 "limit); exactly one of dt and cfl"),
        Key("cfl", FLOAT, None, "CFL number of the adaptive step.",
            check=interval(0.0, 4.0, lo_open=True), note="exactly one of dt and cfl"),
        Key("dt_max", FLOAT, math.inf, "Largest step in CFL mode; inf = no cap (the CFL "
            "and stability limits of docs/method.md section 7 keep the step safe).", "s",
            POSITIVE),
        Key("dt_min", FLOAT, 1e-9, "Smallest step in CFL mode: the run fails if the step "
            "would fall below it.", "s", POSITIVE, note="<= time.dt_max in CFL mode"),
    ), required=True),
    Table("output", "What is written and how often.", (
        Key("interval", FLOAT, Derived("time.end / 20",
                                       lambda vals, _src: vals["time.end"] / 20),
            "Simulated time between snapshots; 0 = no snapshots.", "s", interval(0.0)),
        Key("timeseries_interval", FLOAT,
            Derived("min(interval, time.end / 200); time.end / 200 if interval = 0",
                    _default_timeseries),
            "Simulated time between time-series rows.", "s", POSITIVE),
        Key("particles", BOOL, True, "Write particle snapshots."),
        Key("grid", BOOL, True, "Write grid snapshots."),
        Key("progress_interval", FLOAT, 5.0, "Wall-clock time between progress lines "
            "(rank 0).", "s", POSITIVE),
        Key("checkpoint_interval", FLOAT, 0.0, "Simulated time between checkpoints "
            "(`checkpoints/ckpt_<step>.h5`, for `--restart`); 0 = none. A checkpoint is "
            "also written at a clean stop on SIGTERM or SIGINT.", "s", interval(0.0)),
        Key("checkpoint_wall_interval", FLOAT, 0.0, "Wall-clock time between "
            "checkpoints; 0 = none.", "s", interval(0.0)),
        Key("checkpoints_kept", INT, 2, "How many of the newest checkpoints are kept.",
            check=interval(1, 1000)),
    )),
    Table("probes", "Named sample points, in file order; default none.",
          entry=Key("<name>", PAIR, REQUIRED, "Probe position `[x, y]`.", "m",
                    note="inside the tank (to 1e-12 * max(1 m, tank size))"),
          name_pattern=IDENT_PATTERN),
    Table("parallel", "How the tank's cells are split over the MPI ranks.", (
        Key("load_balance", STR, "particles", "\"particles\": the particles and node "
            "fields use column and row ranges chosen by a cost model, `max(cells) + "
            "particle_cost x max(particles)` over the ranks (with a pressure band, only "
            "the cells within the band's width of a particle count), recomputed every "
            "50 steps from the particle positions (deterministic), while the pressure solve keeps "
            "PETSc's even split (docs/design.md, Load balance); \"cells\": PETSc's even "
            "split for everything, fixed.", check=one_of("particles", "cells")),
        Key("particle_cost", FLOAT, 1.0, "Cost of one particle's step relative to one "
            "cell of the particles' split, in the cost model of `load_balance`.",
            check=interval(0.0, 1000.0)),
    )),
    Table("pressure", "The pressure solve (KSP with options prefix `pressure_`).", (
        Key("solver", STR, AUTO, "The KSP's default options: \"auto\" = the run picks "
            "\"direct\" where it is measured faster (an open tank, at most AUTO_DIRECT_MAX_"
            "UNKNOWNS = 10^4 unknowns at the start (every cell, or the band's), at most "
            "AUTO_DIRECT_MAX_RANKS = 4 ranks, a factor that fits, and no preconditioner "
            "option in `petsc_options`), else \"gamg\", and prints what it picked and why "
            "(gimp_par/method/pressure.py, docs/performance.md); \"gamg\" = CG + GAMG ("
            + ", ".join(f"{k}={v}" for k, v in GAMG.options) + "), for any size; "
            "\"direct\" = a sparse Cholesky factorisation of the whole system on every "
            "rank (assembled there from one all-gather of the ranks' rows), applied once, "
            "its residual checked (" + ", ".join(
                f"{k}={v}" for k, v in DIRECT.options) + "; the rows are put in the order of nd "
            "or qmd, whichever fills the factor less, unless the options name an ordering "
            "(pc_factor_mat_ordering_type)), faster below "
            "about 10^4 "
            "unknowns (a small tank, or the pressure band of the paper's case), slower "
            "above (its set-up grows like n^1.5; docs/performance.md); needs an open side "
            "or an outflow, and stops (exit 2 before the run without a band, at a band "
            "build with one) where its replicated factor would need more than half of the "
            "memory each rank has (gimp_par/memory.py). `petsc_options` override either.",
            check=one_of(*CHOICES)),
    )),
    Table("pressure.petsc_options",
          "PETSc options for the pressure KSP, e.g. `ksp_rtol = 1e-10`: names without "
          "the leading dash and without the `pressure_` prefix; values become strings "
          "(booleans \"true\"/\"false\"). Default none; they go on top of the option set of "
          "`pressure.solver` (gimp_par/config/pressure_solvers.py). The solver sets them "
          "under the "
          "prefix, so command-line options such as `-pressure_ksp_monitor` also apply.",
          entry=Key("<name>", OPTION, REQUIRED, "PETSc option value.",
                    note="the name must not start with pressure_"),
          name_pattern=IDENT_PATTERN),
)

TABLES = {t.path: t for t in SCHEMA}
"""The tables of SCHEMA by path."""


def _children(table: Table) -> list[str]:
    """Names allowed directly inside a (non-free) table: its keys and its sub-tables."""
    return [k.name for k in table.keys] + [t.leaf for t in SCHEMA
                                           if t.path and t.parent == table.path]


def _full(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _convert(key: str, kind: Kind, value: object) -> object:
    try:
        return kind.convert(value)
    except _BadType as e:
        raise CaseError(key, value, f"expected {kind.label}: {e.reason}") from None


def _resolve(key: Key, raw: dict, prefix: str, values: dict[str, Any],
             source: str) -> object:
    full = _full(prefix, key.name)
    if key.name in raw:
        shown = raw[key.name]
        v = _convert(full, key.kind, shown)
        how = ""
    elif key.default is REQUIRED:
        allowed = f"required ({key.kind.label}"
        allowed += f", {key.check.text})" if key.check else ")"
        raise CaseError(full, MISSING, allowed)
    elif isinstance(key.default, Derived):
        v = shown = key.default.compute(values, source)
        how = f" (the default, from {key.default.text})"
    else:
        return key.default
    if v is not None and key.check is not None and not key.check.ok(v):
        raise CaseError(full, shown, f"must be {key.check.text}{how}")
    return v


def _check_known(raw: dict, allowed: list[str], prefix: str, where: str) -> None:
    for name, v in raw.items():
        if name not in allowed:
            raise CaseError(_full(prefix, name), v,
                            f"unknown key; allowed {where}: {', '.join(allowed)}")


def lookup(data: dict, path: str) -> object:
    """The value at dotted `path` in raw TOML `data` (`""` = data), or MISSING."""
    node: object = data
    for part in path.split(".") if path else ():
        if not isinstance(node, dict) or part not in node:
            return MISSING
        node = node[part]
    return node


def validate(data: dict, source: str) -> dict[str, Any]:
    """The key pass: types, ranges, unknown keys, defaults. Returns values by dotted path."""
    values: dict[str, Any] = {}
    for table in SCHEMA:
        raw = lookup(data, table.path)
        where = f"in {table.heading}" if table.path else "at top level"
        if table.array:
            if (raw is MISSING or raw == []) and not table.required:
                values[table.path] = []
                continue
            if raw is MISSING or raw == []:
                raise CaseError(table.path, MISSING if raw is MISSING else raw,
                                f"at least one {table.heading} table is required")
            if not isinstance(raw, list) or not all(isinstance(e, dict) for e in raw):
                raise CaseError(table.path, raw, f"expected an array of tables "
                                f"({table.heading}), got {describe(raw)}")
            items = []
            for i, elem in enumerate(raw):
                prefix = f"{table.path}[{i}]"
                _check_known(elem, _children(table), prefix, where)
                vals: dict[str, Any] = {}
                for key in table.keys:
                    vals[key.name] = _resolve(key, elem, prefix, values, source)
                items.append(vals)
            values[table.path] = items
            continue
        if raw is MISSING:
            if table.required:
                raise CaseError(table.path, MISSING, f"the table {table.heading} is required")
            raw = {}
        if not isinstance(raw, dict):
            raise CaseError(table.path, raw, f"expected a table, got {describe(raw)}")
        if table.entry is not None:
            entries = []
            rx = re.compile(table.name_pattern)
            for name, v in raw.items():
                full = _full(table.path, name)
                if rx.fullmatch(name) is None:
                    raise CaseError(full, name, f"a name {where} must match "
                                    f"{table.name_pattern}")
                entries.append((name, _convert(full, table.entry.kind, v)))
            values[table.path] = entries
            continue
        _check_known(raw, _children(table), table.path, where)
        for key in table.keys:
            values[_full(table.path, key.name)] = _resolve(key, raw, table.path, values, source)
    return values

