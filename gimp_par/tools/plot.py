"""Pictures of a run: its particles coloured by pressure or speed, and the front against
the data (the paper's Fig. 1 and 2).

    python -m gimp_par.plot RUN [--field pressure|speed] [--times T,T,...] [--out DIR]
                                [--pixels N] [--vmin V] [--vmax V] [--fps N]
                                [--format auto|gif|mp4] [--no-animation] [--partial]

Writes into DIR (default RUN/plots): `frame_<field>_t<time>.png` at the chosen times (the
nearest snapshot to each; default 6 evenly spaced snapshots), `<field>.gif` (or `.mp4`
where ffmpeg exists) of every snapshot, and for a Martin & Moyce dam break the front and
the residual height against the data (`front.png`, `height.png`, `clustering.png`, drawn
by gimp_par.tools.validate). Prints the path of each file it writes.

Headless (Agg), one process, from the HDF5 snapshots. The particles are rasterised, not
scattered: each one covers the k x k pixels of its spacing's square, and a pixel shows
the mean of the particles over it (white where there are none), so a frame of 1 M
particles takes a fraction of a second. One colour scale for every frame of a call: the
range of the field over the chosen frames, or --vmin/--vmax.

A run that failed, was stopped or did not reach its end is refused (exit 2, one line);
`--partial` plots the snapshots it wrote.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from time import perf_counter
from typing import Any

import numpy as np

from gimp_par.config.model import Case
from gimp_par.run import rundir
from gimp_par.run.output import read_snapshot, read_snapshot_time
from gimp_par.tools import validate

FIELDS = {"pressure": ("pressure", "Pa"), "speed": ("speed", "m/s")}  # name -> label, unit
MAX_SPLAT = 32  # the widest square (pixels) a particle covers
DEFAULT_FRAMES = 6


def field_values(particles: dict[str, np.ndarray], field: str) -> np.ndarray:
    """The particles' `field`: pressure p (Pa) or speed |(u, v)| (m/s)."""
    if field == "pressure":
        return np.asarray(particles["p"], dtype=np.float64)
    if field == "speed":
        return np.hypot(particles["u"], particles["v"])
    raise ValueError(f"unknown field {field!r} (one of {', '.join(FIELDS)})")


@dataclass(frozen=True)
class Raster:
    """An image of the tank: ny x nx square pixels of side `pixel` (m), (0, 0) at the
    tank's lower-left corner; each particle covers k x k pixels."""

    nx: int
    ny: int
    pixel: float
    k: int

    @classmethod
    def of_tank(cls, width: float, height: float, spacing: float, pixels: int) -> Raster:
        """About `pixels` across a tank of `width` x `height` (m); k = the particle
        spacing (m) in pixels, 1 to MAX_SPLAT."""
        if pixels < 1:
            raise ValueError(f"pixels must be >= 1, got {pixels}")
        pixel = width / pixels
        k = min(MAX_SPLAT, max(1, round(spacing / pixel)))
        return cls(pixels, max(1, math.ceil(height / pixel - 1e-9)), pixel, k)


def splat(x: np.ndarray, y: np.ndarray, values: np.ndarray, raster: Raster) -> np.ndarray:
    """Mean of `values` over the particles at (x, y) (m) covering each pixel, (ny, nx),
    row 0 at the bottom; nan where no particle is. A particle covers the k x k pixels
    nearest its centre (columns floor(x / pixel - (k - 1) / 2) + 0 .. k - 1); those
    outside the image are dropped, as are particles with a non-finite value.

    One np.bincount per image at the first pixel of each square, then a k-wide box sum
    along each axis: O(particles + k pixels), not O(k^2 particles)."""
    nx, ny, k = raster.nx, raster.ny, raster.k
    x, y, values = (np.asarray(a, dtype=np.float64) for a in (x, y, values))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(values)
    shift = (k - 1) / 2
    # the first column/row of each square, offset by k - 1 so the padded base is >= 0
    bi = np.floor(x[ok] / raster.pixel - shift).astype(np.int64) + (k - 1)
    bj = np.floor(y[ok] / raster.pixel - shift).astype(np.int64) + (k - 1)
    wx, wy = nx + k - 1, ny + k - 1
    inside = (bi >= 0) & (bi < wx) & (bj >= 0) & (bj < wy)
    flat = bj[inside] * wx + bi[inside]
    total = np.bincount(flat, weights=values[ok][inside], minlength=wx * wy).reshape(wy, wx)
    count = np.bincount(flat, minlength=wx * wy).reshape(wy, wx)
    total, count = _box(_box(total, k, 1), k, 0), _box(_box(count, k, 1), k, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _box(a: np.ndarray, k: int, axis: int) -> np.ndarray:
    """out[i] = a[i] + ... + a[i + k - 1] along `axis` (length shrinks by k - 1)."""
    n = a.shape[axis] - (k - 1)
    take = (lambda m: a[m:m + n]) if axis == 0 else (lambda m: a[:, m:m + n])
    out = take(0).copy()
    for m in range(1, k):
        out += take(m)
    return out


def nearest_snapshots(times: list[float], wanted: list[float] | None,
                      n_default: int = DEFAULT_FRAMES) -> list[int]:
    """Indices into `times` (s): the nearest snapshot to each wanted time (s), each once,
    in time order; without `wanted`, n_default evenly spaced ones (first and last)."""
    if not times:
        return []
    if wanted is None:
        picks = np.linspace(0, len(times) - 1, min(n_default, len(times))).round()
        return sorted({int(i) for i in picks})
    return sorted({min(range(len(times)), key=lambda i, w=w: abs(times[i] - w))
                   for w in wanted})


def field_range(frames: list[np.ndarray]) -> tuple[float, float]:
    """(min, max) of the finite values over all frames' particles (0, 1 if none)."""
    finite = [v[np.isfinite(v)] for v in frames]
    finite = [v for v in finite if v.size]
    if not finite:
        return 0.0, 1.0
    return min(float(v.min()) for v in finite), max(float(v.max()) for v in finite)


class Painter:
    """One figure of the tank: the raster image, its colour bar, the walls (dashed where
    open) and obstacles; `show` puts a frame in it."""

    def __init__(self, case: Case, raster: Raster, field: str, vmin: float, vmax: float,
                 pixels: int) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize
        from matplotlib.patches import Polygon, Rectangle

        w, h = case.tank.width, case.tank.height
        self.dpi = 100
        width_in = max(4.0, 1.3 * pixels / self.dpi)  # the tank gets about `pixels` across
        self.fig, self.ax = plt.subplots(
            figsize=(width_in, max(2.0, width_in * h / w / 1.15 + 0.6)), dpi=self.dpi)
        # coloured here, once per frame (empty pixels transparent): matplotlib then only
        # resamples RGBA bytes, half the time of drawing a masked float image
        self.cmap = plt.get_cmap("viridis").with_extremes(bad=(1.0, 1.0, 1.0, 0.0))
        self.norm = Normalize(vmin, vmax)
        extent = (0.0, raster.nx * raster.pixel, 0.0, raster.ny * raster.pixel)
        self.image = self.ax.imshow(np.zeros((raster.ny, raster.nx, 4), np.uint8),
                                    origin="lower", extent=extent, interpolation="nearest")
        label, unit = FIELDS[field]
        self.fig.colorbar(ScalarMappable(self.norm, self.cmap), ax=self.ax, fraction=0.04,
                          pad=0.02, label=f"{label} ({unit})")
        walls = case.tank.walls
        for side, (xs, ys) in {"left": ((0, 0), (0, h)), "right": ((w, w), (0, h)),
                               "bottom": ((0, w), (0, 0)), "top": ((0, w), (h, h))}.items():
            is_open = getattr(walls, side) == "open"
            self.ax.plot(xs, ys, color="0.5" if is_open else "k", lw=0.8 if is_open else 1.5,
                         ls="--" if is_open else "-", clip_on=False)
        for ob in case.obstacles:
            self.ax.add_patch(Rectangle((ob.x0, ob.y0), ob.x1 - ob.x0, ob.y1 - ob.y0,
                                        color="0.6", zorder=3))
        for z in case.porous:  # shaded over the particles, outlined
            corners = z.polygon or ((z.x0, z.y0), (z.x1, z.y0), (z.x1, z.y1), (z.x0, z.y1))
            self.ax.add_patch(Polygon(corners, closed=True, facecolor="tan", alpha=0.3,
                                      edgecolor="saddlebrown", lw=0.8, zorder=2))
        self.ax.set(xlim=(0, w), ylim=(0, h), xlabel="x (m)", ylabel="y (m)", aspect="equal")
        self.ax.spines[:].set_visible(False)  # the walls are the outline
        self.title = self.ax.set_title("")
        self.label = label
        self.fig.tight_layout()

    def show(self, image: np.ndarray, time: float) -> None:
        """Draw `image` (ny, nx; nan = empty) as the frame at `time` (s)."""
        self.image.set_data(self.cmap(self.norm(np.ma.masked_invalid(image)), bytes=True))
        self.title.set_text(f"t = {time:.3f} s: particle {self.label}")

    def close(self) -> None:
        import matplotlib.pyplot as plt

        plt.close(self.fig)


@dataclass
class Plots:
    """What plot_run wrote: the files (in order), the colour scale (vmin, vmax) in the
    field's unit, and the wall time (s) of the animation (0 if none)."""

    files: list[Path]
    scale: tuple[float, float]
    animation_s: float = 0.0


def plot_run(run_dir: Path, out: Path | None = None, field: str = "pressure",
             times: list[float] | None = None, pixels: int = 800, vmin: float | None = None,
             vmax: float | None = None, animation: str = "auto", fps: float = 8.0,
             partial: bool = False) -> Plots:
    """Write the frames, the animation (`animation`: auto = mp4 where ffmpeg exists,
    else gif; gif; mp4; none) and the dam-break comparison of a run into `out` (default
    RUN/plots). RunDirError if it has no snapshots with particles, or (unless `partial`)
    did not run to its end; ValueError for mp4 without ffmpeg."""
    if animation == "mp4" and not shutil.which("ffmpeg"):
        raise ValueError("an mp4 animation needs ffmpeg on the PATH")
    run_dir = Path(run_dir)
    if not partial:
        try:
            rundir.require_finished(run_dir)
        except rundir.RunDirError as e:
            n = len(rundir.snapshot_paths(run_dir))
            if n == 0:
                raise
            raise rundir.RunDirError(f"{e}; --partial plots the {n} snapshot(s) it wrote",
                                     e.why) from None
    case = rundir.read_case(run_dir)
    snaps = rundir.snapshot_paths(run_dir)
    if not snaps:
        raise rundir.RunDirError(f"{run_dir}: no snapshots to plot (output.interval = 0?)")
    out = Path(out) if out is not None else run_dir / "plots"
    out.mkdir(parents=True, exist_ok=True)
    raster = Raster.of_tank(case.tank.width, case.tank.height, case.particles.spacing, pixels)

    def load(path: Path) -> tuple[float, np.ndarray, np.ndarray]:
        d = read_snapshot(path, grid=False)
        p = d["particles"]
        if "x" not in p:
            raise rundir.RunDirError(f"{path}: the snapshot holds no particles "
                                     "(output.particles = false)")
        values = field_values(p, field)
        return d["time"], values, splat(p["x"], p["y"], values, raster)

    chosen = nearest_snapshots([read_snapshot_time(s) for s in snaps], times)
    frames = {i: load(snaps[i]) for i in chosen}
    lo, hi = field_range([v for _, v, _ in frames.values()])
    scale = (lo if vmin is None else vmin, hi if vmax is None else vmax)
    if not scale[1] > scale[0]:
        scale = (scale[0], scale[0] + 1.0)
    painter = Painter(case, raster, field, *scale, pixels)
    files: list[Path] = []
    try:
        for t, _, image in frames.values():
            painter.show(image, t)
            files.append(out / f"frame_{field}_t{t:.4f}.png")
            painter.fig.savefig(files[-1], dpi=painter.dpi)
        t0 = perf_counter()
        anim = _write_animation(painter, snaps, frames, load, out / field, animation, fps)
        elapsed = perf_counter() - t0 if anim else 0.0
        files += [anim] if anim else []
    finally:
        painter.close()
    geo = validate.dam_break_geometry(run_dir)
    if geo is not None:
        files += [out / n for n in validate.plots(run_dir, out, geo, partial=partial,
                                                  fields=False)]
    return Plots(files, scale, elapsed)


def _write_animation(painter: Painter, snaps: list[Path], frames: dict[int, Any],
                     load: Callable[[Path], Any], stem: Path, kind: str, fps: float) -> Path | None:
    """Every snapshot as a frame of `stem`.gif or .mp4 (kind auto/gif/mp4/none)."""
    if kind == "none":
        return None
    from matplotlib import animation

    if kind == "auto":
        kind = "mp4" if shutil.which("ffmpeg") else "gif"
    if kind == "mp4":
        writer: Any = animation.FFMpegWriter(fps=fps)
    else:
        writer = animation.PillowWriter(fps=fps)
    path = stem.with_suffix(f".{kind}")
    with writer.saving(painter.fig, str(path), dpi=painter.dpi):
        for i, snap in enumerate(snaps):
            t, _, image = frames[i] if i in frames else load(snap)
            painter.show(image, t)
            writer.grab_frame()
    return path


def _times(text: str) -> list[float]:
    """--times: comma-separated times (s)."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of times: {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    """Command line: write the pictures of a run; 0, or 2 with one line why not."""
    ap = argparse.ArgumentParser(prog="python -m gimp_par.plot",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--field", choices=sorted(FIELDS), default="pressure",
                    help="pressure p (Pa) or speed |u| (m/s)")
    ap.add_argument("--times", type=_times, default=None, metavar="T,T,...",
                    help="times of the PNG frames (s), the nearest snapshot each "
                         f"(default {DEFAULT_FRAMES} evenly spaced)")
    ap.add_argument("--out", type=Path, default=None, help="directory (default RUN/plots)")
    ap.add_argument("--pixels", type=int, default=800, help="image width across the tank")
    ap.add_argument("--vmin", type=float, default=None, help="colour scale bottom")
    ap.add_argument("--vmax", type=float, default=None, help="colour scale top")
    ap.add_argument("--fps", type=float, default=8.0, help="animation frames per second")
    ap.add_argument("--format", choices=("auto", "gif", "mp4"), default="auto",
                    help="animation: auto = mp4 where ffmpeg exists, else gif")
    ap.add_argument("--no-animation", action="store_true")
    ap.add_argument("--partial", action="store_true",
                    help="plot the snapshots of a run that failed or stopped")
    args = ap.parse_args(argv)
    if args.pixels < 1:
        ap.error("--pixels must be >= 1")
    if args.format == "mp4" and not args.no_animation and not shutil.which("ffmpeg"):
        ap.error("--format mp4 needs ffmpeg on the PATH")
    try:
        result = plot_run(args.run_dir, args.out, args.field, args.times, args.pixels,
                          args.vmin, args.vmax, "none" if args.no_animation else args.format,
                          args.fps, args.partial)
    except rundir.RunDirError as e:
        print(f"gimp_par.plot: error: {e}", file=sys.stderr)
        return 2
    for path in result.files:
        print(path)
    return 0
