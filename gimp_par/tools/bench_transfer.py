"""Single-core benchmark of the uGIMP P2G and G2P kernels (no MPI).

    python -m gimp_par.bench_transfer --particles 1000000 [--reps 5] [--json out.json]

Builds a square block of N particles (1 per cell, l = h/2, lightly jittered, sorted by
cell) on one local ghosted grid (ghost width 2), warms up the JIT, then times P2G and
G2P (kernel calls only; zeroing of the accumulation array is not timed) and reports
the best and median cost per particle per step in microseconds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from gimp_par.kernels import gimp as gk


def build(n_particles: int, h: float = 1.0e-3, jitter: float = 0.1, seed: int = 0,
          gw: int = 2):
    side = max(1, int(round(math.sqrt(n_particles))))
    nxc = nyc = side + 2  # one empty cell around the block
    n = side * side
    l = 0.5 * h
    rng = np.random.default_rng(seed)
    ii, jj = np.meshgrid(np.arange(side) + 1, np.arange(side) + 1)  # j-major order
    x = (ii.ravel() + 0.5 + jitter * rng.uniform(-1, 1, n)) * h
    y = (jj.ravel() + 0.5 + jitter * rng.uniform(-1, 1, n)) * h
    key = np.empty(n, np.int64)
    gk.sort_key(x, y, n, h, nxc, key)
    order = np.argsort(key, kind="stable")
    x = np.ascontiguousarray(x[order])
    y = np.ascontiguousarray(y[order])
    u = rng.standard_normal(n)
    v = rng.standard_normal(n)
    mass = np.full(n, 1000.0 * h * h)
    gi0 = gj0 = -gw
    gnx, gny = nxc + 1 + 2 * gw, nyc + 1 + 2 * gw
    acc = np.zeros((gny, gnx, gk.N_P2G_FIELDS))
    state = np.zeros((gny, gnx, gk.N_STATE_FIELDS))
    state[..., gk.S_UOLD] = rng.standard_normal((gny, gnx))
    state[..., gk.S_UNEW] = rng.standard_normal((gny, gnx))
    state[..., gk.S_VOLD] = rng.standard_normal((gny, gnx))
    state[..., gk.S_VNEW] = rng.standard_normal((gny, gnx))
    state[..., gk.S_UW] = 1.0
    state[..., gk.S_VW] = 1.0
    return dict(x=x, y=y, u=u, v=v, mass=mass, n=n, h=h, l=l, gi0=gi0, gj0=gj0,
                nxc=nxc, nyc=nyc, acc=acc, state=state, gnx=gnx, gny=gny)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--alpha", type=float, default=0.9)
    ap.add_argument("--json", default=None, help="write the results to this file")
    a = ap.parse_args(argv)

    t0 = time.perf_counter()
    d = build(a.particles)
    n = d["n"]
    out_u = np.empty(n)
    out_v = np.empty(n)
    t_build = time.perf_counter() - t0

    def run_p2g(k):
        d["acc"][...] = 0.0
        t = time.perf_counter()
        bad = gk.p2g(d["x"][:k], d["y"][:k], d["u"][:k], d["v"][:k], d["mass"][:k], k,
                     d["h"], d["l"], d["gi0"], d["gj0"], d["nxc"], d["nyc"], d["acc"])
        return time.perf_counter() - t, bad

    def run_g2p(k):
        t = time.perf_counter()
        bad = gk.g2p(d["x"][:k], d["y"][:k], d["u"][:k], d["v"][:k], k, d["h"], d["l"],
                     d["gi0"], d["gj0"], d["nxc"], d["nyc"], d["state"], a.alpha,
                     out_u[:k], out_v[:k])
        return time.perf_counter() - t, bad

    t0 = time.perf_counter()
    run_p2g(min(n, 100))  # JIT warm-up (or cache load)
    run_g2p(min(n, 100))
    t_jit = time.perf_counter() - t0

    tp, tg = [], []
    bad = 0
    for _ in range(a.reps):
        t, b = run_p2g(n)
        tp.append(t)
        bad += b
        t, b = run_g2p(n)
        tg.append(t)
        bad += b
    if bad:
        print(f"error: {bad} out-of-array contributions", file=sys.stderr)
        return 1
    # sanity: mass conservation
    m_tot = d["mass"].sum()
    acc = d["acc"]
    for f in (gk.F_MU, gk.F_MV, gk.F_MC):
        rel = abs(acc[..., f].sum() - m_tot) / m_tot
        if rel > 1e-10:
            print(f"error: mass field {f} not conserved (rel {rel:.2e})", file=sys.stderr)
            return 1

    us = 1e6 / n
    res = {
        "particles": n,
        "grid_cells": [d["nxc"], d["nyc"]],
        "local_array": [d["gny"], d["gnx"]],
        "reps": a.reps,
        "p2g_us_per_particle": min(tp) * us,
        "g2p_us_per_particle": min(tg) * us,
        "total_us_per_particle": (min(tp) + min(tg)) * us,
        "p2g_us_per_particle_median": float(np.median(tp)) * us,
        "g2p_us_per_particle_median": float(np.median(tg)) * us,
        "total_us_per_particle_median": float(np.median(tp) + np.median(tg)) * us,
        "jit_warmup_s": t_jit,
        "build_s": t_build,
        "target_total_us_per_particle": 0.2,
    }
    print(f"particles {n}, grid {d['nxc']} x {d['nyc']} cells "
          f"(local array {d['gny']} x {d['gnx']}), reps {a.reps}, "
          f"JIT warm-up {t_jit:.2f} s")
    print(f"P2G   {res['p2g_us_per_particle']:.4f} us/particle/step "
          f"(median {res['p2g_us_per_particle_median']:.4f})")
    print(f"G2P   {res['g2p_us_per_particle']:.4f} us/particle/step "
          f"(median {res['g2p_us_per_particle_median']:.4f})")
    print(f"total {res['total_us_per_particle']:.4f} us/particle/step "
          f"(median {res['total_us_per_particle_median']:.4f}; target <= 0.2)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
