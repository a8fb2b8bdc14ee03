"""The porous zones' geometry kernels (kernels/porous.py): the area of a polygonal zone
inside a box, exact against an independent clipping (config/case.py's Sutherland-Hodgman)
for boxes that cut it anywhere; a rectangle given as a polygon gives the same fields as
the rectangle; a sloped zone's solid volume on the grid is the polygon's, exactly.

No MPI in process.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import POROUS_STILL

from gimp_par.config.case import _clip_convex, _rectangle, _signed_area, parse_case
from gimp_par.config.model import PorousZone
from gimp_par.domain.porous import zone_array
from gimp_par.kernels import porous as kp

pytestmark = pytest.mark.serial_only

TRAPEZOID = ((0.03, 0.0), (0.17, 0.0), (0.12, 0.123), (0.08, 0.123))  # counter-clockwise


def _zone(polygon: tuple[tuple[float, float], ...] = (), box=(0.0, 0.0, 0.0, 0.0),
          n: float = 0.4) -> PorousZone:
    if polygon:
        xs, ys = zip(*polygon, strict=True)
        box = (min(xs), max(xs), min(ys), max(ys))
    return PorousZone(*box, n, "darcy-forchheimer", 1.0, 2.0, 0.3, 0.0, polygon)


def test_polygon_area_in_a_box_matches_an_independent_clipping() -> None:
    """Random boxes over a triangle and the trapezoid, inside, across and outside them:
    Green's theorem with the clamped x (the kernel) against Sutherland-Hodgman (the
    case check), to 1e-15 m^2."""
    rng = np.random.default_rng(7)
    for polygon in (((0.0, 0.0), (1.0, 0.0), (0.2, 0.7)), TRAPEZOID):
        zones = zone_array([_zone(polygon)])
        xs, ys = zip(*polygon, strict=True)
        lo, hi = min(xs + ys) - 0.1, max(xs + ys) + 0.1
        for _ in range(300):
            x0, x1 = np.sort(rng.uniform(lo, hi, 2))
            y0, y1 = np.sort(rng.uniform(lo, hi, 2))
            got = kp.polygon_box_area(zones, 0, x0, x1, y0, y1)
            common = _clip_convex(polygon, _rectangle(x0, x1, y0, y1))
            want = _signed_area(common) if len(common) >= 3 else 0.0
            assert got == pytest.approx(want, abs=1e-15), (x0, x1, y0, y1)
        assert kp.polygon_box_area(zones, 0, lo, hi, lo, hi) == pytest.approx(
            _signed_area(polygon), rel=1e-14)


def test_a_rectangle_as_a_polygon_has_the_rectangle_s_moments() -> None:
    """box_moments of boxes over a zone given as x, y and as its four vertices agree to
    1e-15 (the same n, a, b and inertia), so the polygon path is the rectangle's."""
    rect = _zone(box=(0.063, 0.137, 0.0, 0.123))
    poly = _zone(tuple(_rectangle(0.063, 0.137, 0.0, 0.123)))
    zr, zp = zone_array([rect]), zone_array([poly])
    rng = np.random.default_rng(3)
    for _ in range(200):
        x0, x1 = np.sort(rng.uniform(0.0, 0.2, 2))
        y0, y1 = np.sort(rng.uniform(0.0, 0.2, 2))
        a = kp.box_moments(zr, x0, x1, y0, y1)
        b = kp.box_moments(zp, x0, x1, y0, y1)
        np.testing.assert_allclose(b, a, rtol=1e-14, atol=1e-15)


def test_a_sloped_zone_s_solid_volume_on_the_grid_is_the_polygon_s() -> None:
    """The cells' porosity (kernels.lattice_cover at one particle per cell) integrates to
    the trapezoid's solid area (1 - n) A exactly, though its sloped sides cut the cells
    anywhere; without the polygon (its bounding rectangle) it would be 1.56 times more."""
    n = 0.4
    zones = zone_array([_zone(TRAPEZOID, n=n)])
    h = 0.005
    xc0 = np.arange(40) * h
    yc0 = np.arange(60) * h
    X0, Y0 = np.meshgrid(xc0, yc0)
    out = np.zeros((X0.size, 4))
    kp.lattice_cover_boxes(zones, X0.ravel(), (X0 + h).ravel(), Y0.ravel(), (Y0 + h).ravel(),
                           h, out)
    solid = float(np.sum(1.0 - out[:, 0])) * h * h
    area = _signed_area(TRAPEZOID)
    assert solid == pytest.approx((1.0 - n) * area, rel=1e-12)
    assert 0.14 * 0.123 / area > 1.5


def test_the_case_s_polygon_reaches_the_zone_rows() -> None:
    text = POROUS_STILL.format(
        shape="polygon = [[0.08, 0.123], [0.12, 0.123], [0.17, 0.0], [0.03, 0.0]]")
    (z,) = parse_case(text).porous
    rows = zone_array([z])
    assert rows[0, kp.Z_NV] == 4
    got = rows[0, kp.Z_VERTICES:kp.Z_VERTICES + 8].reshape(4, 2)
    assert _signed_area([tuple(p) for p in got]) == pytest.approx(_signed_area(TRAPEZOID))
    assert tuple(rows[0, :4]) == (0.03, 0.17, 0.0, 0.123)
