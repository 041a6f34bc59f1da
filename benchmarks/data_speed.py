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

import os
import platform
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from core.cli import cli_main, option
from core.io import write_json
from envs.collect import PushProtocol, collect_split
from worldmodel.data import PushDataset

PROG = "data_speed"


@dataclass
class DataSpeedConfig:
    """How many pushes to collect and time, and the loader settings to time."""

    episodes: int = option(100, help="pushes to collect and time")
    workers: int = option(2, help="collection processes")
    target: int = option(1000, help="pushes to extrapolate to")
    batch: int = option(32, help="loader batch size")
    batches: int = option(40, help="batches timed per setting")
    loader_workers: list[int] = option(
        default_factory=lambda: [0, 2], help="DataLoader num_workers settings", nargs="+"
    )
    json: Path | None = option(None, help="also write the figures here (JSON)")

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.episodes < 4 * self.workers:  # the smaller run is a quarter, >= 1 per worker
            raise ValueError(
                f"--episodes must be >= 4 x --workers ({4 * self.workers}), got {self.episodes}"
            )
        for name in ("target", "batch", "batches"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if any(w < 0 for w in self.loader_workers):
            raise ValueError(f"--loader-workers {self.loader_workers}: allowed are counts >= 0")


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


def run(cfg: DataSpeedConfig) -> dict:
    """Time the collection and the loader; print and return the figures."""
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        # two runs of different size: the difference removes start-up (imports, forkserver,
        # env construction) from the steady rate
        n_a = max(2 * cfg.workers, cfg.episodes // 4)
        t_a = time_collection(n_a, cfg.workers, root / "few")
        total = time_collection(cfg.episodes, cfg.workers, root / "many")
        steady = (cfg.episodes - n_a) / max(total - t_a, 1e-9)
        startup = max(t_a - n_a / steady, 0.0)
        est = startup + cfg.target / steady
        ds = PushDataset(root / "many", context=2, horizon=5, split="train")
        rates = {w: loader_rate(ds, cfg.batch, w, cfg.batches) for w in cfg.loader_workers}
    load1 = os.getloadavg()[0]
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
        "load_average": [round(load0, 2), round(load1, 2)],
        "collection": {
            "episodes": cfg.episodes,
            "workers": cfg.workers,
            "frames": 40,
            "seconds": round(total, 2),
            "startup_s": round(startup, 2),
            "episodes_per_s": round(cfg.episodes / total, 3),
            "steady_episodes_per_s": round(steady, 3),
            f"estimated_s_for_{cfg.target}": round(est, 1),
        },
        "loader": {
            "windows": len(ds),
            "batch": cfg.batch,
            "context": 2,
            "horizon": 5,
            "windows_per_s": {str(w): round(r, 1) for w, r in rates.items()},
        },
    }
    c = result["collection"]
    print(
        f"collection: {cfg.episodes} pushes x 40 frames, {cfg.workers} workers: "
        f"{total:.1f} s ({c['episodes_per_s']:.2f} ep/s; steady {steady:.2f} ep/s, "
        f"start-up {startup:.1f} s)"
    )
    print(f"  -> {cfg.target} pushes: ~{est:.0f} s ({est / 60:.1f} min)")
    for w, r in rates.items():
        print(f"loader: {r:8.1f} windows/s (batch {cfg.batch}, num_workers={w})")
    print(
        f"load average {load0:.2f} -> {load1:.2f} on {result['machine']} (shared machine: "
        "figures are pessimistic)"
    )
    if cfg.json:
        write_json(cfg.json, result)
    return result


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(DataSpeedConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
