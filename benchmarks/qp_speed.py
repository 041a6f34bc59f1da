"""Solve time of the QP safety filter (controller.safety) on push-like problems.

    python benchmarks/qp_speed.py [--n 300] [--seed 0] [--backend osqp|cvxpy|both]

Random planned actions that break the rate limit, with a linearised taxel model of a push
(8 contacting taxels, some over the shear/normal limit); prints median and p95 solve times, how
many problems had soft rows that could not all hold (relaxed by slack) and how many fell back.
"""

import argparse
import logging

from controller.safety import benchmark
from envs.limits import DEFAULT_LIMITS  # the env's default limits (no MuJoCo scene needed)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="problems to solve")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", choices=["osqp", "cvxpy", "both"], default="both")
    a = ap.parse_args(argv)
    if a.n < 1:
        ap.error(f"--n must be >= 1, got {a.n}")
    logging.basicConfig(level=logging.ERROR)  # the filter logs each fallback
    backends = ("osqp", "cvxpy") if a.backend == "both" else (a.backend,)
    return {b: benchmark(DEFAULT_LIMITS, a.n, a.seed, b) for b in backends}


if __name__ == "__main__":
    main()
