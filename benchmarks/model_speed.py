"""Planning throughput of the world models: predicted frames/s at K candidates x h steps.

    python benchmarks/model_speed.py [--preset small|paper] [--models spots svg ...]
        [--k 256] [--horizon 5] [--threads 2] [--json results/model_speed.json]

For each model, one ``predict`` call (shared 2-frame context, K candidate pose sequences,
``n_samples=1``) in fp32 and in bfloat16 autocast, in the exact pixel mode (decode every
predicted frame, re-encode it) and the latent fast path (``decode=False``). Reports the
median wall time of a call (= one planning decision's model cost) and frames/s =
K * h / time. Untrained weights (speed does not depend on them). Figures measured on a
shared machine are pessimistic; the script prints the load average next to them.

``--decision`` instead times one control decision's model work through
``controller.predictors.WorldModelPredictor`` in fast mode (``--models spots svg``, K
candidates x h steps): "before" = the old path (a fresh rollout from the last 2 observations,
each candidate its own noise, plus the safety filter's separate 5-candidate finite-difference
call for the taxel Jacobian of taxel models); "after" = one filtering step of the belief
(``observe``) plus one ``imagine`` call whose taxel Jacobian comes from forward-mode AD in the
same call. Cost evaluation and the QP solve are not included (they do not depend on the model).

    nice -n 19 python benchmarks/model_speed.py --decision --models spots svg --k 256 \
        --horizon 10 --threads 2

``--checkpoints DIR ...`` (with ``--decision``) times trained checkpoint directories instead
of untrained models (e.g. the shipped ``checkpoints/svg checkpoints/spots``), with their own
configuration and normalisation statistics.

Every run first times a fixed fp32 matrix product (``machine_gflops``) and prints it, and
stores it beside each row as ``ref_gflops``, with the CPU's model as ``cpu``: decision times
from different days or machines compare only at a similar reference (the project's 2-core
machines have differed by about 2.5 times in decision time between days: another CPU). Run
nothing else meanwhile: a second heavy process on 2 cores slows 2-thread torch calls by an
order of magnitude.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import worldmodel as wm
from benchmarks.common import get_env
from benchmarks.provenance import machine_info
from controller.predictors import WorldModelPredictor
from controller.safety import linearise_taxels
from core.cli import cli_main, option
from core.io import write_json
from core.limits import DEFAULT_LIMITS
from worldmodel.checkpoint import save
from worldmodel.data import Normalizer

PROG = "model_speed"
MODES = ("pixel", "latent")
DTYPES = ("fp32", "bf16")


@dataclass
class SpeedConfig:
    """What to time: the models (or trained checkpoints), K x h, the modes and dtypes."""

    preset: str = option("small", help="model sizes", choices=wm.PRESETS)
    models: list[str] = option(
        default_factory=lambda: list(wm.MODEL_NAMES),
        help="models to time",
        choices=wm.MODEL_NAMES,
        nargs="+",
    )
    k: int = option(256, help="candidate pose sequences")
    horizon: int = option(5, help="predicted steps per candidate")
    threads: int | None = option(None, help="torch threads (default: torch's)")
    min_time: float = option(1.0, help="seconds of timed calls")
    max_reps: int = option(7, help="most timed calls")
    modes: list[str] = option(
        default_factory=lambda: list(MODES), help="rollout modes", choices=MODES, nargs="+"
    )
    dtypes: list[str] = option(
        default_factory=lambda: list(DTYPES), help="precisions", choices=DTYPES, nargs="+"
    )
    json: Path | None = option(None, help="also write the rows here (JSON)")
    decision: bool = option(
        False, help="time one fast-mode decision (filter + plan + taxel Jacobian), before vs after"
    )
    checkpoints: list[Path] | None = option(
        None,
        help="with --decision: trained checkpoint directories to time instead of --models",
        nargs="+",
    )

    def __post_init__(self) -> None:
        for name in ("k", "horizon", "max_reps"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        if not self.min_time >= 0:
            raise ValueError(f"--min-time must be >= 0, got {self.min_time}")
        if self.checkpoints and not self.decision:
            raise ValueError("--checkpoints times decisions: pass --decision with it")
        for c in self.checkpoints or []:
            if not (Path(c) / "config.json").is_file():
                raise ValueError(
                    f"--checkpoints {c}: not a checkpoint directory (no config.json in it)"
                )


def machine_gflops(n: int = 512, reps: int = 20) -> float:
    """fp32 GFLOP/s of an n x n matrix product at torch's thread count (median of ``reps``).

    A reference for the machine's speed at the moment of measuring, printed beside the
    timings so that figures from different runs can be put side by side."""
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(n, n, generator=g), torch.rand(n, n, generator=g)
    return 2 * n**3 / time_call(lambda: a @ b, min_time=math.inf, max_reps=reps) / 1e9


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


def bench_decision(
    name: str,
    preset: str,
    K: int,
    h: int,
    min_time: float,
    max_reps: int,
    checkpoint: Path | None = None,
) -> list[dict]:
    """Median ms of one fast-mode decision (filter step + planning rollout + taxel Jacobian),
    before (context memory + finite differences) and after (belief + forward-mode AD).

    ``checkpoint``: a trained checkpoint directory to time instead of an untrained ``name``
    model of ``preset`` (its own config and normalisation; ``name`` is then only the label)."""
    cand = torch.rand(K, h, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    trained = checkpoint is not None
    if trained:
        # A trained checkpoint's fast mode anchors its pose-change readout at the object pose
        # estimated from the image: it needs the real env (camera calibration) and real frames.
        env = get_env("visually_identical", "seen")
        first, info = env.reset(seed=0)
        steps = [env.step(np.array([1.0, 0.0], dtype=np.float32)) for _ in range(2)]
        frames = [(first, info)] + [(st[0], st[4]) for st in steps]
    else:
        env = type("Env", (), {"unwrapped": type("U", (), {"limits": DEFAULT_LIMITS})()})()
        rng = np.random.default_rng(0)
        frames = [
            (
                {
                    "image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                    "tactile": rng.normal(0, 0.05, (4, 4, 3)).astype(np.float32),
                    "ee_pose": np.array([x, 0.01, 0.022, 0.0, 0.7071, 0.7071, 0.0]),
                },
                {},
            )
            for x in (0.0, 0.002, 0.004)
        ]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if not trained:
            torch.manual_seed(0)
            m = wm.make_model(name, preset)
            m.pose_readout_trained.fill_(True)  # fast mode needs a readout; untrained suffice
            norm = Normalizer(
                [1.0, 0.5, 0.5], [-0.2, -0.3, 0.0, 0, 0, 0, 0], [0.25, 0.3, 0.05, 1, 1, 1, 1]
            )
            checkpoint = Path(tmp) / name
            save(checkpoint, m, norm)
        for label, memory in (("before", "context"), ("after", "episode")):
            p = WorldModelPredictor(checkpoint, mode="fast", memory=memory)
            p.reset(env, *frames[0])
            p.observe(*frames[1])
            o, oi = frames[2]
            calls: list[int] = []

            def decision(p=p, o=o, oi=oi, calls=calls) -> None:
                calls.clear()
                p.observe(o, oi)
                out = p.rollout(cand)
                calls.append(K)
                if p.predicts_taxels and out.get("tactile_jacobian") is None:
                    linearise_taxels(lambda c: p.rollout(c)["tactile"], cand[0], 0.1)
                    calls.append(5)

            s = time_call(decision, min_time, max_reps)
            # CPU seconds of this process per decision: with 1 thread, what the wall time
            # would be on an idle core (a loaded machine inflates the wall time).
            c0 = time.process_time()
            for _ in range(3):
                decision()
            cpu = (time.process_time() - c0) / 3
            row = {"model": name, "preset": None if trained else preset, "mode": "fast",
                   "decision": label, "checkpoint": str(checkpoint) if trained else None,
                   "memory": memory, "K": K, "horizon": h, "model_calls": list(calls),
                   "ms_per_decision": 1e3 * s, "cpu_ms_per_decision": 1e3 * cpu,
                   "threads": torch.get_num_threads(),
                   "load_avg_1min": os.getloadavg()[0]}  # fmt: skip
            rows.append(row)
            print(f"  {name:12s} {label:6s} ({memory} memory, calls {calls}): {1e3 * s:8.1f} "
                  f"ms/decision, {1e3 * cpu:8.1f} CPU ms (load {os.getloadavg()[0]:.1f})",
                  flush=True)  # fmt: skip
    return rows


def run(a: SpeedConfig) -> list[dict]:
    """Time every arm; print the table and return the rows."""
    if a.threads:
        torch.set_num_threads(a.threads)
    ref, cpu = machine_gflops(), machine_info()["cpu"]
    print(
        f"{cpu}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, K={a.k}, h={a.horizon}, preset {a.preset}; "
        f"reference fp32 512x512 matmul {ref:.1f} GFLOP/s (load {os.getloadavg()[0]:.1f})"
    )
    if a.decision:
        if a.checkpoints:
            arms = [(c.name, c) for c in a.checkpoints]
        else:
            arms = [(m, None) for m in a.models]
        rows = [
            row
            for name, ckpt in arms
            for row in bench_decision(name, a.preset, a.k, a.horizon, a.min_time, a.max_reps, ckpt)
        ]
    else:
        rows = [
            row
            for name in a.models
            for row in bench(
                name, a.preset, a.k, a.horizon, a.min_time, a.max_reps, a.modes, a.dtypes
            )
        ]
    for r in rows:
        r["ref_gflops"], r["cpu"] = ref, cpu
    if a.decision:
        print("\n| model | decision | model calls | ms / decision | CPU ms | load |")
        print("|---|---|---|---:|---:|---:|")
        for r in rows:
            print(f"| {r['model']} | {r['decision']} | {r['model_calls']} | "
                  f"{r['ms_per_decision']:.1f} | {r['cpu_ms_per_decision']:.1f} | "
                  f"{r['load_avg_1min']:.1f} |")  # fmt: skip
        print(f"(reference {ref:.1f} GFLOP/s)")
    else:
        print("\n| model | mode | dtype | ms / call | frames / s |")
        print("|---|---|---|---:|---:|")
        for r in rows:
            print(f"| {r['model']} | {r['mode']} | {r['dtype']} | {r['ms_per_call']:.1f} | "
                  f"{r['frames_per_s']:.0f} |")  # fmt: skip
    if a.json:
        write_json(a.json, rows)
    return rows


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(SpeedConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
