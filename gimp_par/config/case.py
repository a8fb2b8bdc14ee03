"""Case files: TOML text -> validated, frozen dataclasses.

One declarative table, `SCHEMA`, lists every key (section, name, type, default, allowed
range, meaning, unit). It drives both the validation in `parse_case` and the generated
reference `docs/case_schema.md` (`python -m gimp_par.case --doc > docs/case_schema.md`).

Everything is checked here, before anything is allocated. Parsing is pure and
deterministic: every MPI rank parses the same text and gets the same `Case` or the same
`CaseError` (key, offending value, what is allowed). This module does not import MPI.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gimp_par.config.pressure_solvers import AUTO, CHOICES, DIRECT, GAMG, SOLVERS
from gimp_par.errors import EXIT_BAD_INPUT, CaseError

# --------------------------------------------------------------------------------------
# Presets: measured speed/accuracy trade-offs (docs/study.md)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Preset:
    """Settings a preset supplies for keys the case leaves out (docs/study.md).

    `resolution`: cells across the thinnest initial fluid block (its smaller side; `a/h`
    for the dam break), giving grid.cell_size (one particle per cell unless
    particles.spacing is set); `cfl`, `dt_max` (s): the adaptive step, used only when the
    case gives neither time.dt nor time.cfl; `alpha`, `beta`: the blends of eqs. 4 and 8.
    """

    resolution: int
    cfl: float
    dt_max: float
    alpha: float
    beta: float
    summary: str


# Chosen by the dam-break study (docs/study.md, the per-step scheme); measured again on the
# default scheme "rate" (docs/convergence.md, docs/study.md "Presets"): 0.4 s of the Martin
# & Moyce dam break on 1 rank with a pressure band of 4; errors against Martin & Moyce
# (front with the +0.175 gate-lag shift; residual height for tau <= 2 and tau <= 3) and
# against the a/h = 160 run (front / height).
PRESETS: dict[str, Preset] = {
    "fast": Preset(20, 1.0, 0.05, 0.9, 0.1, "2.3 s wall; front 2.8%, height 1.6% / 5.7%; "
                   "vs a/h 160: 2.0% / 4.8%"),
    "balanced": Preset(40, 1.0, 0.05, 0.9, 0.1, "8.4 s wall; front 4.0%, height 1.3% / 3.4%; "
                       "vs a/h 160: 0.9% / 2.2%"),
    "accurate": Preset(80, 0.5, 0.05, 0.9, 0.1, "119 s wall; front 4.6%, height 1.4% / 2.4%; "
                       "vs a/h 160: 0.3% / 0.8%"),
}


# --------------------------------------------------------------------------------------
# The case: frozen dataclasses
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Walls:
    """Boundary type of each tank side: "free-slip", "no-slip" or "open"."""

    left: str
    right: str
    bottom: str
    top: str


@dataclass(frozen=True, slots=True)
class Tank:
    """The rectangular tank `[0, width] x [0, height]` (m)."""

    width: float
    height: float
    walls: Walls


@dataclass(frozen=True, slots=True)
class GridSpec:
    """The background grid: square cells of side `cell_size` (m)."""

    cell_size: float


@dataclass(frozen=True, slots=True)
class ParticleSpec:
    """Particle lattice spacing (m) and `per_cell` = cell_size / spacing (1..4, each way)."""

    spacing: float
    per_cell: int


@dataclass(frozen=True, slots=True)
class Block:
    """A rectangle of fluid `[x0, x1] x [y0, y1]` (m) with initial velocity `(u, v)` (m/s)."""

    x0: float
    x1: float
    y0: float
    y1: float
    u: float = 0.0
    v: float = 0.0
    amplitude: float = 0.0  # m: the top is y1 + amplitude cos(2 pi (x - x0) / wavelength + phase)
    wavelength: float = 0.0  # m (used when amplitude > 0)
    phase: float = 0.0  # rad
    omega: float = 0.0  # rad/s: rigid rotation about the block's centre, added to (u, v)
    # 1/s: (du/dx, du/dy, dv/dx, dv/dy) of a linear field about the centre, added to (u, v)
    gradient: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    # m/s: a Taylor-Green cell on the block's rectangle, added to (u, v) (0 = none)
    taylor_green: float = 0.0

    @property
    def y_max(self) -> float:
        """Highest point of the block (m)."""
        return self.y1 + self.amplitude

    def lattice_range(self, spacing: float) -> tuple[int, int, int, int]:
        """`(k0, k1, m0, m1)`: the lattice centres `((k + 1/2) s, (m + 1/2) s)` in the block.

        `k0 <= k < k1`, `m0 <= m < m1`; a centre counts if it lies inside the block by
        more than `1e-9 s` (the rule of `particles.seed_blocks`). Empty if k1 <= k0 or m1 <= m0.
        """
        s = spacing
        tol = 1e-9 * s
        k0 = math.ceil((self.x0 + tol) / s - 0.5)
        k1 = math.floor((self.x1 - tol) / s - 0.5) + 1
        m0 = math.ceil((self.y0 + tol) / s - 0.5)
        m1 = math.floor((self.y_max - tol) / s - 0.5) + 1
        return k0, k1, m0, m1

    def inside(self, xs: Any, ys: Any, spacing: float) -> Any:
        """Which lattice centres of the bounding box lie below the (wavy) top (numpy)."""
        import numpy as np

        if self.amplitude == 0.0:
            return np.ones(np.broadcast(xs, ys).shape, dtype=bool)
        top = self.y1 + self.amplitude * np.cos(
            2.0 * math.pi * (np.asarray(xs) - self.x0) / self.wavelength + self.phase)
        return np.asarray(ys) < top - 1e-9 * spacing

    def n_particles(self, spacing: float) -> int:
        """Number of lattice points (particles) in the block."""
        import numpy as np

        k0, k1, m0, m1 = self.lattice_range(spacing)
        if self.amplitude == 0.0 or k1 <= k0 or m1 <= m0:
            return max(0, k1 - k0) * max(0, m1 - m0)
        xs = (np.arange(k0, k1) + 0.5) * spacing
        ys = (np.arange(m0, m1) + 0.5) * spacing
        return int(self.inside(xs[None, :], ys[:, None], spacing).sum())


@dataclass(frozen=True, slots=True)
class Port:
    """An inflow or outflow segment of a tank side: faces [k0, k1) along the side.

    `lo, hi` (m) run along the side (y on left/right, x on bottom/top); an inflow
    prescribes the inward normal speed `speed` (m/s) between `start` and `stop` (s).
    """

    kind: str  # "inflow" or "outflow"
    side: str
    lo: float
    hi: float
    k0: int
    k1: int
    speed: float = 0.0
    start: float = 0.0
    stop: float = math.inf


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A solid rectangle `[x0, x1] x [y0, y1]` (m) on cell faces: cells [i0, i1) x [j0, j1)."""

    x0: float
    x1: float
    y0: float
    y1: float
    i0: int
    i1: int
    j0: int
    j1: int


@dataclass(frozen=True, slots=True)
class Fluid:
    """Fluid properties: density (kg/m^3), dynamic viscosity (Pa s), initial blocks."""

    density: float
    viscosity: float
    blocks: tuple[Block, ...]


@dataclass(frozen=True, slots=True)
class Physics:
    """Body force: gravity `(gx, gy)` (m/s^2)."""

    gravity: tuple[float, float]


@dataclass(frozen=True, slots=True)
class Method:
    """Numerical parameters of METHOD.md (FLIP/PIC, MPM/SPH blend, SPH radius, air floor).

    `scheme`: "rate" (the default: the FLIP/PIC blend acts at a rate per unit time, so
    the answer does not depend on dt) or "paper" (alpha once per step, as the paper);
    `pressure_fit_radius`: the least-squares particle pressure's radius (cells).
    """

    scheme: str
    alpha: float
    beta: float
    sph_radius: float
    pressure_fit_radius: float
    air_density_ratio: float
    wall_beta_width: float
    sph_velocity_base: str = "grid"
    pressure_band: int = 0


@dataclass(frozen=True, slots=True)
class TimeSpec:
    """End time and step control (s): exactly one of `dt` (fixed) and `cfl` is not None."""

    end: float
    dt: float | None
    cfl: float | None
    dt_max: float
    dt_min: float

    @property
    def fixed_dt(self) -> bool:
        """True for a fixed step `dt`, False for CFL control."""
        return self.dt is not None


@dataclass(frozen=True, slots=True)
class OutputSpec:
    """Output schedule: snapshot and time-series intervals (simulated s), progress (wall s)."""

    interval: float
    timeseries_interval: float
    particles: bool
    grid: bool
    progress_interval: float
    checkpoint_interval: float = 0.0
    checkpoint_wall_interval: float = 0.0
    checkpoints_kept: int = 2


@dataclass(frozen=True, slots=True)
class Probe:
    """A named point (m) where the pressure (and whatever output records) is sampled."""

    name: str
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class PressureSpec:
    """The pressure KSP: its default option set (`solver`, a key of
    pressure_solvers.SOLVERS) and the case's PETSc options `(name, value)` on top, without
    dash and prefix."""

    petsc_options: tuple[tuple[str, str], ...]
    solver: str = AUTO  # a key of pressure_solvers.SOLVERS once the run has chosen


@dataclass(frozen=True, slots=True)
class ParallelSpec:
    """How the tank is split over the ranks (gimp_par/domain/balance.py)."""

    load_balance: str = "particles"
    particle_cost: float = 1.0


@dataclass(frozen=True, slots=True)
class Case:
    """A validated case. `source_text` is the file's text before overrides."""

    name: str
    description: str
    tank: Tank
    grid: GridSpec
    particles: ParticleSpec
    fluid: Fluid
    physics: Physics
    method: Method
    time: TimeSpec
    output: OutputSpec
    probes: tuple[Probe, ...]
    obstacles: tuple[Obstacle, ...]
    pressure: PressureSpec
    source: str
    source_text: str
    overrides: tuple[str, ...]
    preset: str = ""
    preset_values: tuple[tuple[str, Any], ...] = ()  # (dotted key, value) the preset set
    parallel: ParallelSpec = ParallelSpec()
    ports: tuple[Port, ...] = ()  # inflow and outflow segments, inflows first

    @property
    def nx_cells(self) -> int:
        """Cells in x: tank.width / grid.cell_size."""
        return round(self.tank.width / self.grid.cell_size)

    @property
    def ny_cells(self) -> int:
        """Cells in y: tank.height / grid.cell_size."""
        return round(self.tank.height / self.grid.cell_size)

    @property
    def lattice_shape(self) -> tuple[int, int]:
        """Particle lattice points in x and y over the whole tank."""
        k = self.particles.per_cell
        return self.nx_cells * k, self.ny_cells * k

    @property
    def n_particles(self) -> int:
        """Total number of particles seeded in the fluid blocks."""
        return sum(b.n_particles(self.particles.spacing) for b in self.fluid.blocks)

    @property
    def has_viscosity(self) -> bool:
        """True if the viscous term is modelled (viscosity > 0)."""
        return self.fluid.viscosity > 0.0

    @property
    def has_gravity(self) -> bool:
        """True if any gravity component is non-zero."""
        return any(g != 0.0 for g in self.physics.gravity)

    @property
    def viscous_dt_limit(self) -> float:
        """Explicit viscous step limit `0.25 h^2 rho / mu` (s); inf without viscosity."""
        if not self.has_viscosity:
            return math.inf
        return _viscous_limit(self.grid.cell_size, self.fluid.density, self.fluid.viscosity)


# --------------------------------------------------------------------------------------
# Schema machinery
# --------------------------------------------------------------------------------------


class _Missing:
    def __repr__(self) -> str:
        return "<missing>"


MISSING = _Missing()
"""The value shown in a `CaseError` for a required key that is absent."""

REQUIRED = object()
"""Default marker of a required key."""


class _BadType(Exception):
    pass


@dataclass(frozen=True)
class Kind:
    """A value type: its name in messages and the doc, and a converter (raises `_BadType`)."""

    label: str
    convert: Callable[[object], object]


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _to_float(v: object) -> float:
    if not _is_number(v):
        raise _BadType
    f = float(v)
    if not math.isfinite(f):
        raise _BadType
    return f


def _to_int(v: object) -> int:
    if not isinstance(v, int) or isinstance(v, bool):
        raise _BadType
    return v


def _to_pair(v: object) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise _BadType
    return _to_float(v[0]), _to_float(v[1])


def _to_quad(v: object) -> tuple[float, float, float, float]:
    if not isinstance(v, list) or len(v) != 4:
        raise _BadType
    return _to_float(v[0]), _to_float(v[1]), _to_float(v[2]), _to_float(v[3])


def _to_str(v: object) -> str:
    if not isinstance(v, str):
        raise _BadType
    return v


def _to_bool(v: object) -> bool:
    if not isinstance(v, bool):
        raise _BadType
    return v


def _to_option(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return v
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float) and math.isfinite(v):
        return repr(v)
    raise _BadType


FLOAT = Kind("float", _to_float)
INT = Kind("int", _to_int)
PAIR = Kind("[float, float]", _to_pair)
QUAD = Kind("[float, float, float, float]", _to_quad)
STR = Kind("string", _to_str)
BOOL = Kind("bool", _to_bool)
OPTION = Kind("string, int, float or bool", _to_option)


@dataclass(frozen=True)
class Check:
    """An allowed-values rule: `text` completes "must be ...", `ok` tests a value."""

    text: str
    ok: Callable[[object], bool]


def _num(x: float) -> str:
    s = f"{x:g}"
    return s.replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def interval(lo: float, hi: float | None = None, lo_open: bool = False,
             hi_open: bool = False) -> Check:
    """Numbers in an interval; `hi=None` means no upper bound."""
    if hi is None:
        text = f"{'>' if lo_open else '>='} {_num(lo)}"
    else:
        text = f"in {'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"

    def ok(v: object) -> bool:
        x = float(v)
        above = x > lo if lo_open else x >= lo
        below = hi is None or (x < hi if hi_open else x <= hi)
        return above and below

    return Check(text, ok)


POSITIVE = interval(0.0, lo_open=True)


def each_abs_le(bound: float) -> Check:
    """Every component of a pair (or quadruple) with |c| <= bound."""
    return Check(f"each |component| <= {_num(bound)}",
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


WALL_TYPES = ("free-slip", "no-slip", "open")
# the tank's sides, in the order of the boundary-face arrays (gimp_par/domain/boundary.py)
SIDES = ("left", "right", "bottom", "top")
NAME_PATTERN = r"[A-Za-z0-9_.-]+"
IDENT_PATTERN = r"[A-Za-z0-9_]+"
PETSC_PREFIX = "pressure_"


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
            "docs/convergence.md). The pressure fit radius defaults differ too.",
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
        Key("wall_beta_width", FLOAT, 1.5, "Width of the band near prescribed-velocity walls "
            "over which `beta` ramps up to 1.", "cells", interval(0.0, 5.0)),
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

_TABLES = {t.path: t for t in SCHEMA}


def _children(table: Table) -> list[str]:
    """Names allowed directly inside a (non-free) table: its keys and its sub-tables."""
    return [k.name for k in table.keys] + [t.leaf for t in SCHEMA
                                           if t.path and t.parent == table.path]


def _full(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _type_name(v: object) -> str:
    if isinstance(v, list):
        return f"array of {len(v)}"
    return {bool: "bool", int: "int", float: "float", str: "string",
            dict: "table"}.get(type(v), type(v).__name__)


def _convert(key: str, kind: Kind, value: object) -> object:
    try:
        return kind.convert(value)
    except _BadType:
        extra = ""
        if isinstance(value, float) and not math.isfinite(value):
            extra = " (finite)"
        raise CaseError(key, value, f"expected {kind.label}{extra}, "
                        f"got {_type_name(value)}") from None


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


def _lookup(data: dict, path: str) -> object:
    node: object = data
    for part in path.split(".") if path else ():
        if not isinstance(node, dict) or part not in node:
            return MISSING
        node = node[part]
    return node


def _validate(data: dict, source: str) -> dict[str, Any]:
    """The key pass: types, ranges, unknown keys, defaults. Returns values by dotted path."""
    values: dict[str, Any] = {}
    for table in SCHEMA:
        raw = _lookup(data, table.path)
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
                                f"({table.heading}), got {_type_name(raw)}")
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
            raise CaseError(table.path, raw, f"expected a table, got {_type_name(raw)}")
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


# --------------------------------------------------------------------------------------
# Checks across keys, then the dataclasses
# --------------------------------------------------------------------------------------


def _int_ratio(a: float, b: float) -> int | None:
    """round(a / b) if a / b is an integer to 1e-9 relative, else None."""
    r = a / b
    n = round(r)
    return n if n >= 1 and abs(r - n) <= 1e-9 * r else None


def _viscous_limit(h: float, rho: float, mu: float) -> float:
    return 0.25 * h * h * rho / mu


def _build(values: dict[str, Any], source: str, text: str,
           overrides: tuple[str, ...]) -> Case:
    v = values
    width, height = float(v["tank.width"]), float(v["tank.height"])
    h = float(v["grid.cell_size"])
    for side, length in (("width", width), ("height", height)):
        n = _int_ratio(length, h)
        if n is None:
            raise CaseError("grid.cell_size", h, f"tank.{side} / grid.cell_size = "
                            f"{length / h!r} must be an integer (to 1e-9 relative)")
        if not 4 <= n <= 20000:
            raise CaseError("grid.cell_size", h, f"tank.{side} / grid.cell_size = {n} cells; "
                            "4 to 20000 cells are allowed in each direction")

    s = float(v["particles.spacing"])
    per_cell = _int_ratio(h, s)
    if per_cell is None or per_cell > 4:
        raise CaseError("particles.spacing", s, f"grid.cell_size / particles.spacing = "
                        f"{h / s!r} must be an integer 1 to 4 (to 1e-9 relative)")

    tol = 1e-12 * max(1.0, width, height)
    blocks: list[Block] = []
    for i, b in enumerate(v["fluid.blocks"]):
        (x0, x1), (y0, y1), (u, w) = b["x"], b["y"], b["velocity"]
        for axis, lo, hi, size, name in (("x", x0, x1, width, "width"),
                                         ("y", y0, y1, height, "height")):
            if lo < -tol or hi > size + tol:
                raise CaseError(f"fluid.blocks[{i}].{axis}", [lo, hi], "must lie inside the "
                                f"tank, 0 <= {axis}0 < {axis}1 <= tank.{name} = {size!r}")
        amp, lam = float(b["surface_amplitude"]), float(b["surface_wavelength"])
        if amp > 0.0:
            if not lam > 0.0:
                raise CaseError(f"fluid.blocks[{i}].surface_wavelength", lam,
                                "must be > 0 when surface_amplitude > 0")
            if not y1 - amp > y0:
                raise CaseError(f"fluid.blocks[{i}].surface_amplitude", amp,
                                f"must be < y1 - y0 = {y1 - y0!r} (the trough above y0)")
            if y1 + amp > height + tol:
                raise CaseError(f"fluid.blocks[{i}].surface_amplitude", amp,
                                f"the crest y1 + A = {y1 + amp!r} must be <= tank.height")
        grad = tuple(float(c) for c in b["velocity_gradient"])
        if abs(grad[0] + grad[3]) > 1e-9 * max(abs(c) for c in grad):
            raise CaseError(f"fluid.blocks[{i}].velocity_gradient", list(grad),
                            f"must be divergence-free (incompressible): du/dx + dv/dy = "
                            f"{grad[0] + grad[3]!r} 1/s, allowed |du/dx + dv/dy| <= 1e-9 "
                            "max |entry|")
        block = Block(x0, x1, y0, y1, u, w, amp, lam, float(b["surface_phase"]),
                      float(b["angular_velocity"]), grad,
                      float(b["taylor_green_amplitude"]))
        if block.n_particles(s) == 0:
            raise CaseError(f"fluid.blocks[{i}]", {"x": [x0, x1], "y": [y0, y1]},
                            "contains no particle lattice point; particle centres are at "
                            f"(k + 1/2) * spacing = (k + 1/2) * {s!r} from the tank origin")
        for j, o in enumerate(blocks):
            ox = min(x1, o.x1) - max(x0, o.x0)
            oy = min(block.y_max, o.y_max) - max(y0, o.y0)
            if ox > tol and oy > tol:
                raise CaseError(f"fluid.blocks[{i}]", {"x": [x0, x1], "y": [y0, y1]},
                                f"overlaps fluid.blocks[{j}] (x = [{o.x0!r}, {o.x1!r}], "
                                f"y = [{o.y0!r}, {o.y1!r}]) with positive area")
        blocks.append(block)

    rho, mu = float(v["fluid.density"]), float(v["fluid.viscosity"])
    end = float(v["time.end"])
    dt, cfl = v["time.dt"], v["time.cfl"]
    dt_max, dt_min = float(v["time.dt_max"]), float(v["time.dt_min"])
    one = "give exactly one of time.dt and time.cfl"
    if dt is not None and cfl is not None:
        raise CaseError("time.cfl", cfl, f"{one} (time.dt = {dt!r} is also given)")
    if dt is None and cfl is None:
        raise CaseError("time.dt", MISSING, f"{one} (neither is given)")
    if dt is not None:
        if dt > end:
            raise CaseError("time.dt", dt, f"must be <= time.end = {end!r}")
        if mu > 0.0 and dt > _viscous_limit(h, rho, mu):
            limit = _viscous_limit(h, rho, mu)
            raise CaseError("time.dt", dt, "must be <= the explicit viscous limit "
                            f"0.25 h^2 rho / mu = {limit!r} s")
    elif dt_min > dt_max:
        raise CaseError("time.dt_min", dt_min, f"must be <= time.dt_max = {dt_max!r}")

    obstacles: list[Obstacle] = []
    for i, o in enumerate(v.get("obstacles", [])):
        (ox0, ox1), (oy0, oy1) = o["x"], o["y"]
        cells = []
        for axis, lo, hi, size, name in (("x", ox0, ox1, width, "width"),
                                         ("y", oy0, oy1, height, "height")):
            if lo < -tol or hi > size + tol:
                raise CaseError(f"obstacles[{i}].{axis}", [lo, hi], "must lie inside the "
                                f"tank, 0 <= {axis}0 < {axis}1 <= tank.{name} = {size!r}")
            for edge in (lo, hi):
                c = round(edge / h)
                if abs(edge / h - c) > 1e-9 * max(1.0, abs(edge / h)):
                    raise CaseError(f"obstacles[{i}].{axis}", [lo, hi], "must lie on cell "
                                    f"faces: multiples of grid.cell_size = {h!r}")
                cells.append(c)
        ob = Obstacle(ox0, ox1, oy0, oy1, *cells)
        for j, b in enumerate(blocks):
            if min(ox1, b.x1) - max(ox0, b.x0) > tol and min(oy1, b.y_max) - max(oy0, b.y0) > tol:
                raise CaseError(f"obstacles[{i}]", {"x": [ox0, ox1], "y": [oy0, oy1]},
                                f"overlaps fluid.blocks[{j}]")
        obstacles.append(ob)


    walls_by_side = {side: str(v[f"tank.walls.{side}"]) for side in SIDES}
    side_length = {"left": height, "right": height, "bottom": width, "top": width}
    ports: list[Port] = []
    for table in ("inflows", "outflows"):
        for i, e in enumerate(v.get(table, [])):
            side, (lo, hi) = str(e["side"]), e["range"]
            where = f"{table}[{i}]"
            size = side_length[side]
            if lo < -tol or hi > size + tol:
                raise CaseError(f"{where}.range", [lo, hi], f"must lie on the {side} side, "
                                f"0 <= lo < hi <= {size!r} m")
            ks = []
            for edge in (lo, hi):
                c = round(edge / h)
                if abs(edge / h - c) > 1e-9 * max(1.0, abs(edge / h)):
                    raise CaseError(f"{where}.range", [lo, hi], "must lie on cell faces: "
                                    f"multiples of grid.cell_size = {h!r}")
                ks.append(c)
            if table == "outflows":
                if walls_by_side[side] == "open":
                    raise CaseError(f"{where}.side", side, "is already open "
                                    "(tank.walls); an outflow must be on a wall side")
                port = Port("outflow", side, lo, hi, ks[0], ks[1])
            else:
                start, stop = float(e["start"]), float(e["stop"])
                if not stop > start:
                    raise CaseError(f"{where}.stop", stop, f"must be > start = {start!r}")
                port = Port("inflow", side, lo, hi, ks[0], ks[1], float(e["speed"]),
                            start, stop)
                # the cells the particles enter must be fluid cells, not an obstacle's
                nx_, ny_ = round(width / h), round(height / h)
                for j_, ob in enumerate(obstacles):
                    if side in ("left", "right"):
                        ci = 0 if side == "left" else nx_ - 1
                        hit = ob.i0 <= ci < ob.i1 and min(ob.j1, ks[1]) > max(ob.j0, ks[0])
                    else:
                        cj = 0 if side == "bottom" else ny_ - 1
                        hit = ob.j0 <= cj < ob.j1 and min(ob.i1, ks[1]) > max(ob.i0, ks[0])
                    if hit:
                        raise CaseError(f"{where}.range", [lo, hi], f"enters obstacles[{j_}] "
                                        "(the cells next to the segment must be fluid)")
            for j, other in enumerate(ports):
                if other.side == side and min(other.k1, port.k1) > max(other.k0, port.k0):
                    name = f"{other.kind}s[{sum(q.kind == other.kind for q in ports[:j])}]"
                    raise CaseError(f"{where}.range", [lo, hi], f"overlaps {name} "
                                    f"(range [{other.lo!r}, {other.hi!r}]) on the {side} side")
            ports.append(port)
    if any(q.kind == "inflow" for q in ports) and not (
        any(w == "open" for w in walls_by_side.values())
        or any(q.kind == "outflow" for q in ports)
    ):
        raise CaseError("inflows[0]", "(closed tank)", "an incompressible fluid needs a way "
                        "out: open a side (tank.walls) or add an outflow")

    band = int(v["method.pressure_band"])
    closed = not (any(w == "open" for w in walls_by_side.values())
                  or any(q.kind == "outflow" for q in ports))
    if band and closed:
        raise CaseError("method.pressure_band", band, "needs an open side or an outflow "
                        "(the held cells take the light phase's pressure, which a closed "
                        "tank does not fix); use 0 in a closed tank")
    solver = str(v["pressure.solver"])
    if closed and solver != AUTO and SOLVERS[solver].closed_tank:
        raise CaseError("pressure.solver", solver, SOLVERS[solver].closed_tank)

    probes: list[Probe] = []
    for name, (px, py) in v["probes"]:
        if not (-tol <= px <= width + tol and -tol <= py <= height + tol):
            raise CaseError(f"probes.{name}", [px, py], "must lie inside the tank "
                            f"[0, {width!r}] x [0, {height!r}]")
        probes.append(Probe(name, px, py))

    options = tuple(v["pressure.petsc_options"])
    for name, value in options:
        if name.startswith(PETSC_PREFIX):
            raise CaseError(f"pressure.petsc_options.{name}", value, "give the option name "
                            f"without the {PETSC_PREFIX} prefix (it is added by the solver)")

    return Case(
        name=str(v["name"]),
        description=str(v["description"]),
        tank=Tank(width, height, Walls(*(str(v[f"tank.walls.{side}"])
                                         for side in ("left", "right", "bottom", "top")))),
        grid=GridSpec(h),
        particles=ParticleSpec(s, per_cell),
        fluid=Fluid(rho, mu, tuple(blocks)),
        physics=Physics(v["physics.gravity"]),
        method=Method(**{
            k.name: (float(v[f"method.{k.name}"]) if k.kind is FLOAT else v[f"method.{k.name}"])
            for k in _TABLES["method"].keys
        }),
        time=TimeSpec(end, dt, cfl, dt_max, dt_min),
        output=OutputSpec(float(v["output.interval"]),
                          float(v["output.timeseries_interval"]),
                          bool(v["output.particles"]), bool(v["output.grid"]),
                          float(v["output.progress_interval"]),
                          float(v["output.checkpoint_interval"]),
                          float(v["output.checkpoint_wall_interval"]),
                          int(v["output.checkpoints_kept"])),
        probes=tuple(probes),
        obstacles=tuple(obstacles),
        pressure=PressureSpec(options, solver),
        ports=tuple(ports),
        parallel=ParallelSpec(str(v["parallel.load_balance"]),
                              float(v["parallel.particle_cost"])),
        source=source,
        source_text=text,
        overrides=overrides,
    )


# --------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------

_SEGMENT = re.compile(r"([A-Za-z0-9_-]+)(?:\[(\d+)\])?")
_SET = "--set"
_SET_FORM = "expected KEY=VALUE with a dotted KEY, e.g. method.alpha=0.5"
_EXCLUSIVE = {("time", "cfl"): "dt", ("time", "dt"): "cfl"}


def _override_value(text: str) -> object:
    try:
        parsed = tomllib.loads("v = " + text)
    except tomllib.TOMLDecodeError:
        return text
    return parsed["v"] if list(parsed) == ["v"] else text


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Apply `KEY=VALUE` overrides to parsed TOML `data` in place (and return it).

    KEY is a dotted path of any depth (`tank.walls.top`), a segment may index an array
    of tables (`fluid.blocks[0].x`); missing tables are created. VALUE is read as a TOML
    value, else taken as a plain string. Setting `time.cfl` removes `time.dt` and vice
    versa, so a fixed-step case can be switched to CFL control and back.
    """
    if isinstance(overrides, str):
        raise CaseError(_SET, overrides, "expected a sequence of KEY=VALUE strings")
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            raise CaseError(_SET, item, _SET_FORM)
        key, _, text = item.partition("=")
        parts = [p.strip() for p in key.split(".")]
        segs = [_SEGMENT.fullmatch(p) for p in parts]
        if not key.strip() or not all(segs):
            raise CaseError(_SET, item, _SET_FORM + "; key segments are [A-Za-z0-9_-]+, "
                            "optionally indexed as name[i]")
        value = _override_value(text.strip())
        node = data
        for n, m in enumerate(segs):
            name, index = m.group(1), m.group(2)
            last = n == len(segs) - 1
            where = ".".join(parts[: n + 1])
            if index is not None:
                arr = node.get(name)
                if not isinstance(arr, list) or int(index) >= len(arr):
                    raise CaseError(_SET, item, f"{where}: no such array element")
                if last:
                    arr[int(index)] = value
                    break
                node = arr[int(index)]
            elif last:
                node[name] = value
            else:
                node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise CaseError(_SET, item, f"{where} is not a table")
        if len(parts) == 2 and tuple(parts) in _EXCLUSIVE:
            sec = data.get(parts[0])
            if isinstance(sec, dict):
                sec.pop(_EXCLUSIVE[tuple(parts)], None)
    return data


def _loads(text: str, source: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        m = re.search(r"at line (\d+)", msg)
        lines = text.splitlines()
        line = ""
        if m and 1 <= int(m.group(1)) <= len(lines):
            line = lines[int(m.group(1)) - 1].strip()
        raise CaseError(source, line, f"TOML syntax error: {msg}") from None


def _thinnest_block(data: dict) -> float | None:
    """The smaller side (m) of the thinnest fluid block in raw case data, None if the
    blocks are not (yet) well formed: validation then reports them."""
    blocks = _lookup(data, "fluid.blocks")
    sizes = []
    if not isinstance(blocks, list) or not blocks:
        return None
    for b in blocks:
        if not isinstance(b, dict):
            return None
        for axis in ("x", "y"):
            r = b.get(axis)
            if not (isinstance(r, list) and len(r) == 2 and all(_is_number(c) for c in r)):
                return None
            sizes.append(float(r[1]) - float(r[0]))
    d = min(sizes)
    return d if d > 0.0 and math.isfinite(d) else None


def _apply_preset(data: dict) -> tuple[str, tuple[tuple[str, Any], ...]]:
    """Fill the keys a preset supplies where the raw case data leaves them out.

    Returns the preset name ("" for none) and the (dotted key, value) pairs it set.
    A key the case (or an override) gives always wins; the time step is the preset's
    only when the case gives neither time.dt nor time.cfl.
    """
    name = data.get("preset", "")
    if name == "" or not isinstance(name, str) or name not in PRESETS:
        return "", ()  # no preset, or a bad value that the key pass reports
    ps = PRESETS[name]
    applied: list[tuple[str, Any]] = []

    def table(path: str) -> dict | None:
        t = data.setdefault(path, {})
        return t if isinstance(t, dict) else None

    grid = table("grid")
    if grid is not None and "cell_size" not in grid:
        thinnest = _thinnest_block(data)
        tank = data.get("tank")
        width = tank.get("width") if isinstance(tank, dict) else None
        if thinnest is not None and _is_number(width) and width > 0:
            # snap h so that the tank width holds a whole number of cells
            n = max(1, round(float(width) / (thinnest / ps.resolution)))
            h = float(width) / n
            grid["cell_size"] = h
            applied.append(("grid.cell_size", h))
    t = table("time")
    if t is not None and "dt" not in t and "cfl" not in t:
        t["cfl"] = ps.cfl
        applied.append(("time.cfl", ps.cfl))
        if "dt_max" not in t:
            t["dt_max"] = ps.dt_max
            applied.append(("time.dt_max", ps.dt_max))
    m = table("method")
    if m is not None:
        for key in ("alpha", "beta"):
            if key not in m:
                m[key] = getattr(ps, key)
                applied.append((f"method.{key}", getattr(ps, key)))
    return name, tuple(applied)


def parse_case(text: str, source: str = "<string>", overrides: Sequence[str] = ()) -> Case:
    """Parse and validate a case from TOML `text`; `source` names it in messages.

    The default `name` is the stem of `source` ("case" for a source like "<string>").
    Raises `CaseError` for any invalid input, identically on every rank.
    """
    data = _loads(text, source)
    if isinstance(overrides, str):
        raise CaseError(_SET, overrides, "expected a sequence of KEY=VALUE strings")
    ov = tuple(overrides)
    apply_overrides(data, ov)
    preset, applied = _apply_preset(data)
    try:
        case = _build(_validate(data, source), source, text, ov)
    except CaseError as e:
        set_by_preset = dict(applied)
        if e.key in set_by_preset:
            raise CaseError(e.key, e.value, f"{e.allowed} (set by preset = \"{preset}\"; "
                            f"give {e.key} in the case)") from None
        raise
    if not preset:
        return case
    return dataclasses.replace(case, preset=preset, preset_values=applied)


def load_case(path: str | Path, overrides: Sequence[str] = ()) -> Case:
    """Read, parse and validate the case file `path` (UTF-8 TOML)."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as e:
        raise CaseError("case file", str(path), f"cannot be read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise CaseError("case file", str(path), f"is not UTF-8 text ({e.reason})") from None
    return parse_case(text, str(path), overrides)


# --------------------------------------------------------------------------------------
# The generated reference
# --------------------------------------------------------------------------------------


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '""' if not v else f'"{v}"'
    if isinstance(v, float):
        return _num(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


def _default_text(key: Key) -> str:
    if key.default is REQUIRED:
        return "required"
    if key.default is None:
        return "none"
    if isinstance(key.default, Derived):
        return key.default.text
    return f"`{_toml_value(key.default)}`"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _row(key: str, kind: str, default: str, allowed: str, meaning: str) -> str:
    return "| " + " | ".join(_cell(c) for c in (key, kind, default, allowed, meaning)) + " |"


def _key_row(key: Key) -> str:
    allowed = "; ".join(t for t in (key.check.text if key.check else "", key.note) if t)
    meaning = key.doc + (f" Unit: {key.unit}." if key.unit else "")
    return _row(f"`{key.name}`", key.kind.label, _default_text(key), allowed or "any",
                meaning)


_PREAMBLE = """\
# Case file schema

<!-- Generated by `python -m gimp_par.case --doc > docs/case_schema.md` from the schema
table in gimp_par/config/case.py. Do not edit by hand: tests/config/test_case.py checks it. -->

A case is a TOML file (`cases/*.toml`). Units are SI: m, s, kg (per unit depth), Pa.
Every key is checked before anything is allocated; an invalid case stops the run with
one line `KEY = VALUE: what is allowed` (exit code 2), the same on every MPI rank.

- Unknown keys are errors, at any depth. A float accepts integers; a bool is not a number;
  numbers must be finite.
- Overrides `--set KEY=VALUE` are applied to the parsed file before validation. KEY is a
  dotted path of any depth (`tank.walls.top=open`, `method.alpha=0.5`,
  `fluid.blocks[0].x=[0, 0.1]`); missing tables are created. VALUE is read as a TOML
  value (`0.5`, `true`, `[0, -9.81]`, `"text"`), or taken as a plain string if it is
  not one. `--set time.cfl=X` removes `time.dt`, and `--set time.dt=X` removes
  `time.cfl`, so a case can be switched between fixed and adaptive steps.
"""


def schema_markdown() -> str:
    """The reference of every key, one table per TOML table (docs/case_schema.md)."""
    out = [_PREAMBLE]
    for table in SCHEMA:
        out.append(f"## {table.heading}\n")
        out.append(table.doc + "\n")
        rows = [_key_row(k) for k in table.keys]
        for sub in SCHEMA:
            if sub.path and sub.parent == table.path:
                kind = "array of tables" if sub.array else "table"
                default = "required" if sub.required else "optional"
                rows.append(_row(f"`{sub.leaf}`", kind, default, "any",
                                 f"See {sub.heading}."))
        if table.entry is not None:
            e = table.entry
            name_rule = f"name matching {table.name_pattern}"
            allowed = "; ".join(t for t in (name_rule, e.check.text if e.check else "",
                                            e.note) if t)
            meaning = e.doc + (f" Unit: {e.unit}." if e.unit else "")
            rows.append(_row("`<name>`", e.kind.label, "none", allowed, meaning))
        if rows:
            out.append("| key | type | default | allowed | meaning |\n|---|---|---|---|---|\n"
                       + "\n".join(rows) + "\n")
    out.append("## Presets (`preset = \"...\"`)\n")
    out.append("Each preset supplies only the keys the case leaves out (an override counts "
               "as given). `resolution` is the number of cells across the thinnest initial "
               "fluid block (its smaller side), snapped so that the tank width holds whole "
               "cells; the time step keys apply only when the case gives neither `time.dt` "
               "nor `time.cfl`. How they were chosen, with their measured cost and error: "
               "[study.md](study.md).\n")
    out.append("| preset | resolution (cells) | time.cfl | time.dt_max (s) | method.alpha | "
               "method.beta | measured |\n|---|---|---|---|---|---|---|\n" + "\n".join(
                   "| " + " | ".join(_cell(c) for c in (
                       f"`{n}`", str(ps.resolution), _num(ps.cfl), _num(ps.dt_max),
                       _num(ps.alpha), _num(ps.beta), ps.summary)) + " |"
                   for n, ps in PRESETS.items()) + "\n")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """`--doc`: print the schema reference; `CASE [--set K=V ...]`: validate a case."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m gimp_par.case", description=main.__doc__)
    p.add_argument("--doc", action="store_true", help="print docs/case_schema.md")
    p.add_argument("case", nargs="?", help="case file to validate")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    if args.doc:
        sys.stdout.write(schema_markdown())
        return 0
    if args.case is None:
        p.error("give --doc or a case file")
    try:
        case = load_case(args.case, args.set)
    except CaseError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"{case.name}: ok, {case.nx_cells} x {case.ny_cells} cells, "
          f"{case.n_particles} particles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
