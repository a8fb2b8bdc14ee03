"""Inflow and outflow segments (gimp_par/domain/boundary.py) and their case-file checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gimp_par.config.case import parse_case
from gimp_par.config.model import WALL_TYPES
from gimp_par.domain.boundary import WALL_ENCODING, Boundary, boundary_arrays
from gimp_par.errors import CaseError
from gimp_par.kernels.boundary import OPEN, PRESCRIBED

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only

BASE = """
name = "ports"
[tank]
width = 0.2
height = 0.1
[tank.walls]
top = "{top}"
[grid]
cell_size = 0.01
[particles]
spacing = 0.005
[[fluid.blocks]]
x = [0.0, 0.2]
y = [0.0, 0.03]
[time]
end = 1.0
cfl = 0.5
"""

PORTS = """
[[inflows]]
side = "left"
range = [0.0, 0.02]
speed = 0.5
start = 0.1
stop = 0.35
[[inflows]]
side = "top"
range = [0.05, 0.08]
speed = 0.2
[[outflows]]
side = "right"
range = [0.0, 0.01]
"""


def make(ports: str = PORTS, top: str = "free-slip") -> Boundary:
    case = parse_case(BASE.format(top=top) + ports, "ports.toml")
    return Boundary.from_case(case, case.n_particles)


def test_face_kinds_and_inflow_velocities() -> None:
    b = make()
    # left: faces 0, 1 inflow (prescribed), the rest wall; right: face 0 open (outflow)
    assert b.kind[0, :10].tolist() == [1] * 10
    assert b.kind[1, :10].tolist() == [0] + [1] * 9
    assert b.kind[3, :20].tolist() == [1] * 20
    assert not b.closed and b.n_outflows == 1 and b.max_inflow_speed == 0.5
    b.set_step(0.0, 0.05)  # before the left inflow starts: a wall
    assert np.all(b.velocity[0] == 0.0)
    assert np.allclose(b.velocity[3, 5:8], -0.2) and np.all(b.velocity[3, :5] == 0.0)
    b.set_step(0.2, 0.05)  # inside [start, stop): the speed, pointing into the tank (+x)
    assert np.allclose(b.velocity[0, :2], 0.5) and np.all(b.velocity[0, 2:] == 0.0)
    b.set_step(0.33, 0.04)  # the step straddles stop = 0.35: the mean over the step
    assert np.allclose(b.velocity[0, :2], 0.5 * 0.02 / 0.04)


def test_inflow_layers_do_not_depend_on_the_steps() -> None:
    """Any sequence of steps over [0, T] brings in the same particles: floor(U T / s)
    layers of each inflow, ids unique after the initial ones, each layer one spacing
    behind the one before, all inside the tank."""
    b = make()
    s = b.spacing

    def collect(times: np.ndarray) -> tuple[np.ndarray, ...]:
        out = []
        for t0, t1 in zip(times[:-1], times[1:], strict=True):
            out.append(b.layer_particles(t1, b.new_layers(t0, t1)))
        return tuple(np.concatenate([o[i] for o in out]) for i in range(5))

    x1, y1, u1, v1, id1 = collect(np.linspace(0.0, 0.6, 61))
    x2, y2, u2, v2, id2 = collect(np.concatenate([np.linspace(0.0, 0.3, 7),
                                                  np.linspace(0.31, 0.6, 101)]))
    assert np.array_equal(np.sort(id1), np.sort(id2))
    assert np.unique(id1).size == id1.size and id1.min() >= b.first_inflow_id
    left = math.floor(0.5 * 0.25 / s + 1e-9) * 4  # 0.25 s of 0.5 m/s, 4 per layer
    top = math.floor(0.2 * 0.6 / s + 1e-9) * 6  # 0.6 s of 0.2 m/s, 6 per layer
    assert id1.size == left + top
    assert np.all((x1 > 0) & (x1 < 0.2) & (y1 > 0) & (y1 < 0.1))
    # the left inflow's particles move along +x, the top one's along -y
    assert set(np.unique(u1)) == {0.0, 0.5} and set(np.unique(v1)) == {0.0, -0.2}
    # at the time of entry each new layer is half a spacing to U dt + s/2 deep
    xs, ys, us, vs, _ = b.layer_particles(0.2, b.new_layers(0.19, 0.2))
    depth = np.concatenate([xs[us > 0], 0.1 - ys[vs < 0]])
    assert depth.size and np.all((depth >= s / 2 - 1e-12) & (depth <= s / 2 + 0.5 * 0.01))


@pytest.mark.parametrize(("ports", "top", "key", "words"), [
    ('[[outflows]]\nside = "top"\nrange = [0.0, 0.02]\n', "open", "outflows[0].side",
     "already open"),
    ('[[outflows]]\nside = "left"\nrange = [0.0, 0.015]\n', "open", "outflows[0].range",
     "cell faces"),
    ('[[outflows]]\nside = "left"\nrange = [0.05, 0.2]\n', "open", "outflows[0].range",
     "must lie on the left side"),
    ('[[inflows]]\nside = "left"\nrange = [0.0, 0.02]\nspeed = 1.0\n', "free-slip",
     "inflows[0]", "needs a way out"),
    ('[[inflows]]\nside = "left"\nrange = [0.0, 0.02]\nspeed = 1.0\nstart = 0.5\n'
     'stop = 0.5\n', "open", "inflows[0].stop", "must be > start"),
    ('[[inflows]]\nside = "left"\nrange = [0.0, 0.02]\nspeed = 0\n', "open",
     "inflows[0].speed", "(0, 1000]"),
    ('[[inflows]]\nside = "front"\nrange = [0.0, 0.02]\nspeed = 1\n', "open",
     "inflows[0].side", "one of"),
    ('[[inflows]]\nside = "left"\nrange = [0.0, 0.03]\nspeed = 1\n[[outflows]]\n'
     'side = "left"\nrange = [0.02, 0.04]\n', "open", "outflows[0].range",
     "overlaps inflows[0]"),
    ('[[obstacles]]\nx = [0.0, 0.02]\ny = [0.04, 0.06]\n[[inflows]]\nside = "left"\n'
     'range = [0.05, 0.07]\nspeed = 1\n', "open", "inflows[0].range", "enters obstacles[0]"),
])
def test_bad_segments_name_the_key(ports: str, top: str, key: str, words: str) -> None:
    with pytest.raises(CaseError) as err:
        parse_case(BASE.format(top=top) + ports, "ports.toml")
    assert err.value.key == key, str(err.value)
    assert words in str(err.value)


def test_inflow_ids_follow_every_seeded_id_of_a_wavy_block() -> None:
    """A wavy block's ids span its box up to the crest (the points above the surface are
    skipped), so inflow ids must start after that span, not after the particle count."""
    from mpi4py import MPI

    from gimp_par.domain.particles import seeded_id_count
    from gimp_par.run.simulation import Simulation

    wavy = BASE.format(top="open").replace(
        "y = [0.0, 0.03]\n",
        "y = [0.0, 0.03]\nsurface_amplitude = 0.01\nsurface_wavelength = 0.2\n")
    case = parse_case(wavy + '[[inflows]]\nside = "left"\nrange = [0.0, 0.02]\nspeed = 0.5\n',
                      "wavy.toml")
    sim = Simulation(case, MPI.COMM_SELF)
    first = sim.boundary.first_inflow_id
    assert first > case.n_particles  # the box to the crest holds more lattice points
    for _ in range(20):
        sim.advance()
    gid = sim.parts.gid
    assert sim.loop.injected > 0 and np.unique(gid).size == gid.size
    assert gid.size == case.n_particles + sim.loop.injected  # nothing left in 20 steps
    assert np.sum(gid >= first) == sim.loop.injected  # the seeded ids all lie below
    assert seeded_id_count([], 0.005) == 0
    sim.destroy()


def test_every_wall_type_of_the_schema_has_one_encoding() -> None:
    """domain/boundary.py encodes exactly the wall types the case schema accepts, and the
    kernels' arrays follow it: no-slip only where the side is no-slip, open sides open."""
    assert set(WALL_ENCODING) == set(WALL_TYPES)
    bnd = boundary_arrays(6, 4, ("no-slip", "open", "free-slip", "open"))
    assert bnd.noslip.tolist() == [1, 0, 0, 0]
    assert bnd.sides.tolist() == [PRESCRIBED, OPEN, PRESCRIBED, OPEN]
    assert np.all(bnd.kind[1] == OPEN) and np.all(bnd.kind[0] == PRESCRIBED)
    with pytest.raises(ValueError, match="partial-slip"):
        boundary_arrays(6, 4, ("partial-slip", "open", "open", "open"))
