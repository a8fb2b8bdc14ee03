"""Steady seepage through a rectangular porous dam (issue 22, validation 3): what
`python -m gimp_par.checks dupuit_dam RUN` reads from a finished run's snapshots
(cases/dupuit_dam.toml; docs/validation.md, "Dupuit dam").

One porous zone standing on the floor is the dam, `[x0, x1]`, L = x1 - x0 long; the
reservoirs are the clear water left of it (upstream) and right of it (downstream; none
when the zone reaches the right wall: h2 = 0, a set-up read as such but not yet run).
Every figure is a time mean over the snapshots of the steady window, the second half of
the run, cut into two equal halves (windows A and B) to show that it is steady:

- the levels h1, h2: the mean water top (`water_top`) of the reservoirs' cell columns
  more than one cell from the dam and from the walls;
- the discharge q: the net water (m / rho, from the particles' ids: `particle_volumes`)
  of the particles that cross each of two sections, the face lines nearest x0 + L/4 and
  x0 + 3L/4, between successive snapshots, per unit time, averaged over both sections.
  Also the outflow over the downstream weir (the water of the particles that left the
  run from the downstream reservoir), and from the grid (`face_line_fluxes`) the mass
  flux `sum_j m_f u_f / (rho h)` and the volume (Darcy) flux
  `sum_j n_f min(1, m_f / (rho n_f h^2)) u_f h` of each face line of the dam more than
  one cell from its sides;
- Dupuit's (Charnyi's) discharge `q_D = K (h1^2 - h2^2) / (2 L)`, K = g / a (a = the
  zone's linear resistance), and the free surface against the parabola
  `h(x)^2 = h1^2 - (h1^2 - h2^2) (x - x0) / L` over the dam's cell columns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gimp_par.config.model import Case, PorousZone
from gimp_par.errors import CaseError
from gimp_par.run import rundir
from gimp_par.run.output import read_snapshot, read_snapshot_time

DUPUIT_TOLERANCE = 0.03  # issue 22: the discharge within 3% of Charnyi's exact q
TOP_GAP_CELLS = 2.0  # water_top: a vertical gap wider than this (cells) ends the column


def water_top(x: np.ndarray, y: np.ndarray, h: float, nx: int, spacing: float,
              gap: float) -> np.ndarray:
    """The top of the water connected to the floor in each of the nx cell columns of
    width h (m): the column's particles (centres x, y) sorted by height and walked up
    from the floor while each centre lies at most `gap` (m) above the one below it (the
    first at most `gap` above the floor); the top is the last centre plus half a
    spacing. Drops and spray above a gap do not count. nan in a column without water
    at the floor."""
    col = np.floor(np.asarray(x) / h).astype(np.int64)
    keep = (col >= 0) & (col < nx)
    col, yy = col[keep], np.asarray(y)[keep]
    order = np.lexsort((yy, col))
    col, yy = col[order], yy[order]
    top = np.full(nx, np.nan)
    starts = np.searchsorted(col, np.arange(nx + 1))
    for i in range(nx):
        ys = yy[starts[i]:starts[i + 1]]
        if ys.size == 0 or ys[0] > gap:
            continue
        breaks = np.flatnonzero(np.diff(ys) > gap)
        last = ys[breaks[0]] if breaks.size else ys[-1]
        top[i] = last + 0.5 * spacing
    return top


def square_porosity(zones: tuple[PorousZone, ...], x0: np.ndarray, x1: np.ndarray,
                    y0: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """The area mean of the porosity over each box [x0, x1] x [y0, y1] (1 outside the
    zones, which do not overlap)."""
    area = (x1 - x0) * (y1 - y0)
    solid = np.zeros(np.shape(area))
    for z in zones:
        wx = np.clip(np.minimum(x1, z.x1) - np.maximum(x0, z.x0), 0.0, None)
        wy = np.clip(np.minimum(y1, z.y1) - np.maximum(y0, z.y0), 0.0, None)
        solid += wx * wy * (1.0 - z.porosity)
    return 1.0 - solid / area


def particle_volumes(case: Case, gid: np.ndarray) -> np.ndarray:
    """The clear-water volume m / rho (m^2 per unit depth) each particle carries, from its
    id: a seeded particle (ids in block order, then rows, then columns of each block's
    lattice box: domain/particles.seed_blocks) has n s^2, n the mean porosity of its
    lattice square; an inflow's particle (every later id) s^2."""
    s = case.particles.spacing
    gid = np.asarray(gid, np.int64)
    out = np.full(gid.shape, s * s)
    offset = 0
    for b in case.fluid.blocks:
        k0, k1, m0, m1 = b.lattice_range(s)
        nk, nm = max(0, k1 - k0), max(0, m1 - m0)
        mine = (gid >= offset) & (gid < offset + nk * nm)
        local = gid[mine] - offset
        xc = (k0 + local % max(nk, 1) + 0.5) * s
        yc = (m0 + local // max(nk, 1) + 0.5) * s
        out[mine] = s * s * square_porosity(case.porous, xc - 0.5 * s, xc + 0.5 * s,
                                            yc - 0.5 * s, yc + 0.5 * s)
        offset += nk * nm
    return out


def face_line_fluxes(case: Case, grid: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per vertical line of u-faces (nx + 1 of them, x = i h), the mass flux over rho,
    `sum_j m_f u_f / (rho h)`, and the volume (Darcy) flux of the water,
    `sum_j n_f min(1, m_f / (rho n_f h^2)) u_f h` (m^2/s), n_f the face's porosity (the
    mean over its h x h square), from a snapshot's u_face and mass_u_face."""
    h, rho = case.grid.cell_size, case.fluid.density
    m, u = grid["mass_u_face"], grid["u_face"]
    ny, nxf = m.shape
    xf = np.arange(nxf)[None, :] * h
    yc = (np.arange(ny)[:, None] + 0.5) * h
    n_f = square_porosity(case.porous, xf - 0.5 * h, xf + 0.5 * h, yc - 0.5 * h, yc + 0.5 * h)
    fill = np.minimum(1.0, m / (rho * n_f * h * h))
    return np.sum(m * u, axis=0) / (rho * h), np.sum(n_f * fill * u, axis=0) * h


@dataclass
class Seepage:
    """The snapshots of the steady window, reduced: per snapshot its time, the water top
    per cell column (m), the mass and volume fluxes per face line (m^2/s), the mean pore
    water density over rho of the dam's inner cells, and since the previous snapshot
    (m^2/s; nan for the first) the particles' net water across the two sections
    (`sections`, m) and the weir outflow."""

    case: Case
    times: np.ndarray
    tops: np.ndarray
    q_mass: np.ndarray
    q_volume: np.ndarray
    pore_density: np.ndarray
    weir: np.ndarray
    sections: np.ndarray
    crossing: np.ndarray


def dam_zone(case: Case) -> PorousZone:
    """The case's one porous zone, checked to be a Darcy dam on the floor with an
    upstream reservoir left of it."""
    if len(case.porous) != 1:
        raise CaseError("porous", len(case.porous), "a Dupuit dam check needs exactly one "
                        "porous zone (the dam)")
    z = case.porous[0]
    h = case.grid.cell_size
    if z.polygon:
        raise CaseError("porous[0].polygon", [list(p) for p in z.polygon], "a Dupuit dam "
                        "check needs a rectangular zone (x, y): Dupuit's discharge is the "
                        "rectangular dam's")
    if z.linear <= 0.0 or z.quadratic != 0.0:
        raise CaseError("porous[0].closure", z.closure, "a Dupuit dam check needs a "
                        "Darcy-only zone (linear > 0, quadratic = 0)")
    if z.y0 > 1e-9 * h or z.x0 < 3.0 * h or z.x1 - z.x0 < 6.0 * h:
        raise CaseError("porous[0]", [z.x0, z.x1, z.y0, z.y1], "a Dupuit dam check needs "
                        "the zone on the floor, at least 3 cells from the left wall (the "
                        "upstream reservoir) and at least 6 cells long")
    return z


def read_seepage(case: Case, run_dir: Path) -> Seepage:
    """Read the snapshots of the steady window (t > end / 2) of a finished run."""
    z = dam_zone(case)
    h, s, nx = case.grid.cell_size, case.particles.spacing, case.nx_cells
    i0, i1 = math.ceil(z.x0 / h - 1e-9) + 1, math.floor(z.x1 / h + 1e-9) - 1
    paths = rundir.snapshot_paths(run_dir)
    if not paths:
        raise CaseError("output.interval", case.output.interval, "a Dupuit dam check needs "
                        "snapshots (particles and grid)")
    length = z.x1 - z.x0
    sections = np.array([round((z.x0 + f * length) / h) * h for f in (0.25, 0.75)])
    # the weir's water leaves from beyond the dam (from its last cells if it ends at the
    # right wall, h2 = 0: that set-up has not been run)
    beyond = z.x1 if z.x1 < case.tank.width - 1e-9 * h else z.x1 - 2.0 * h
    times, tops, qm, qv, dens, weir, cross = [], [], [], [], [], [], []
    prev: tuple[float, np.ndarray, np.ndarray] | None = None
    for p in paths:
        if read_snapshot_time(p) <= 0.5 * case.time.end * (1 + 1e-9):
            continue
        snap = read_snapshot(p)
        t = snap["time"]
        parts, grid = snap["particles"], snap["grid"]
        if "u_face" not in grid or "x" not in parts:
            raise CaseError("output", "particles/grid", "a Dupuit dam check needs particle "
                            "and grid snapshots")
        gid, x = parts["gid"], parts["x"]
        if prev is None:
            weir.append(math.nan)
            cross.append([math.nan, math.nan])
        else:
            t_prev, gid_prev, x_prev = prev
            gone = ~np.isin(gid_prev, gid) & (x_prev > beyond)
            weir.append(float(np.sum(particle_volumes(case, gid_prev[gone]))) / (t - t_prev))
            _, ia, ib = np.intersect1d(gid_prev, gid, assume_unique=True, return_indices=True)
            vol = particle_volumes(case, gid[ib])
            xa, xb = x_prev[ia], x[ib]
            cross.append([float(np.sum(vol[(xa < xs) & (xb >= xs)])
                                - np.sum(vol[(xa >= xs) & (xb < xs)])) / (t - t_prev)
                          for xs in sections])
        prev = (t, gid, x)
        times.append(t)
        tops.append(water_top(x, parts["y"], h, nx, s, TOP_GAP_CELLS * h))
        q_mass, q_volume = face_line_fluxes(case, grid)
        qm.append(q_mass)
        qv.append(q_volume)
        cells = grid["mass"][:, i0:i1] / (grid["porosity"][:, i0:i1] * case.fluid.density * h * h)
        full = cells[cells > 0.9]  # the saturated cells (the surface's are partly filled)
        dens.append(float(full.mean()) if full.size else math.nan)
    if len(times) < 4:
        raise CaseError("output.interval", case.output.interval, "a Dupuit dam check needs "
                        "at least 4 snapshots after t = time.end / 2")
    return Seepage(case, np.array(times), np.array(tops), np.array(qm), np.array(qv),
                   np.array(dens), np.array(weir), sections, np.array(cross))


def dupuit_figures(sp: Seepage) -> dict[str, Any]:
    """The levels, discharges, Dupuit's q and the free surface of the window (module
    docstring); the two windows' and two sections' q for the consistency."""
    case = sp.case
    z = dam_zone(case)
    h, w = case.grid.cell_size, case.tank.width
    g = math.hypot(*case.physics.gravity)
    k_cond = g / z.linear
    length = z.x1 - z.x0
    xc = (np.arange(case.nx_cells) + 0.5) * h
    xf = np.arange(case.nx_cells + 1) * h
    up = (xc > h) & (xc < z.x0 - h)
    down = (xc > z.x1 + h) & (xc < w - h)
    inner = (xf > z.x0 + 1.5 * h) & (xf < z.x1 - 1.5 * h)
    half = sp.times <= 0.5 * (sp.times[0] + sp.times[-1]) + 1e-12
    top = np.nanmean(sp.tops, axis=0)
    h1 = float(np.mean(top[up]))
    h2 = float(np.mean(top[down])) if down.any() else 0.0
    q_d = k_cond * (h1 * h1 - h2 * h2) / (2.0 * length)
    # the discharge: the particles' water across the two sections (rows after the first)
    rows = np.all(np.isfinite(sp.crossing), axis=1)
    q_sec = [float(v) for v in np.mean(sp.crossing[rows], axis=0)]
    q = float(np.mean(q_sec))
    q_win = [float(np.mean(sp.crossing[rows & m])) for m in (half, ~half)]
    q_line = np.mean(sp.q_mass, axis=0)
    in_dam = (xc > z.x0) & (xc < z.x1)
    parabola = np.sqrt(np.clip(h1 * h1 - (h1 * h1 - h2 * h2) * (xc - z.x0) / length, 0.0, None))
    dev = top[in_dam] - parabola[in_dam]
    rms = float(np.sqrt(np.mean(dev * dev)))
    weir = sp.weir[np.isfinite(sp.weir)]
    levels_win = [(float(np.mean(np.nanmean(sp.tops[m], axis=0)[up])),
                   float(np.mean(np.nanmean(sp.tops[m], axis=0)[down])) if down.any() else 0.0)
                  for m in (half, ~half)]
    return {
        "window_s": [float(sp.times[0]), float(sp.times[-1])],
        "snapshots": int(sp.times.size),
        "K_m_s": k_cond, "L_m": length, "h1_m": h1, "h2_m": h2,
        "h1_windows_m": [a for a, _ in levels_win], "h2_windows_m": [b for _, b in levels_win],
        "q_dupuit_m2_s": q_d, "q_m2_s": q, "q_windows_m2_s": q_win,
        "section_x_m": [float(x) for x in sp.sections], "q_sections_m2_s": q_sec,
        "q_grid_m2_s": float(np.mean(q_line[inner])),
        "q_grid_sections_m2_s": [float(q_line[int(round(x / h))]) for x in sp.sections],
        "q_volume_m2_s": float(np.mean(np.mean(sp.q_volume, axis=0)[inner])),
        "q_weir_m2_s": float(np.mean(weir)) if weir.size else math.nan,
        "pore_density": float(np.nanmean(sp.pore_density)),
        "q_relative_error": (q - q_d) / q_d, "q_error": abs(q - q_d) / q_d,
        "window_difference": abs(q_win[1] - q_win[0]) / q,
        "section_difference": abs(q_sec[1] - q_sec[0]) / q,
        "surface_rms_m": rms, "surface_rms_over_h1": rms / h1,
        "outlet_top_m": float(top[in_dam][-1]),
        "x_m": xc.tolist(), "top_m": top.tolist(), "parabola_m": parabola.tolist(),
        "q_lines_m2_s": q_line.tolist(),
        "q_volume_lines_m2_s": np.mean(sp.q_volume, axis=0).tolist(),
    }


def plot_seepage(case: Case, f: dict[str, Any], out: Path) -> None:
    """The window's mean water top against Dupuit's parabola and the levels (top), and
    the mass and volume flux per face line against q_D (bottom): a PNG at `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    z = case.porous[0]
    x, top, par = (np.array(f[k]) * 1e3 for k in ("x_m", "top_m", "parabola_m"))
    in_dam = (x > z.x0 * 1e3) & (x < z.x1 * 1e3)
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True,
                                 gridspec_kw={"height_ratios": [3, 2]})
    ax.add_patch(Rectangle((z.x0 * 1e3, 0.0), (z.x1 - z.x0) * 1e3, case.tank.height * 1e3,
                           color="tan", alpha=0.3, lw=0, label=f"porous dam (n = {z.porosity:g})"))
    ax.plot(x, top, "o-", ms=2.5, lw=0.8, color="tab:blue", label="water top (particles, mean)")
    ax.plot(x[in_dam], par[in_dam], "k--", lw=1.2, label="Dupuit parabola (measured h1, h2)")
    ax.axhline(f["h1_m"] * 1e3, xmax=z.x0 / case.tank.width, color="tab:red", lw=0.8)
    if f["h2_m"] > 0:
        ax.axhline(f["h2_m"] * 1e3, xmin=z.x1 / case.tank.width, color="tab:red", lw=0.8,
                   label="measured levels h1, h2")
    ax.set_ylim(0.0, max(1.25 * f["h1_m"] * 1e3, float(np.nanmax(top)) + 5.0))
    ax.set_ylabel("y (mm)")
    ax.set_title(f"Dupuit dam, h = {case.grid.cell_size * 1e3:g} mm: surface RMS "
                 f"{f['surface_rms_m'] * 1e3:.2f} mm, q {f['q_relative_error']:+.1%} "
                 "from q_D", fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    xf = np.arange(len(f["q_lines_m2_s"])) * case.grid.cell_size * 1e3
    q_d = f["q_dupuit_m2_s"]
    bx.plot(xf, np.array(f["q_lines_m2_s"]) / q_d, ".-", lw=0.8,
            label="mass flux / rho of the grid")
    bx.plot(xf, np.array(f["q_volume_lines_m2_s"]) / q_d, ".-", lw=0.8,
            label="volume (Darcy) flux of the grid")
    bx.axhline(1.0, color="k", ls="--", lw=1.0, label="q_D = K (h1^2 - h2^2) / (2 L)")
    bx.axhspan(1 - DUPUIT_TOLERANCE, 1 + DUPUIT_TOLERANCE, color="grey", alpha=0.15, lw=0)
    for xs in f["section_x_m"]:
        bx.axvline(xs * 1e3, color="grey", lw=0.6, ls=":")
    bx.plot(np.array(f["section_x_m"]) * 1e3, np.array(f["q_sections_m2_s"]) / q_d,
            "ks", ms=5, mfc="none", label="particles across the sections")
    bx.set_xlim(0.0, case.tank.width * 1e3)
    bx.set_ylim(0.0, 1.3)
    bx.set_xlabel("x (mm)")
    bx.set_ylabel("flux per face line / q_D")
    bx.legend(fontsize=8, loc="lower center")
    bx.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
