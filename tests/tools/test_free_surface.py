"""The free-surface profile of a snapshot's particles (gimp_par/tools/free_surface.py) on
synthetic particle arrays: a flat layer, a sloping surface, a detached droplet and spray
that must not count, empty and floating columns, and the interpolation at measured x."""

from __future__ import annotations

import numpy as np
import pytest

from gimp_par.tools import free_surface as fs

pytestmark = pytest.mark.serial_only  # plain arrays: nothing depends on the rank count

H = 0.01  # cell size (m)
S = 0.005  # particle spacing (m): 2 x 2 per cell
WIDTH = 0.1  # 10 columns


def lattice(x0: float, x1: float, top: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Particle centres of the lattice ((k + 1/2) s, (m + 1/2) s) with x in [x0, x1) and
    centre below `top` (a number, or a function of x given as an array over the columns
    of x)."""
    xs = (np.arange(round(x0 / S), round(x1 / S)) + 0.5) * S
    tops = np.broadcast_to(np.asarray(top, float), xs.shape)
    px, py = [], []
    for x, t in zip(xs, tops, strict=True):
        ys = (np.arange(round(t / S)) + 0.5) * S
        px.append(np.full(ys.size, x))
        py.append(ys)
    return np.concatenate(px), np.concatenate(py)


def test_flat_layer_gives_its_depth_in_every_column() -> None:
    x, y = lattice(0.0, WIDTH, 0.04)
    centres, eta = fs.surface_profile(x, y, H, WIDTH, 0.5 * S)
    np.testing.assert_allclose(centres, (np.arange(10) + 0.5) * H)
    np.testing.assert_allclose(eta, 0.04)


def test_sloping_surface_column_by_column() -> None:
    # two particle columns per cell column, each cell column 0.01 m deeper than the last
    depth = 0.02 + H * np.floor(((np.arange(20) + 0.5) * S) / H)
    x, y = lattice(0.0, WIDTH, depth)
    _, eta = fs.surface_profile(x, y, H, WIDTH, 0.5 * S)
    np.testing.assert_allclose(eta, 0.02 + H * np.arange(10))


def test_detached_droplet_does_not_count() -> None:
    x, y = lattice(0.0, WIDTH, 0.03)
    # a 2 x 2 droplet over column 4, its lowest particle 5 cells above the surface
    dx = np.array([0.0425, 0.0475, 0.0425, 0.0475])
    dy = 0.03 + 5.0 * H + np.array([0.0, 0.0, S, S])
    _, eta = fs.surface_profile(np.r_[x, dx], np.r_[y, dy], H, WIDTH, 0.5 * S)
    np.testing.assert_allclose(eta, 0.03)
    # the same droplet 2 cells above (a gap below the 3-cell limit) is still connected
    dy_near = dy - 3.0 * H
    _, eta_near = fs.surface_profile(np.r_[x, dx], np.r_[y, dy_near], H, WIDTH, 0.5 * S)
    assert eta_near[4] == pytest.approx(dy_near.max() + 0.5 * S)
    assert np.all(np.delete(eta_near, 4) == pytest.approx(0.03))
    # a smaller limit cuts it off again
    _, eta_cut = fs.surface_profile(np.r_[x, dx], np.r_[y, dy_near], H, WIDTH, 0.5 * S,
                                    gap=1.5 * H)
    np.testing.assert_allclose(eta_cut, 0.03)


def test_spray_over_a_dry_floor_and_empty_columns_are_zero() -> None:
    x, y = lattice(0.0, 0.05, 0.03)  # water over the left half only
    sx = np.array([0.075, 0.085])  # drops flying 4 cells above the dry floor
    sy = np.array([0.04, 0.045])
    _, eta = fs.surface_profile(np.r_[x, sx], np.r_[y, sy], H, WIDTH, 0.5 * S)
    np.testing.assert_allclose(eta[:5], 0.03)
    np.testing.assert_array_equal(eta[5:], 0.0)


def test_a_thin_film_counts_from_the_floor() -> None:
    # one particle layer on the floor: its centre s/2 up, its top s
    x = (np.arange(20) + 0.5) * S
    _, eta = fs.surface_profile(x, np.full(20, 0.5 * S), H, WIDTH, 0.5 * S)
    np.testing.assert_allclose(eta, S)


def test_particles_on_the_far_wall_fall_in_the_last_column() -> None:
    _, eta = fs.surface_profile(np.array([WIDTH]), np.array([0.0025]), H, WIDTH, 0.5 * S)
    assert eta[-1] == pytest.approx(S) and np.all(eta[:-1] == 0.0)


def test_column_top_walks_in_any_order() -> None:
    assert fs.column_top(np.array([0.07, 0.01, 0.03, 0.05]), 0.025) == pytest.approx(0.07)
    assert fs.column_top(np.array([0.07, 0.01, 0.03]), 0.025) == pytest.approx(0.03)
    assert fs.column_top(np.array([0.05]), 0.025) is None
    assert fs.column_top(np.array([]), 0.025) is None


def test_profile_at_and_rms() -> None:
    centres = np.array([0.005, 0.015, 0.025])
    eta = np.array([0.1, 0.2, 0.4])
    got = fs.profile_at(centres, eta, np.array([0.0, 0.01, 0.02, 0.03]))
    np.testing.assert_allclose(got, [0.1, 0.15, 0.3, 0.4])  # held beyond the end centres
    assert fs.rms(np.array([0.1, 0.2]), np.array([0.1, 0.0])) == pytest.approx(0.2 / np.sqrt(2))


def test_mismatched_arrays_are_refused() -> None:
    with pytest.raises(ValueError, match="differ in shape"):
        fs.surface_profile(np.zeros(3), np.zeros(2), H, WIDTH, 0.5 * S)
