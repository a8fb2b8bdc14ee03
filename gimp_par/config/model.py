"""The case model: a validated case as frozen dataclasses (`Case` and its parts).

Lengths in m, times in s, velocities in m/s, density in kg/m^3, viscosity in Pa s.
Built only by case.py from values the schema has checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gimp_par.config.pressure_solvers import AUTO

# the values of a Walls field (a side's boundary type)
WALL_TYPES = ("free-slip", "no-slip", "open")
# the tank's sides, in the order of the boundary-face arrays (gimp_par/domain/boundary.py)
SIDES = ("left", "right", "bottom", "top")
# the pressure KSP's PETSc options prefix; PressureSpec.petsc_options are given without it
PETSC_PREFIX = "pressure_"


def viscous_limit(h: float, rho: float, mu: float) -> float:
    """Explicit viscous step limit `0.25 h^2 rho / mu` (s): cell side h (m), density rho
    (kg/m^3), dynamic viscosity mu (Pa s)."""
    return 0.25 * h * h * rho / mu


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


# the most vertices a porous zone's polygon may have
MAX_POLYGON_VERTICES = 16


@dataclass(frozen=True, slots=True)
class PorousZone:
    """A zone of rigid porous material of porosity n: the rectangle [x0, x1] x [y0, y1]
    (m), or the convex polygon `polygon` (its vertices, counter-clockwise, m), whose
    bounding rectangle x0 ... y1 then is.

    The resistance per unit fluid mass is `linear U + quadratic |U| U` (m/s^2), U the
    Darcy (superficial) velocity n u, u the pore velocity the particles carry; the
    pore fluid's inertia is (1 + added_mass) Du/Dt (docs/method.md, "Porous media")."""

    x0: float
    x1: float
    y0: float
    y1: float
    porosity: float   # n in (0, 1]
    closure: str      # the closure's name (as in the case file)
    linear: float     # a (1/s)
    quadratic: float  # b (1/m)
    added_mass: float  # C_m (dimensionless)
    d50: float = 0.0  # m (0: not given)
    polygon: tuple[tuple[float, float], ...] = ()  # () = the rectangle


# (n, nu, the closure's coefficients by key) -> (linear 1/s, quadratic 1/m, added mass)
Coefficients = Callable[[float, float, dict[str, float]], tuple[float, float, float]]


@dataclass(frozen=True, slots=True)
class Closure:
    """A porous resistance closure of `[[porous]]`: its name in a case file, its source,
    the coefficient keys it needs, those it may take with the value used when one is not
    given, and `coefficients`: porosity n, kinematic viscosity nu (m^2/s) and the keys'
    values -> `(linear (1/s), quadratic (1/m), added_mass)` of `PorousZone`."""

    name: str
    source: str
    required: tuple[str, ...]
    optional: tuple[tuple[str, float], ...]
    coefficients: Coefficients

    @property
    def keys(self) -> tuple[str, ...]:
        """Every coefficient key the closure takes, the required ones first."""
        return self.required + tuple(k for k, _ in self.optional)


def _darcy_grains(n: float, nu: float, d50: float) -> float:
    """`150 (1 - n)^2 / n^3 nu / d50^2` (1/s): Ergun's linear term, `nu / k` for the
    Blake-Kozeny-Carman permeability `k = d50^2 n^3 / (150 (1 - n)^2)` (0 at n = 1)."""
    return 150.0 * (1.0 - n) ** 2 / n**3 * nu / d50**2


def _jensen(n: float, nu: float, c: dict[str, float]) -> tuple[float, float, float]:
    d = c["d50"]
    return (c["alpha"] * (1.0 - n) ** 2 / n**3 * nu / d**2,
            c["beta"] * (1.0 + 7.5 / c["kc"]) * (1.0 - n) / (n**3 * d),
            c["gamma_p"] * (1.0 - n) / n)


def _ergun(n: float, nu: float, c: dict[str, float]) -> tuple[float, float, float]:
    d = c["d50"]
    return _darcy_grains(n, nu, d), 1.75 * (1.0 - n) / (n**3 * d), c["added_mass"]


def _olaflow(n: float, nu: float, c: dict[str, float]) -> tuple[float, float, float]:
    d = c["d50"]
    return (c["a"] * (1.0 - n) ** 3 / n**3 * nu / d**2,
            c["b"] * (1.0 - n) / (n**3 * d), c["c"])


def _kozeny_carman(n: float, nu: float, c: dict[str, float]) -> tuple[float, float, float]:
    return _darcy_grains(n, nu, c["d50"]), 0.0, c["added_mass"]


def _darcy_forchheimer(n: float, nu: float,
                       c: dict[str, float]) -> tuple[float, float, float]:
    return nu / c["permeability"], c["forchheimer"], c["added_mass"]


# the closures `[[porous]] closure` may name, in the order the schema lists them; the
# coefficient keys are those of the [[porous]] table (config/schema.py)
POROUS_CLOSURES: dict[str, Closure] = {k.name: k for k in (
    Closure("jensen", "Jensen, Jacobsen & Christensen 2014, Coastal Eng. 84:56-72, as "
            "coded in porousInterIsoFoam and OpenFOAM's JensenEtAl2014",
            ("alpha", "beta", "d50"), (("kc", math.inf), ("gamma_p", 0.0)), _jensen),
    Closure("ergun", "Ergun 1952, Chem. Eng. Prog. 48:89-94",
            ("d50",), (("added_mass", 0.0),), _ergun),
    Closure("olaflow", "olaFlow's UEqn.H (Higuera, Lara & Losada 2014, Coastal Eng. "
            "83:243-258)", ("a", "b", "d50"), (("c", 0.0),), _olaflow),
    Closure("kozeny-carman", "Darcy's law with the Kozeny-Carman permeability (Carman "
            "1937, with Ergun's constant 150)", ("d50",), (("added_mass", 0.0),),
            _kozeny_carman),
    Closure("darcy-forchheimer", "Darcy 1856, Forchheimer 1901: explicit coefficients",
            ("permeability",), (("forchheimer", 0.0), ("added_mass", 0.0)),
            _darcy_forchheimer),
)}
# every coefficient key of any closure (the [[porous]] keys besides x, y, porosity, closure)
POROUS_COEFFICIENTS = tuple(dict.fromkeys(
    k for c in POROUS_CLOSURES.values() for k in c.keys))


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
    `pressure_fit_radius`: the least-squares particle pressure's radius (cells);
    `affine_p2g`: P2G of u_p + C_p (x_I - x_p) (the "rate" default).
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
    affine_p2g: bool = False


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
    porous: tuple[PorousZone, ...] = ()  # porous zones, in file order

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
    def sph_reach(self) -> float:
        """The largest SPH radius a particle can take (m): `sph_radius` spacings, over
        the square root of the smallest porosity when there are porous zones (a particle
        in a zone spreads over its pore water's share of the space: docs/method.md,
        "Porous media")."""
        n_min = min((z.porosity for z in self.porous), default=1.0)
        return self.method.sph_radius * self.particles.spacing / math.sqrt(n_min)

    @property
    def ghost_width(self) -> int:
        """Ghost layer of the grid (cells): G2P's 2 cells, or the farther of the SPH reach
        and the pressure fit radius, plus one."""
        h = self.grid.cell_size
        reach = max(self.sph_reach, self.method.pressure_fit_radius * h)
        return max(2, math.ceil(reach / h - 1e-12) + 1)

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
        return viscous_limit(self.grid.cell_size, self.fluid.density, self.fluid.viscosity)

