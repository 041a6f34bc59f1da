"""Train pose-space dynamics heads, one per rung of issue 24's ladder, on branch data.

    python benchmarks/train_dynamics.py --data data/dynamics/r0 --rungs true vision spots svg \\
        --out runs/dynamics --json results/dynamics_r0.json

Every rung (``controller.dynamics.RUNGS``: which feature blocks the head reads) is trained on
the same states, split, budget and seed (``worldmodel.models.dynamics.fit_dynamics``: an
ensemble of GRU heads on the cumulative pose change of every branch), so the rungs differ only
in their inputs. Held-out states (``--val-fraction``, whole states: all their branches) are
scored offline, a quick diagnostic beside the live probe (``ranking_accuracy.py --models
head:DIR``, the acceptance test):

- ``rmse_cm`` / ``rmse_deg``: final position / yaw error of the members' mean (next to
  ``still_cm`` / ``still_deg``, "the object stands still");
- ``rho``: Spearman's rho, per state, of the predicted vs true final distance to the episode's
  goal (p / 2 cm + 0.5 q / 10 deg, the sum form of the cost's goal term), over the states whose
  branches move the box (true final spread >= 0.1 cm), averaged;
- ``spread_ratio_cm`` / ``spread_ratio_deg``: predicted over true spread of the branches' final
  positions (RMS distance from their mean) / yaw changes (std), per state, median;
- ``occluded``: the same over the held-out states whose last confident marker estimate is
  older than the frame (data collected with ``--occlusion``): the pose error at step 10 from
  the last pose the camera saw, next to "the box stands still there".

Each head is written to ``--out/<rung>/`` (config.json with provenance: data files and their
sha256, the world-model checkpoints of belief blocks, fit settings, history, commit, time;
``history.csv``; ``reproduce.npz``: the first 8 held-out states in which some branch moves the
box >= 1 mm (any held-out states if none does), their inputs and the head's outputs, which a
loaded head must reproduce).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from tqdm import tqdm

from benchmarks.arms import world_model_dir
from benchmarks.provenance import code_version, machine_info
from controller.dynamics import (
    BELIEF,
    RUNG_FRAME,
    RUNGS,
    anchor_key,
    build_features,
    feature_names,
    frame_angle,
    rotate,
)
from core.cli import UsageError, cli_main, option
from core.io import atomic_path, check_writable, sha256_file, write_csv, write_json
from worldmodel.checkpoint import read_meta
from worldmodel.models.dynamics import DynamicsConfig, FitConfig, fit_dynamics, save_dynamics

PROG = "train_dynamics"
REPRODUCE_FILE = "reproduce.npz"  # held-out inputs and the head's outputs, for its reproduce test
REPRODUCE_STATES = 8
RAW_KEYS = ("ee_xy", "obj_true", "obj_vision", "vision_stale", "taxels", "prev_action", "patch")


@dataclass
class TrainDynamicsConfig:
    """Data, rungs, budget, outputs."""

    data: list[Path] = option(nargs="+", help="branch-data folders (dynamics_data.py --out)")
    rungs: list[str] = option(
        default_factory=lambda: ["true", "vision", "spots", "svg"],
        nargs="+",
        help=f"ladder rungs: {', '.join(RUNGS)}",
    )
    out: Path = option(Path("runs/dynamics"), help="one head folder per rung under it")
    horizon: int = option(10, help="lookahead steps trained (<= the data's branch horizon)")
    members: int = option(5, help="ensemble members")
    hidden: int = option(256, help="hidden width")
    epochs: int = option(20, help="epochs")
    lr: float = option(1e-3, help="Adam learning rate")
    val_fraction: float = option(0.15, help="held-out share of the states")
    seed: int = option(0, help="split, bootstrap and initialisation seed")
    threads: int = option(2, help="torch threads")
    json: Path | None = option(None, help="write the rungs' figures as JSON")

    def __post_init__(self) -> None:
        bad = [r for r in self.rungs if r not in RUNGS]
        if bad:
            raise ValueError(f"--rungs {bad}: allowed {list(RUNGS)}")
        for name in ("horizon", "members", "hidden", "epochs", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")


def load_branch_data(folders: list[Path]) -> tuple[dict[str, np.ndarray], list[dict]]:
    """All episodes of the folders as arrays over states (S, ...), with each state's
    episode goal under ``goal`` (S, 3) and its episode's index (its file's, in the order
    read) under ``episode`` (S,); and the files read (name, sha256)."""
    parts: dict[str, list[np.ndarray]] = {}
    files, episode = [], []
    for folder in folders:
        paths = sorted(Path(folder).glob("episode-*.npz"))
        if not paths:
            raise UsageError(f"{folder}: no episode-*.npz (collect with dynamics_data.py)")
        for p in paths:
            with np.load(p) as d:
                keys = set(d.files)
                if parts and keys - {"goal", "success", "seed"} != set(parts) - {"goal"}:
                    raise UsageError(f"{p}: its fields {sorted(keys)} differ from the others'")
                n = d["obj_true"].shape[0]
                for k in d.files:
                    if k in ("success", "seed"):
                        continue
                    v = np.repeat(d[k][None], n, 0) if k == "goal" else d[k]
                    parts.setdefault(k, []).append(v)
            episode.append(np.full(n, len(files)))
            files.append({"file": str(p), "sha256": sha256_file(p)})
    return {**{k: np.concatenate(v) for k, v in parts.items()},
            "episode": np.concatenate(episode)}, files  # fmt: skip


def belief_checkpoints(folders: list[Path], names: list[str]) -> dict[str, dict[str, str]]:
    """The world model behind each belief block ``names`` of the data: {name: {"checkpoint",
    "checkpoint_id"}} from the folders' manifests (dynamics_data.py records them); a folder
    collected before the record took the shipped ``checkpoints/<name>``. Folders whose beliefs
    of one name came from different checkpoints are refused: a head would learn from two
    models' features as if they were one."""
    out: dict[str, dict[str, str]] = {}
    for folder in folders:
        mpath = Path(folder) / "manifest.json"
        recorded = json.loads(mpath.read_text()).get("world_models") if mpath.is_file() else None
        for name in names:
            if recorded is None:
                ident = read_meta(world_model_dir(name))["checkpoint_id"]
                got = {"checkpoint": name, "checkpoint_id": ident}
            elif name in recorded:
                got = recorded[name]
            else:
                raise UsageError(f"{folder}: its data records no belief of {name!r} ({mpath})")
            if name in out and out[name]["checkpoint_id"] != got["checkpoint_id"]:
                raise UsageError(
                    f"{folder}: its {name!r} beliefs came from {got['checkpoint']} (id "
                    f"{got['checkpoint_id']}), another folder's from {out[name]['checkpoint']} "
                    f"(id {out[name]['checkpoint_id']}); train on data of one world model"
                )
            out.setdefault(name, got)
    return out


def rung_arrays(data: dict, rung: str, horizon: int) -> dict[str, np.ndarray]:
    """Features (S, F), actions (S, K, T, 2) and targets (S, K, T, 3) in the rung's frame:
    the branches' poses after each step minus the rung's anchor (``anchor_key``)."""
    blocks, frame = RUNGS[rung], RUNG_FRAME.get(rung, "object")
    if data["actions"].shape[2] < horizon:
        raise UsageError(f"--horizon {horizon}: the data's branches have "
                         f"{data['actions'].shape[2]} steps")  # fmt: skip
    s = data["obj_true"].shape[0]
    feats, acts, targ, ths = [], [], [], []
    for i in range(s):
        raw = {k: data[k][i] for k in data if k in RAW_KEYS or k.startswith("belief_")}
        feats.append(build_features(raw, blocks, frame))
        th = frame_angle(raw, blocks, frame)
        ths.append(th)
        a = data["actions"][i, :, :horizon].astype(np.float64)
        acts.append(rotate(a, -th))
        # Relative to the rung's anchor (the pose a prediction is added to): the true pose,
        # or the last confident marker estimate, which under occlusion lags the truth, so a
        # head must then also predict the unseen motion since (from its belief and taxels).
        d = data["outcome"][i, :, :horizon].astype(np.float64) - raw[anchor_key(blocks)]
        d[..., 2] = np.arctan2(np.sin(d[..., 2]), np.cos(d[..., 2]))
        d[..., :2] = rotate(d[..., :2], -th)
        targ.append(d)
    raw0 = {k: data[k][0] for k in data if k in RAW_KEYS or k.startswith("belief_")}
    return {
        "features": np.stack(feats).astype(np.float32),
        "actions": np.stack(acts).astype(np.float32),
        "targets": np.stack(targ).astype(np.float32),
        "theta": np.asarray(ths),
        "names": feature_names(blocks, raw0),
        "blocks": blocks,
        "frame": frame,
    }


def goal_distance(pose: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """p / 2 cm + 0.5 q / 10 deg of poses (..., 3) to a goal (3,)."""
    p = np.linalg.norm(pose[..., :2] - goal[:2], axis=-1) / 0.02
    q = np.abs(np.arctan2(np.sin(pose[..., 2] - goal[2]), np.cos(pose[..., 2] - goal[2])))
    return p + 0.5 * q / np.radians(10.0)


def offline_scores(model, arr: dict, data: dict, states: np.ndarray) -> dict[str, float]:
    """The held-out figures of the module docstring."""
    rmse_p, rmse_q, still_p, still_q, rhos, r_cm, r_deg = [], [], [], [], [], [], []
    for i in states:
        f = torch.from_numpy(arr["features"][i])
        a = torch.from_numpy(arr["actions"][i])
        mean, _ = model.predict(f, a)
        pred = mean[:, -1].double().numpy()
        true = arr["targets"][i][:, -1].astype(np.float64)
        rmse_p.append(np.linalg.norm(pred[:, :2] - true[:, :2], axis=1) ** 2)
        rmse_q.append(np.degrees(pred[:, 2] - true[:, 2]) ** 2)
        still_p.append(np.linalg.norm(true[:, :2], axis=1) ** 2)
        still_q.append(np.degrees(true[:, 2]) ** 2)
        sp = np.sqrt(((true[:, :2] - true[:, :2].mean(0)) ** 2).sum(1).mean())
        if sp < 1e-3:
            continue
        spp = np.sqrt(((pred[:, :2] - pred[:, :2].mean(0)) ** 2).sum(1).mean())
        r_cm.append(spp / sp)
        if np.std(true[:, 2]) > 0:
            r_deg.append(np.std(pred[:, 2]) / np.std(true[:, 2]))
        th = arr["theta"][i]
        obj = np.asarray(data[anchor_key(arr["blocks"])][i], np.float64)

        def world(d: np.ndarray, obj=obj, th=th) -> np.ndarray:
            return np.concatenate([obj[:2] + rotate(d[:, :2], th), obj[2:] + d[:, 2:]], 1)

        g = data["goal"][i]
        rho = spearmanr(goal_distance(world(pred), g), goal_distance(world(true), g)).statistic
        rhos.append(0.0 if np.isnan(rho) else rho)
    cat = np.concatenate
    return {
        "rmse_cm": 100 * float(np.sqrt(cat(rmse_p).mean())),
        "still_cm": 100 * float(np.sqrt(cat(still_p).mean())),
        "rmse_deg": float(np.sqrt(cat(rmse_q).mean())),
        "still_deg": float(np.sqrt(cat(still_q).mean())),
        "rho": float(np.mean(rhos)) if rhos else float("nan"),
        "spread_ratio_cm": float(np.median(r_cm)) if r_cm else float("nan"),
        "spread_ratio_deg": float(np.median(r_deg)) if r_deg else float("nan"),
        "moving_states": len(rhos),
        "states": len(states),
    }


def write_reproduce(path: Path, model, arr: dict, states: np.ndarray) -> None:
    """Held-out states' features (n, F), actions (n, K, T, 2), true targets and the head's
    predicted mean (n, K, T, 3), written atomically: a loaded head must reproduce them."""
    pred = np.stack([
        model.predict(torch.from_numpy(arr["features"][i]), torch.from_numpy(arr["actions"][i]))[0]
        .numpy() for i in states
    ])  # fmt: skip
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, states=states, features=arr["features"][states],
                            actions=arr["actions"][states], targets=arr["targets"][states],
                            predicted=pred)  # fmt: skip


def run(cfg: TrainDynamicsConfig) -> dict:
    if cfg.json is not None:
        check_writable(cfg.json, "--json")
    torch.set_num_threads(cfg.threads)
    data, files = load_branch_data(cfg.data)
    s = data["obj_true"].shape[0]
    fit = FitConfig(epochs=cfg.epochs, lr=cfg.lr, val_fraction=cfg.val_fraction, seed=cfg.seed)
    val = torch.randperm(s, generator=torch.Generator().manual_seed(cfg.seed))
    val = val[: round(cfg.val_fraction * s)].numpy()  # the same split fit_dynamics holds out
    print(f"{s} states x {data['actions'].shape[1]} branches from {len(files)} episodes")
    blocks = {b for r in cfg.rungs for b in RUNGS[r]}
    beliefs = sorted(b[len(BELIEF) :] for b in blocks if b.startswith(BELIEF))
    belief_sources = belief_checkpoints(cfg.data, beliefs)
    rows = []
    for rung in cfg.rungs:
        arr = rung_arrays(data, rung, cfg.horizon)
        dc = DynamicsConfig(
            feature_names=arr["names"], horizon=cfg.horizon, hidden=cfg.hidden,
            members=cfg.members, frame=arr["frame"], blocks=arr["blocks"],
        )  # fmt: skip
        bar = tqdm(total=cfg.epochs, desc=f"{PROG} {rung}")

        def tick(epoch, row, bar=bar):
            bar.update(1)
            bar.set_postfix(val=f"{row['val_mse']:.2e}")

        t0 = time.perf_counter()
        model, history = fit_dynamics(dc, arr["features"], arr["actions"], arr["targets"], fit,
                                      progress=tick)  # fmt: skip
        bar.close()
        wall = time.perf_counter() - t0
        scores = offline_scores(model, arr, data, val)
        stale = val[data["vision_stale"][val] > 0]  # held-out states the camera did not see
        if len(stale):
            scores["occluded"] = offline_scores(model, arr, data, stale)
        wms = {
            b[len(BELIEF) :]: belief_sources[b[len(BELIEF) :]]
            for b in arr["blocks"]
            if b.startswith(BELIEF)
        }
        extra = {
            "rung": rung,
            "world_models": wms,
            "data": files,
            "fit": asdict(fit),
            "history": history,
            "val_scores": scores,
            "train_wall_s": wall,
            "command": " ".join(sys.argv),
            "code_version": code_version(),
            "machine": machine_info(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        out = save_dynamics(cfg.out / rung, model, extra)
        write_csv(out / "history.csv", history)
        moving = [i for i in val if np.abs(arr["targets"][i][:, -1, :2]).max() >= 1e-3]
        keep = np.asarray((moving or list(val) or [0])[:REPRODUCE_STATES])
        write_reproduce(out / REPRODUCE_FILE, model, arr, keep)
        rows.append({"rung": rung, "features": len(arr["names"]), **scores, "train_s": wall})
        print(f"wrote {out}")
    print(f"\n{'rung':<14}{'F':>5}{'rmse cm':>9}{'still':>7}{'rmse deg':>9}{'still':>7}"
          f"{'rho':>7}{'ratio cm':>9}{'ratio deg':>10}{'train s':>9}")  # fmt: skip
    for r in rows:
        print(
            f"{r['rung']:<14}{r['features']:>5}{r['rmse_cm']:>9.2f}{r['still_cm']:>7.2f}"
            f"{r['rmse_deg']:>9.2f}{r['still_deg']:>7.2f}{r['rho']:>7.2f}"
            f"{r['spread_ratio_cm']:>9.2f}{r['spread_ratio_deg']:>10.2f}{r['train_s']:>9.0f}"
        )
    for r in (r for r in rows if "occluded" in r):
        o = r["occluded"]
        print(f"{r['rung']}, {o['states']} occluded held-out states: {o['rmse_cm']:.2f} cm "
              f"(still {o['still_cm']:.2f}), {o['rmse_deg']:.2f} deg (still "
              f"{o['still_deg']:.2f}), rho {o['rho']:.2f}")  # fmt: skip
    result = {"config": asdict(cfg), "states": s, "rows": rows}
    if cfg.json is not None:
        write_json(cfg.json, json.loads(json.dumps(result, default=str)))
        print(f"wrote {cfg.json}")
    return result


def main(argv: list[str] | None = None) -> int:
    return cli_main(TrainDynamicsConfig, run, argv, prog=PROG, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
