"""Solve time of the QP safety filter (controller.safety) on push-like problems.

    python benchmarks/qp_speed.py [--n 300] [--seed 0] [--backend osqp|cvxpy|both]

Random planned actions that break the rate limit, with a linearised taxel model of a push
(8 contacting taxels, some over the shear/normal limit); prints median and p95 solve times, how
many problems had soft rows that could not all hold (relaxed by slack) and how many fell back,
the CPU that ran them, and whether each median meets the filter's 2 ms budget (``--target-ms``).
Solve times differ between CPUs (median 0.42 ms on an AMD EPYC, 1.5-1.9 ms on an Intel Xeon
2.0 GHz), which is why the budget is a printed figure here and not a test.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from typing import Literal

from benchmarks.provenance import machine_info
from controller.safety import benchmark
from core.cli import cli_main, option
from core.limits import DEFAULT_LIMITS  # the env's default limits (no MuJoCo scene needed)

PROG = "qp_speed"


@dataclass
class QPSpeedConfig:
    """Problems to solve and the backends to time."""

    n: int = option(300, help="problems to solve")
    seed: int = option(0, help="seed of the random problems")
    backend: Literal["osqp", "cvxpy", "both"] = option("both", help="QP backend(s)")
    target_ms: float = option(2.0, help="median solve-time budget")

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"--n must be >= 1, got {self.n}")
        if not self.target_ms > 0:
            raise ValueError(f"--target-ms must be > 0, got {self.target_ms}")


def run(cfg: QPSpeedConfig) -> dict:
    """Solve-time statistics per backend (controller.safety.benchmark) and the verdicts."""
    logging.basicConfig(level=logging.ERROR)  # the filter logs each fallback
    machine = machine_info()
    print(f"CPU: {machine['cpu']} ({machine['cores']} cores)")
    backends = ("osqp", "cvxpy") if cfg.backend == "both" else (cfg.backend,)
    out = {}
    for b in backends:
        stats = benchmark(DEFAULT_LIMITS, cfg.n, cfg.seed, b)
        stats["within_target"] = stats["median_ms"] <= cfg.target_ms
        verdict = "meets" if stats["within_target"] else "misses"
        print(
            f"  {b}: median {stats['median_ms']:.2f} ms {verdict} the {cfg.target_ms:g} ms budget"
        )
        out[b] = stats
    return out


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(QPSpeedConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
