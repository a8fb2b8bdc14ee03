"""Run health: the limits a run is judged by and the layout of the per-step health check.

Owned here so that the simulation (which stops a run), the study (which classifies a
finished one) and the benchmark (which flags an unstable measurement) apply the same
rule. Pure Python, no MPI: `Simulation.check_health` does the all-reduce.
"""

from __future__ import annotations

from enum import IntEnum

# A run stops (reason energy_growth) when the total energy KE + PE rises above its initial
# value by more than this fraction of the energy scale max(|E0|, largest KE so far): no
# scene has an energy source yet, so growth means a numerical instability (measured: the
# coarse dam break at CFL 3 gains 8.9%; every stable run loses energy).
ENERGY_GROWTH_LIMIT = 0.05
# the energy scale's floor (J per unit depth): a still, empty or zero-energy run divides by it
ENERGY_SCALE_FLOOR = 1e-300


class HealthSlot(IntEnum):
    """The slots of the per-step health all-reduce (MPI.MAX over ranks, float64)."""

    MAX_SPEED = 0  # fastest particle (m/s); 0 if not finite
    NON_FINITE = 1  # 1 if a particle's position or velocity is not finite
    ESCAPED = 2  # particles that moved beyond the neighbouring subdomain in one step
    GHOST_WIDTH = 3  # transfers that reached beyond the ghost layer
    STOP_SIGNAL = 4  # the signal number a rank saw (0: none)
    WALL_CHECKPOINT = 5  # 1 if rank 0's wall clock says a checkpoint is due
    MAX_PRESSURE = 6  # largest particle pressure (Pa), >= 0


HEALTH_SLOTS = len(HealthSlot)  # the all-reduce's length


def energy_scale(e0: float, ke_max: float, floor: float = ENERGY_SCALE_FLOOR) -> float:
    """The scale energy growth is measured against: max(|E0|, ke_max, floor) (J/m)."""
    return max(abs(e0), ke_max, floor)


def energy_growth(e0: float, e: float, scale: float) -> float:
    """How much the total energy grew: (E - E0) / scale (dimensionless; < 0 if it fell)."""
    return (e - e0) / scale


def energy_growth_exceeds(e0: float, e: float, scale: float,
                          limit: float = ENERGY_GROWTH_LIMIT) -> bool:
    """Whether the total energy E rose above E0 by more than `limit` x `scale`
    (E, E0, scale in J per unit depth; limit dimensionless)."""
    return e - e0 > limit * scale
