"""The result cache: each (checkpoint, ablation) pass is stored in ``OUT/partial/`` under a
fingerprint of everything that determines it, and reused when the fingerprint matches."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from core.io import atomic_write, sha256_bytes
from worldmodel.evaluation.config import RESULTS_VERSION, EvalConfig, Loaded, PassResult


def fingerprint(cfg: EvalConfig, ld: Loaded, ablation: str, context: int, n: int) -> str:
    """sha256 of everything that determines a pass: checkpoint files, data files (size,
    mtime), ablation, windows and the sampling settings."""
    ckpt = Path(ld.path)
    files = ld.meta.get("files") if isinstance(ld.meta, dict) else None
    weights = files if files else {p.name: p.stat().st_mtime_ns for p in sorted(ckpt.glob("*"))}
    data = []
    for p in cfg.data:
        path = Path(p)
        for f in sorted(path.rglob("*")) if path.is_dir() else [path]:
            if f.is_file():
                st = f.stat()
                data.append([str(f.resolve()), st.st_size, st.st_mtime_ns])
    key = {
        "version": RESULTS_VERSION,
        "checkpoint": str(ckpt.resolve()),
        "weights": weights,
        "data": data,
        "ablation": ablation,
        "context": context,
        "n_windows": n,
        **{
            k: getattr(cfg, k)
            for k in (
                "split",
                "horizon",
                "stride",
                "val_fraction",
                "split_seed",
                "n_samples",
                "max_windows",
                "batch_size",
                "seed",
            )
        },
    }
    return sha256_bytes(json.dumps(key, sort_keys=True, default=str).encode())


def partial_path(out: Path, index: int, label: str, ablation: str) -> Path:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", label)
    return out / "partial" / f"{index:02d}-{safe}__{ablation}.npz"


def save_partial(path: Path, fingerprint: str, res: PassResult) -> None:
    """Store one pass's scores under its fingerprint (atomically)."""
    arrays = {
        "fingerprint": np.array(fingerprint),
        "episode": res.episode,
        "start": res.start,
        "activity": res.activity,
        "seconds": np.array(res.seconds),
        **{f"score_{k}": v for k, v in res.scores.items()},
    }
    with atomic_write(path, "wb") as fh:
        np.savez(fh, **arrays)


def load_partial(path: Path, fingerprint: str, label: str, ablation: str) -> PassResult | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["fingerprint"]) != fingerprint:
                return None
            scores = {k[len("score_") :]: z[k] for k in z.files if k.startswith("score_")}
            return PassResult(
                label,
                ablation,
                scores,
                z["episode"],
                z["start"],
                z["activity"],
                float(z["seconds"]),
            )
    except (OSError, ValueError, KeyError):
        # A damaged cache file is recomputed, never half-used.
        return None
