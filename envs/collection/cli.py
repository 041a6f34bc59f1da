"""``python -m envs.collect``: the collection options (:class:`CollectConfig`), the collection
of every split with its summary table, and the ``inspect`` / ``import-real`` subcommands."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from core.cli import option, parse_config, run_cli
from core.io import check_writable, check_writable_dir, write_json
from envs.collection.branches import BranchProtocol
from envs.collection.config import (
    MIXES,
    PRESET_KINDS,
    PRESETS,
    PUSH_KINDS,
    SCENARIO_SPLITS,
    corner_patches,
)
from envs.collection.protocols import PushProtocol
from envs.collection.runner import collect_split
from envs.occlusion import DEFAULT_BURST, DEFAULT_P, OCCLUSION_MODES, OcclusionConfig
from worldmodel.data.importer import main as import_main
from worldmodel.data.inspection import main as inspect_main
from worldmodel.data.shards import ShardSummary

_D = PushProtocol()
_B = BranchProtocol()


@dataclass
class CollectConfig:
    """Options of ``python -m envs.collect`` (one declaration each: flag, default, help)."""

    scenario: str = option(
        "visually_identical", help="scenario to collect", choices=tuple(SCENARIO_SPLITS)
    )
    split: str = option(
        "all", help="train | test_seen | test_unseen | edge_case (visually_identical) | all"
    )
    preset: str = option(
        "small",
        help="episode counts per split (paper = the paper's sizes; control = >= 1,000 visually "
        "identical trials for control, protocol mixed)",
        choices=tuple(PRESETS),
    )
    push_protocol: str | None = option(
        None,
        flag="--protocol",
        help="straight (the paper's) | varied (lateral, speed changes, contact breaks) | "
        "exploratory (varied plus per-step action noise) | mirrored (pairs under mirrored "
        "patches) | mixed (blocks of two: straight, varied or mirrored) | mixed_exploratory "
        "(blocks of two: straight, varied, exploratory or mirrored); default: "
        "mixed for --preset control, else straight",
        choices=PUSH_KINDS,
    )
    episodes: int | None = option(
        None, help="episodes of the split (overrides the preset; one split only)"
    )
    repeats: int | None = option(
        None, help="edge_case: pushes, each repeated with the patch at every corner"
    )
    workers: int = option(1, help="worker processes")
    seed: int = option(0, help="collection seed (every episode's draw derives from it)")
    out: Path = option(Path("data"), help="root folder; a split goes to OUT/<scenario>/<split>/")
    shard_size: int = option(25, help="episodes per HDF5 file (the unit of resumption)")
    frames: int = option(_D.frames, help="frames per trial (10 per second)")
    dir_angle: float = option(_D.dir_angle, help="max push direction angle from +x (deg)")
    incidence: float = option(
        _D.incidence, help="max angle between the pushed side's normal and +x (deg)"
    )
    offset_frac: float = option(
        _D.offset_frac, help="contact point within this fraction of the side's half length"
    )
    gap: tuple[float, ...] = option(
        _D.gap, nargs=2, metavar="M", help="fingertip start distance from the side: LOW HIGH (m)"
    )
    speed: tuple[float, ...] = option(
        _D.speed, nargs=2, metavar="FRAC", help="push speed as a fraction of max_speed: LOW HIGH"
    )
    branches: int = option(
        _B.n,
        help="counterfactual branches per branch point: other action sequences rolled out "
        "from the simulator's state there (0 = none; see BranchProtocol)",
    )
    branch_horizon: int = option(_B.horizon, help="steps of each branch")
    branch_starts: tuple[int, ...] = option(
        _B.starts, nargs="+", metavar="FRAME", help="frames the branches start from"
    )
    branch_noise: tuple[float, ...] = option(
        _B.noise,
        nargs=2,
        metavar="STD",
        help="branch noise std around the trial's actions: LOW HIGH",
    )
    occlusion: str = option(
        "none",
        help="camera occlusion of the env (visual only; the files get a per-frame occluded "
        "mask): none | after_contact (from the first contact with the target) | dropout "
        "(bursts of frames)",
        choices=OCCLUSION_MODES,
    )
    occlusion_steps: int | None = option(
        None, help="after_contact: frames hidden", unset="default: to the end of the trial"
    )
    occlusion_p: float | None = option(
        None,
        help="dropout: probability per frame that a burst starts",
        unset=f"default: {DEFAULT_P}",
    )
    occlusion_burst: int | None = option(
        None, help="dropout: frames per burst", unset=f"default: {DEFAULT_BURST}"
    )
    progress: bool = option(True, help="progress bar")
    summary_json: Path | None = option(None, help="also write the summary table here (JSON)")

    def __post_init__(self) -> None:
        if self.branches < 0:
            raise ValueError(f"--branches: must be an integer >= 0, got {self.branches}")
        self.branch_protocol.check_frames(self.frames)
        for name in ("episodes", "repeats", "workers", "shard_size", "frames"):
            v = getattr(self, name)
            if v is not None and v < 1:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag}: must be a positive integer, got {v}")
        allowed = SCENARIO_SPLITS[self.scenario]
        if self.scenario not in PRESETS[self.preset] and self.episodes is None:
            raise ValueError(
                f"--preset {self.preset} has no sizes for scenario {self.scenario!r}; allowed: "
                f"{', '.join(PRESETS[self.preset])} (or give --episodes)"
            )
        if (
            self.kind == "mirrored" or self.kind in MIXES
        ) and self.scenario != "visually_identical":
            raise ValueError(
                f"--protocol {self.kind} pairs hidden patches: scenario visually_identical "
                f"only, got {self.scenario}"
            )
        if self.split != "all" and self.split not in allowed:
            raise ValueError(
                f"--split {self.split!r} is not a split of scenario {self.scenario!r}; "
                f"allowed: {', '.join((*allowed, 'all'))}"
            )
        if self.episodes is not None and len(self.splits) > 1:
            raise ValueError(
                "--episodes needs a single --split (the preset sizes every split of 'all')"
            )
        if self.repeats is not None and "edge_case" not in self.splits:
            raise ValueError("--repeats applies to --split edge_case only")
        self.protocol  # noqa: B018 - validates the push bounds now, before any work
        self.occlusion_config  # noqa: B018 - validates the occlusion options now
        check_writable_dir(self.out, "--out")
        if self.summary_json is not None:
            check_writable(self.summary_json, "--summary-json")

    @property
    def kind(self) -> str:
        """The push protocol: --protocol, else the preset's default."""
        return self.push_protocol or PRESET_KINDS.get(self.preset, "straight")

    @property
    def splits(self) -> tuple[str, ...]:
        allowed = SCENARIO_SPLITS[self.scenario]
        return allowed if self.split == "all" else (self.split,)

    @property
    def protocol(self) -> PushProtocol:
        return PushProtocol(
            frames=self.frames,
            dir_angle=self.dir_angle,
            incidence=self.incidence,
            offset_frac=self.offset_frac,
            gap=(float(self.gap[0]), float(self.gap[1])),
            speed=(float(self.speed[0]), float(self.speed[1])),
        )

    @property
    def occlusion_config(self) -> OcclusionConfig:
        try:
            return OcclusionConfig.from_args(
                self.occlusion, self.occlusion_steps, self.occlusion_p, self.occlusion_burst
            )
        except ValueError as e:  # the env's message names its arguments: add the flags
            flags = "--occlusion, --occlusion-steps, --occlusion-p, --occlusion-burst"
            raise ValueError(f"{e} ({flags})") from None

    @property
    def branch_protocol(self) -> BranchProtocol:
        return BranchProtocol(
            n=self.branches,
            horizon=self.branch_horizon,
            starts=tuple(int(b) for b in self.branch_starts),
            noise=(float(self.branch_noise[0]), float(self.branch_noise[1])),
        )

    def episodes_of(self, split: str) -> int:
        if self.episodes is not None:
            return self.episodes
        n = PRESETS[self.preset][self.scenario][split]
        if split == "edge_case":
            n = (self.repeats or n) * len(corner_patches())
        return n


PROG = "python -m envs.collect"


def collect(cfg: CollectConfig) -> int:
    """Collect every split of ``cfg`` (resuming finished shards), print the summary table."""
    summaries = []
    try:
        for split in cfg.splits:
            summary = collect_split(
                cfg.scenario,
                split,
                cfg.episodes_of(split),
                cfg.out,
                seed=cfg.seed,
                workers=cfg.workers,
                protocol=cfg.protocol,
                shard_size=cfg.shard_size,
                progress=cfg.progress,
                kind=cfg.kind,
                branches=cfg.branch_protocol,
                occlusion=cfg.occlusion_config,
            )
            summaries.append((split, summary))
    except RuntimeError as e:  # folder locked by another run, no valid push in max attempts
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    print(format_summary(summaries))
    if cfg.summary_json:
        write_json(
            cfg.summary_json,
            [
                {
                    "split": s,
                    "dir": str(m.out_dir),
                    "episodes": m.episodes,
                    "kept": m.kept,
                    "collected": m.collected,
                    "seconds": m.seconds,
                    "episodes_per_s": m.episodes_per_s if m.collected else None,
                    "bytes": m.bytes_on_disk,
                }
                for s, m in summaries
            ],
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    """CLI entry: collection (bad values: one line, exit 2; Ctrl-C: one line, exit 130) or
    the ``inspect`` / ``import-real`` subcommands."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "inspect":
        description = "Check and summarise pushing datasets."
        return inspect_main(argv[1:], prog=f"{PROG} inspect", description=description)
    if argv and argv[0] == "import-real":
        description = "Import real-robot trials (SPOTS layout)."
        return import_main(argv[1:], prog=f"{PROG} import-real", description=description)
    cfg = parse_config(
        CollectConfig,
        argv,
        prog=PROG,
        description="Collect TactilePush-v0 pushing datasets (subcommands: inspect DIR, "
        "import-real SRC OUT; each has its own --help).",
    )
    # ValueError: bad arguments found late, or a folder holding another collection
    return run_cli(lambda: collect(cfg), PROG, user_errors=(ValueError,))


def format_summary(rows: list[tuple[str, ShardSummary]]) -> str:
    lines = [
        f"{'split':<12} {'episodes':>8} {'kept':>6} {'new':>6} {'s':>8} {'ep/s':>6} "
        f"{'MB':>8}  folder"
    ]
    for split, m in rows:
        rate = f"{m.episodes_per_s:6.2f}" if m.collected else "     -"
        lines.append(
            f"{split:<12} {m.episodes:>8} {m.kept:>6} {m.collected:>6} "
            f"{m.seconds:>8.1f} {rate} {m.bytes_on_disk / 1e6:>8.1f}  {m.out_dir}"
        )
    return "\n".join(lines)
