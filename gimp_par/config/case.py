"""Case files: TOML text -> validated, frozen `Case` (the public entry points).

`parse_case` and `load_case` read the TOML, apply `--set` overrides (`apply_overrides`)
and a preset (presets.py), check every key against the schema (schema.py), then the
rules across keys while building the `Case` (model.py). `main` is `python -m
gimp_par.case`: validate a case, or print the reference (`--doc`, schema_doc.py).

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
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gimp_par.config.footprint import footprint
from gimp_par.config.model import (
    PETSC_PREFIX,
    POROUS_CLOSURES,
    POROUS_COEFFICIENTS,
    SIDES,
    Block,
    Case,
    Fluid,
    GridSpec,
    Method,
    Obstacle,
    OutputSpec,
    ParallelSpec,
    ParticleSpec,
    Physics,
    PorousZone,
    Port,
    PressureSpec,
    Probe,
    Tank,
    TimeSpec,
    Walls,
    viscous_limit,
)
from gimp_par.config.presets import PRESETS
from gimp_par.config.pressure_solvers import AUTO, SOLVERS
from gimp_par.config.schema import FLOAT, MISSING, TABLES, is_number, lookup, validate
from gimp_par.config.schema_doc import schema_markdown
from gimp_par.errors import EXIT_BAD_INPUT, CaseError

# --------------------------------------------------------------------------------------
# The build: checks across keys, then the dataclasses of model.py
# --------------------------------------------------------------------------------------


def _int_ratio(a: float, b: float) -> int | None:
    """round(a / b) if a / b is an integer to 1e-9 relative, else None."""
    r = a / b
    n = round(r)
    return n if n >= 1 and abs(r - n) <= 1e-9 * r else None


Point = tuple[float, float]


def _signed_area(pts: Sequence[Point]) -> float:
    """The shoelace area (m^2) of a polygon: positive if its vertices run
    counter-clockwise."""
    return 0.5 * sum(x0 * y1 - x1 * y0
                     for (x0, y0), (x1, y1) in zip(pts, [*pts[1:], pts[0]], strict=True))


def _clip_convex(subject: Sequence[Point], clip: Sequence[Point]) -> list[Point]:
    """The part of the polygon `subject` inside the convex counter-clockwise polygon
    `clip` (Sutherland-Hodgman)."""
    out = list(subject)
    for (ax, ay), (bx, by) in zip(clip, [*clip[1:], clip[0]], strict=True):
        if not out:
            break
        pts, out = out, []

        def side(p: Point, ax: float = ax, ay: float = ay, bx: float = bx,
                 by: float = by) -> float:
            return (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax)

        for p, q in zip(pts, [*pts[1:], pts[0]], strict=True):
            sp, sq = side(p), side(q)
            if sp >= 0.0:
                out.append(p)
            if (sp >= 0.0) != (sq >= 0.0):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _rectangle(x0: float, x1: float, y0: float, y1: float) -> list[Point]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def _zone_shape(z: dict[str, Any], where: str, width: float, height: float, tol: float
                ) -> tuple[tuple[float, float, float, float], tuple[Point, ...]]:
    """A [[porous]] zone's bounding rectangle (x0, x1, y0, y1) and its polygon
    (counter-clockwise; () for a rectangle), checked: x and y, or a convex polygon of
    positive area, inside the tank `width` x `height` (m, to `tol`)."""
    poly, xr, yr = z.get("polygon"), z.get("x"), z.get("y")
    if poly is not None:
        if xr is not None or yr is not None:
            raise CaseError(f"{where}.polygon", [list(p) for p in poly],
                            "give either polygon or x and y (a rectangle), not both")
        pts = list(poly)
        area = _signed_area(pts)
        flipped = area < 0.0  # clockwise as given: the kernels take counter-clockwise
        if flipped:
            pts.reverse()
            area = -area
        xs, ys = [p[0] for p in pts], [p[1] for p in pts]
        size = max(max(xs) - min(xs), max(ys) - min(ys))
        shown = [list(p) for p in poly]
        if area <= tol * size:
            raise CaseError(f"{where}.polygon", shown, "must have a positive area (its "
                            "vertices lie on a line)")
        turning = 0.0  # rad: 2 pi for a convex polygon, more if its sides cross
        for k in range(len(pts)):
            (ax, ay), (bx, by), (cx, cy) = pts[k - 1], pts[k], pts[(k + 1) % len(pts)]
            cross = (bx - ax) * (cy - by) - (by - ay) * (cx - bx)
            if cross < -tol * size:
                vertex = (len(pts) - 1 - k if flipped else k) + 1
                raise CaseError(f"{where}.polygon", shown, "must be convex (it turns the "
                                f"other way at vertex {vertex}); split a concave zone into "
                                "convex ones")
            turning += math.atan2(cross, (bx - ax) * (cx - bx) + (by - ay) * (cy - by))
        if turning > 2.0 * math.pi + 1e-6:
            raise CaseError(f"{where}.polygon", shown, "must be convex (its sides cross: it "
                            f"winds {turning / (2.0 * math.pi):.0f} times round); list the "
                            "vertices in order round the zone")
        for k, (x, y) in enumerate(poly):
            if not (-tol <= x <= width + tol and -tol <= y <= height + tol):
                raise CaseError(f"{where}.polygon", shown, f"vertex {k + 1} ({x!r}, {y!r}) "
                                f"must lie inside the tank, 0 <= x <= tank.width = {width!r}, "
                                f"0 <= y <= tank.height = {height!r}")
        return (min(xs), max(xs), min(ys), max(ys)), tuple(pts)
    if xr is None or yr is None:
        raise CaseError(where, {k: v for k, v in (("x", xr), ("y", yr)) if v is not None},
                        "needs x and y (a rectangle) or polygon (its vertices)")
    (x0, x1), (y0, y1) = xr, yr
    for axis, lo, hi, size, name in (("x", x0, x1, width, "width"),
                                     ("y", y0, y1, height, "height")):
        if lo < -tol or hi > size + tol:
            raise CaseError(f"{where}.{axis}", [lo, hi], "must lie inside the tank, "
                            f"0 <= {axis}0 < {axis}1 <= tank.{name} = {size!r}")
    return (x0, x1, y0, y1), ()


def _porous_zones(zones: list[dict[str, Any]], width: float, height: float, tol: float,
                  obstacles: Sequence[Obstacle], rho: float,
                  mu: float) -> tuple[PorousZone, ...]:
    """The [[porous]] zones, checked across keys: inside the tank `width` x `height` (m,
    to `tol`), no overlap with each other or an obstacle, the coefficient keys of their
    closure and the fluid's viscosity mu (Pa s, density rho kg/m^3) that every closure's
    linear term needs; then their resistance coefficients (model.POROUS_CLOSURES)."""
    out: list[PorousZone] = []
    nu = mu / rho
    for i, z in enumerate(zones):
        where = f"porous[{i}]"
        (x0, x1, y0, y1), polygon = _zone_shape(z, where, width, height, tol)
        shown: object = ({"polygon": [list(p) for p in z["polygon"]]} if polygon
                         else {"x": [x0, x1], "y": [y0, y1]})
        others = [(f"porous[{j}]", o.x0, o.x1, o.y0, o.y1, o.polygon)
                  for j, o in enumerate(out)]
        others += [(f"obstacles[{j}]", o.x0, o.x1, o.y0, o.y1, ())
                   for j, o in enumerate(obstacles)]
        for other, ox0, ox1, oy0, oy1, opoly in others:
            if not (min(x1, ox1) - max(x0, ox0) > tol and min(y1, oy1) - max(y0, oy0) > tol):
                continue
            if polygon or opoly:  # the bounding boxes overlap: the shapes themselves?
                common = _clip_convex(polygon or _rectangle(x0, x1, y0, y1),
                                      opoly or _rectangle(ox0, ox1, oy0, oy1))
                if len(common) < 3 or _signed_area(common) <= tol * max(x1 - x0, y1 - y0):
                    continue
            what = (f"its polygon {[list(p) for p in opoly]}" if opoly else
                    f"x = [{ox0!r}, {ox1!r}], y = [{oy0!r}, {oy1!r}]")
            raise CaseError(where, shown, f"overlaps {other} ({what}) with positive area")
        closure = POROUS_CLOSURES[str(z["closure"])]
        given = {k: float(z[k]) for k in POROUS_COEFFICIENTS if z[k] is not None}
        optional = ", ".join(k for k, _ in closure.optional)
        takes = ", ".join(closure.required) + (f" and optionally {optional}" if optional
                                                else "")
        for k, value in given.items():
            if k not in closure.keys:
                raise CaseError(f"{where}.{k}", value, f'not a coefficient of closure '
                                f'"{closure.name}", which takes {takes}')
        for k in closure.required:
            if k not in given:
                raise CaseError(f"{where}.{k}", MISSING, f'closure "{closure.name}" needs '
                                + ", ".join(closure.required)
                                + (f" (optionally {optional})" if optional else ""))
        if mu == 0.0:
            raise CaseError(f"{where}.closure", closure.name, "the closure needs the "
                            "fluid's viscosity (nu = fluid.viscosity / fluid.density in its "
                            "linear term), but fluid.viscosity = 0 (not modelled): give it, "
                            "e.g. fluid.viscosity = 1.0e-3 (water, Pa s), which also models "
                            "the viscous term")
        n = float(z["porosity"])
        try:
            coefficients = closure.coefficients(n, nu, dict(closure.optional) | given)
        except (OverflowError, ZeroDivisionError):
            coefficients = (math.inf,) * 3
        if not all(math.isfinite(c) for c in coefficients):
            raise CaseError(where, {"porosity": n, **given}, f'the resistance coefficients '
                            f'of closure "{closure.name}" overflow (linear, quadratic, '
                            "added_mass must be finite floats): check these values")
        linear, quadratic, added_mass = coefficients
        out.append(PorousZone(x0, x1, y0, y1, n, closure.name, linear, quadratic, added_mass,
                              given.get("d50", 0.0), polygon))
    return tuple(out)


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
        if mu > 0.0 and dt > viscous_limit(h, rho, mu):
            limit = viscous_limit(h, rho, mu)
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

    porous = _porous_zones(v.get("porous", []), width, height, tol, obstacles, rho, mu)
    base = v["method.sph_velocity_base"]
    if porous and base != "grid":
        # v_SPH = v + dt (g - grad p / rho) would carry the particle past the drag
        raise CaseError("method.sph_velocity_base", base, 'porous zones need "grid" (the '
                        "SPH velocity then starts from the grid's, which holds the drag)")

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
            for k in TABLES["method"].keys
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
        porous=porous,
        parallel=ParallelSpec(str(v["parallel.load_balance"]),
                              float(v["parallel.particle_cost"])),
        source=source,
        source_text=text,
        overrides=overrides,
    )


# --------------------------------------------------------------------------------------
# Loading: TOML text, `--set` overrides, presets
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
    blocks = lookup(data, "fluid.blocks")
    sizes = []
    if not isinstance(blocks, list) or not blocks:
        return None
    for b in blocks:
        if not isinstance(b, dict):
            return None
        for axis in ("x", "y"):
            r = b.get(axis)
            if not (isinstance(r, list) and len(r) == 2 and all(is_number(c) for c in r)):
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
        if thinnest is not None and is_number(width) and width > 0:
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
        case = _build(validate(data, source), source, text, ov)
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
# The command: python -m gimp_par.case
# --------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """`--doc`: print the schema reference; `CASE [--set K=V ...]`: validate a case."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m gimp_par.case", description=main.__doc__)
    p.add_argument("--doc", action="store_true", help="print docs/case_schema.md")
    p.add_argument("case", nargs="?", help="case file to validate")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--ranks", type=int, default=1,
                   help="ranks for the memory estimate (default 1)")
    args = p.parse_args(argv)
    if args.ranks < 1:
        p.error(f"--ranks {args.ranks}: must be >= 1")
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
          f"{case.n_particles} particles; memory {footprint(case, args.ranks).summary()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
