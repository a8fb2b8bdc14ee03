"""Error types and the MPI-safe ways a run ends.

`CaseError` is bad input (a case file or command line): one line, exit code 2, raised
identically on every rank because every rank validates the same text. Anything else
that escapes on one rank ends the whole job through `MPI.Abort`, so no rank hangs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

EXIT_BAD_INPUT = 2
EXIT_RUNTIME_FAILURE = 3
EXIT_STOPPED = 4  # stopped cleanly on SIGTERM/SIGINT after writing a checkpoint


class CaseError(ValueError):
    """Invalid case or command-line input; the message names key, value and what is allowed."""

    def __init__(self, key: str, value: object, allowed: str) -> None:
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"{key} = {value!r}: {allowed}")


# The reasons a run stops with SimulationError: the first word of its message, which
# run.json records and the study classifies (gimp_par.tools.study)
SIMULATION_FAILURES = ("non_finite", "particles_escaped", "ksp_diverged", "dt_too_small",
                       "ghost_width", "energy_growth", "direct_solve_too_big", "output_failed")


class SimulationError(RuntimeError):
    """The run cannot go on (non-finite values, particles escaping, solver divergence);
    `reason` is one of SIMULATION_FAILURES."""

    def __init__(self, reason: str, message: str) -> None:
        if reason not in SIMULATION_FAILURES:
            raise ValueError(f"SimulationError reason {reason!r} is not one of "
                             f"{SIMULATION_FAILURES}")
        self.reason = reason
        super().__init__(f"{reason}: {message}")


class RunStopped(Exception):
    """The run stopped cleanly on a signal (collective: every rank raises it at one step)."""

    def __init__(self, signum: int, checkpoint: str) -> None:
        self.signum = signum
        self.checkpoint = checkpoint
        super().__init__(f"stopped by signal {signum}; checkpoint {checkpoint}")


class ArgError(Exception):
    """A command-line error (exit 2), raised instead of argparse's own exit."""


class RaisingArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise ArgError, so every MPI rank can exit cleanly."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ArgError(message)


def add_override_option(parser: argparse.ArgumentParser) -> None:
    """The repeatable `--set SECTION.KEY=VALUE` case override (config.case.apply_overrides)."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a case value, e.g. --set time.end=0.5 (repeatable)",
    )


def parse_with_petsc_options(parser: argparse.ArgumentParser, argv: list[str]
                             ) -> tuple[argparse.Namespace | None, list[str], str | None]:
    """The parser's arguments of `argv` (without the program name), and the rest, which
    go to PETSc (`-pressure_ksp_monitor`, `-log_view`); an unknown `--option` is an error.
    Returns (arguments, PETSc's arguments, None), or (None, [], the error) on every rank
    alike, so that all of them can report it and exit 2 together."""
    try:
        args, petsc_args = parser.parse_known_args(argv)
    except ArgError as e:
        return None, [], str(e)
    bad = [a for a in petsc_args if a.startswith("--")]
    if bad:
        return None, [], f"unrecognized arguments: {' '.join(bad)}"
    return args, petsc_args, None


def report_on_root(rank: int, program: str) -> Callable[[str, int], int]:
    """fail(message, code): print `PROGRAM: error: MESSAGE` once (rank 0), return code."""

    def fail(msg: str, code: int) -> int:
        if rank == 0:
            print(f"{program}: error: {msg}", file=sys.stderr, flush=True)
        return code

    return fail
