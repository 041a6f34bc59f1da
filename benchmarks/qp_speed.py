"""Solve time of the QP safety filter (controller.safety) on push-like problems.

    python benchmarks/qp_speed.py [--n 300] [--seed 0] [--backend osqp|cvxpy|both]

Random planned actions that break the rate limit, with a linearised taxel model of a push
(8 contacting taxels, some over the shear/normal limit); prints median and p95 solve times, how
many problems had soft rows that could not all hold (relaxed by slack) and how many fell back,
the CPU that ran them, and whether each median meets the filter's 2 ms budget (``--target-ms``).
Solve times differ between CPUs (median 0.42 ms on an AMD EPYC, 1.5-1.9 ms on an Intel Xeon
2.0 GHz), which is why the budget is a printed figure here and not a test.
"""

import argparse
import logging

from benchmarks.common import machine_info
from controller.safety import benchmark
from core.limits import DEFAULT_LIMITS  # the env's default limits (no MuJoCo scene needed)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="problems to solve")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", choices=["osqp", "cvxpy", "both"], default="both")
    ap.add_argument("--target-ms", type=float, default=2.0, help="median solve-time budget")
    a = ap.parse_args(argv)
    if a.n < 1:
        ap.error(f"--n must be >= 1, got {a.n}")
    if not a.target_ms > 0:
        ap.error(f"--target-ms must be > 0, got {a.target_ms}")
    logging.basicConfig(level=logging.ERROR)  # the filter logs each fallback
    machine = machine_info()
    print(f"CPU: {machine['cpu']} ({machine['cores']} cores)")
    backends = ("osqp", "cvxpy") if a.backend == "both" else (a.backend,)
    out = {}
    for b in backends:
        stats = benchmark(DEFAULT_LIMITS, a.n, a.seed, b)
        stats["within_target"] = stats["median_ms"] <= a.target_ms
        verdict = "meets" if stats["within_target"] else "misses"
        print(f"  {b}: median {stats['median_ms']:.2f} ms {verdict} the {a.target_ms:g} ms budget")
        out[b] = stats
    return out


if __name__ == "__main__":
    main()
