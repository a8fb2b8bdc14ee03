"""Presets: measured speed/accuracy trade-offs (docs/study.md), by name.

`preset = "..."` in a case names one; case.py fills the keys it supplies where the case
leaves them out, before validation.
"""

from __future__ import annotations

from dataclasses import dataclass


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
# default scheme "rate" with its affine P2G (docs/convergence.md, docs/study.md "Presets",
# 2026-12-18): 0.4 s of the Martin & Moyce dam break on 1 rank with a pressure band of 4;
# errors against Martin & Moyce
# (front with the +0.175 gate-lag shift; residual height for tau <= 2 and tau <= 3) and
# against the a/h = 160 run (front / height).
PRESETS: dict[str, Preset] = {
    "fast": Preset(20, 1.0, 0.05, 0.9, 0.1, "1.0 s wall; front 3.2%, height 1.4% / 3.8%; "
                   "vs a/h 160: 1.8% / 3.3%"),
    "balanced": Preset(40, 1.0, 0.05, 0.9, 0.1, "4.0 s wall; front 4.0%, height 1.3% / 2.7%; "
                       "vs a/h 160: 0.9% / 1.7%"),
    "accurate": Preset(80, 0.5, 0.05, 0.9, 0.1, "52 s wall; front 4.6%, height 1.4% / 2.1%; "
                       "vs a/h 160: 0.3% / 0.6%"),
}

