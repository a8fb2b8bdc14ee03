"""The rigid porous medium on one rank's grid: the zones' porosity and resistance on
the local (ghosted) faces and cells (docs/method.md, "Porous media").

Built from the case's `[[porous]]` zones (config/model.PorousZone) and the grid's
geometry only, so every rank computes the same values for the nodes it shares: the
fields need no communication. The kernels are in gimp_par/kernels/porous.py.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gimp_par.domain.grid import Grid
from gimp_par.kernels import porous as kp
from gimp_par.kernels.gimp import N_P2G_FIELDS


def zone_array(zones: Sequence[object]) -> np.ndarray:
    """The zones as rows (x0, x1, y0, y1 m, porosity, linear 1/s, quadratic 1/m, added
    mass, number of polygon vertices, the vertices) for the kernels (kernels/porous.py,
    Z_*)."""
    vertices = max((len(z.polygon) for z in zones), default=0)
    rows = np.zeros((len(zones), kp.Z_VERTICES + 2 * vertices))
    for k, z in enumerate(zones):
        rows[k, :kp.Z_NV] = (z.x0, z.x1, z.y0, z.y1, z.porosity, z.linear, z.quadratic,
                             z.added_mass)
        rows[k, kp.Z_NV] = len(z.polygon)
        rows[k, kp.Z_VERTICES:kp.Z_VERTICES + 2 * len(z.polygon)] = np.ravel(z.polygon)
    return rows


def _cover(zones: np.ndarray, x0: np.ndarray, x1: np.ndarray, y0: np.ndarray,
           y1: np.ndarray, spacing: float) -> np.ndarray:
    """kernels.porous.lattice_cover over arrays of boxes (broadcast): (..., 4): n, A, B, C."""
    boxes = np.broadcast_arrays(x0, x1, y0, y1)
    shape = boxes[0].shape
    flat = [np.ascontiguousarray(a, dtype=np.float64).ravel() for a in boxes]
    out = np.zeros((flat[0].size, 4))
    kp.lattice_cover_boxes(zones, *flat, spacing, out)
    return out.reshape(*shape, 4)


class PorousMedium:
    """Porosity and resistance of the zones on `grid`'s local ghosted nodes.

    `nodes` (gny, gnx, N_POROUS_FIELDS): per u face and v face the porosity, linear A
    (1/s), quadratic B (1/m) and added mass of the face's `h x h` control volume (the
    part inside the tank), then the cell's porosity (kernels/porous.py, P_*), each as
    the particle lattice of `spacing` (m) resolves the zones (kernels/porous.lattice_cover).
    `zones`: the rows for the particle kernels.
    """

    def __init__(self, grid: Grid, zones: Sequence[object], spacing: float) -> None:
        self.zones = zone_array(zones)
        g, h = grid, grid.h
        lx, ly = g.nxc * h, g.nyc * h
        gi0, gj0 = g.origin
        gny, gnx = g.ghost_nodes.shape
        i = (gi0 + np.arange(gnx, dtype=np.float64))[None, :]
        j = (gj0 + np.arange(gny, dtype=np.float64))[:, None]
        nodes = np.zeros((gny, gnx, kp.N_POROUS_FIELDS))

        def clip(a: np.ndarray, top: float) -> np.ndarray:
            return np.clip(a, 0.0, top)

        nodes[..., kp.P_NU:kp.P_NU + 4] = _cover(
            self.zones, clip((i - 0.5) * h, lx), clip((i + 0.5) * h, lx),
            clip(j * h, ly), clip((j + 1.0) * h, ly), spacing)
        nodes[..., kp.P_NV:kp.P_NV + 4] = _cover(
            self.zones, clip(i * h, lx), clip((i + 1.0) * h, lx),
            clip((j - 0.5) * h, ly), clip((j + 0.5) * h, ly), spacing)
        nodes[..., kp.P_NC] = _cover(
            self.zones, clip(i * h, lx), clip((i + 1.0) * h, lx),
            clip(j * h, ly), clip((j + 1.0) * h, ly), spacing)[..., 0]
        self.nodes = nodes
        # 1 / D of each face's implicit drag and added mass (kernels/porous.porous_faces)
        self.inv_d = np.ones((gny, gnx, 2))
        # the water's space on each face as clear water's mass, sum S* m_p / n_p (kg per
        # unit depth; P2G layout, fields F_MU and F_MV): method/step.water_space
        self.space = np.zeros((gny, gnx, N_P2G_FIELDS))

    def particle_porosity(self, x: np.ndarray, y: np.ndarray, half_width: float
                          ) -> np.ndarray:
        """The porosity of the particles' domains (squares of half-width m about x, y)."""
        out = np.empty(x.size)
        kp.particle_porosity(x, y, x.size, half_width, self.zones, out)
        return out
