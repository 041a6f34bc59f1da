"""Planning throughput of the world models: predicted frames/s at K candidates x h steps.

    python benchmarks/model_speed.py [--preset small|paper] [--models spots svg ...]
        [--k 256] [--horizon 5] [--threads 2] [--json results/model_speed.json]

For each model, one ``predict`` call (shared 2-frame context, K candidate pose sequences,
``n_samples=1``) in fp32 and in bfloat16 autocast, in the exact pixel mode (decode every
predicted frame, re-encode it) and the latent fast path (``decode=False``). Reports the
median wall time of a call (= one planning decision's model cost) and frames/s =
K * h / time. Untrained weights (speed does not depend on them). Figures measured on a
shared machine are pessimistic; the script prints the load average next to them.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

import worldmodel as wm
from worldmodel.io import write_json


def time_call(fn, min_time: float, max_reps: int) -> float:
    fn()  # warm-up (allocator, oneDNN kernels)
    times: list[float] = []
    while len(times) < max_reps and (sum(times) < min_time or len(times) < 1):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench(
    name: str,
    preset: str,
    K: int,
    h: int,
    min_time: float,
    max_reps: int,
    modes: tuple[str, ...] = ("pixel", "latent"),
    dtypes: tuple[str, ...] = ("fp32", "bf16"),
) -> list[dict]:
    torch.manual_seed(0)
    m = wm.make_model(name, preset).eval()
    c = m.context
    g = torch.Generator().manual_seed(0)
    ctx = {
        "image": torch.rand(c, 3, 64, 64, generator=g) if m.predicts_images else None,
        "tactile": torch.rand(c, 48, generator=g),
        "pose": torch.rand(c, 7, generator=g),
    }
    fut = torch.rand(K, h, 7, generator=g)
    rows = []
    for mode, decode in (("pixel", True), ("latent", False)):
        if mode not in modes or (not m.predicts_images and mode == "latent"):
            continue  # (ACTP has no pixels: both modes are the same computation)
        for dtype in dtypes:

            def call(decode=decode, dtype=dtype):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bf16"):
                    return m.predict(ctx, fut, generator=torch.Generator().manual_seed(1),
                                     decode=decode)  # fmt: skip

            s = time_call(call, min_time, max_reps)
            rows.append(
                {
                    "model": name,
                    "preset": preset,
                    "mode": mode,
                    "dtype": dtype,
                    "K": K,
                    "horizon": h,
                    "ms_per_call": 1e3 * s,
                    "frames_per_s": K * h / s,
                    "load_avg_1min": os.getloadavg()[0],
                }
            )
            print(
                f"  {name:12s} {mode:6s} {dtype}: {1e3 * s:9.1f} ms/call "
                f"{K * h / s:10.0f} frames/s (load {os.getloadavg()[0]:.1f})",
                flush=True,
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="small", choices=wm.PRESETS)
    p.add_argument("--models", nargs="+", default=list(wm.MODEL_NAMES), choices=wm.MODEL_NAMES)
    p.add_argument("--k", type=int, default=256, help="candidate pose sequences")
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--min-time", type=float, default=1.0, help="seconds of timed calls")
    p.add_argument("--max-reps", type=int, default=7)
    p.add_argument("--modes", nargs="+", default=["pixel", "latent"], choices=["pixel", "latent"])
    p.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    print(
        f"{platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, K={a.k}, h={a.horizon}, preset {a.preset}"
    )
    rows = []
    for name in a.models:
        rows += bench(name, a.preset, a.k, a.horizon, a.min_time, a.max_reps, a.modes, a.dtypes)
    print("\n| model | mode | dtype | ms / call | frames / s |")
    print("|---|---|---|---:|---:|")
    for r in rows:
        print(f"| {r['model']} | {r['mode']} | {r['dtype']} | {r['ms_per_call']:.1f} | "
              f"{r['frames_per_s']:.0f} |")  # fmt: skip
    if a.json:
        write_json(a.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
