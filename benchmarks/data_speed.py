"""Dataset speed: collection rate of straight pushes and loader throughput (windows/s).

    python benchmarks/data_speed.py [--episodes 100] [--workers 2] [--target 1000]
        [--batch 32] [--loader-workers 0 2] [--json results/data_speed.json]

Collection: ``--episodes`` visually_identical training pushes (40 frames each, the small
preset's protocol) with ``--workers`` processes into a temporary folder, timed end to end
(process start-up included). The time for ``--target`` pushes is extrapolated as
start-up + target / steady rate, with the steady rate and the start-up taken from two runs
of different sizes (``--episodes`` and a quarter of it). Loading: PushDataset windows (context 2 +
horizon 5) through a shuffled DataLoader, per ``--loader-workers`` setting. Figures
measured on a shared machine are pessimistic; the load average is printed next to them.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from core.io import write_json
from envs.collect import PushProtocol, collect_split
from worldmodel.data import PushDataset


def time_collection(n: int, workers: int, root: Path) -> float:
    t = time.perf_counter()
    collect_split(
        "visually_identical",
        "train",
        n,
        root,
        seed=0,
        workers=workers,
        protocol=PushProtocol(),
        shard_size=25,
        progress=False,
    )
    return time.perf_counter() - t


def loader_rate(ds: PushDataset, batch: int, workers: int, n_batches: int) -> float:
    loader = DataLoader(
        ds,
        batch_size=batch,
        shuffle=True,
        num_workers=workers,
        persistent_workers=False,
        generator=torch.Generator().manual_seed(0),
    )
    it = iter(loader)
    next(it)  # worker start-up and first handles are not throughput
    t = time.perf_counter()
    n = 0
    for _ in range(n_batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        n += len(b["image"])
    return n / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=100, help="pushes to collect and time")
    p.add_argument("--workers", type=int, default=2, help="collection processes")
    p.add_argument("--target", type=int, default=1000, help="pushes to extrapolate to")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--batches", type=int, default=40, help="batches timed per setting")
    p.add_argument("--loader-workers", type=int, nargs="+", default=[0, 2])
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if args.workers < 1 or args.episodes < 4 * args.workers:
        p.error(
            f"need --workers >= 1 and --episodes >= 4 x workers, got {args.episodes}, "
            f"{args.workers}"
        )
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        # two runs of different size: the difference removes start-up (imports, forkserver,
        # env construction) from the steady rate
        n_a = max(2 * args.workers, args.episodes // 4)
        t_a = time_collection(n_a, args.workers, root / "few")
        total = time_collection(args.episodes, args.workers, root / "many")
        steady = (args.episodes - n_a) / max(total - t_a, 1e-9)
        startup = max(t_a - n_a / steady, 0.0)
        est = startup + args.target / steady
        ds = PushDataset(root / "many", context=2, horizon=5, split="train")
        rates = {w: loader_rate(ds, args.batch, w, args.batches) for w in args.loader_workers}
    load1 = os.getloadavg()[0]
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
        "load_average": [round(load0, 2), round(load1, 2)],
        "collection": {
            "episodes": args.episodes,
            "workers": args.workers,
            "frames": 40,
            "seconds": round(total, 2),
            "startup_s": round(startup, 2),
            "episodes_per_s": round(args.episodes / total, 3),
            "steady_episodes_per_s": round(steady, 3),
            f"estimated_s_for_{args.target}": round(est, 1),
        },
        "loader": {
            "windows": len(ds),
            "batch": args.batch,
            "context": 2,
            "horizon": 5,
            "windows_per_s": {str(w): round(r, 1) for w, r in rates.items()},
        },
    }
    c = result["collection"]
    print(
        f"collection: {args.episodes} pushes x 40 frames, {args.workers} workers: "
        f"{total:.1f} s ({c['episodes_per_s']:.2f} ep/s; steady {steady:.2f} ep/s, "
        f"start-up {startup:.1f} s)"
    )
    print(f"  -> {args.target} pushes: ~{est:.0f} s ({est / 60:.1f} min)")
    for w, r in rates.items():
        print(f"loader: {r:8.1f} windows/s (batch {args.batch}, num_workers={w})")
    print(
        f"load average {load0:.2f} -> {load1:.2f} on {result['machine']} (shared machine: "
        "figures are pessimistic)"
    )
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
