"""Small-model checkpoint directories: config.json (format, schema, config, provenance, the
weights' sha256) + model.safetensors, written atomically and checked on load.

The pose-space dynamics heads (``worldmodel.models.dynamics``) and the touch step model
(``worldmodel.models.touch_step``) are stored this way; each names its own ``fmt`` so that one
kind's directory is refused by the other's loader.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from core.io import sha256_file, write_text

CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"


def save_module_dir(directory: str | Path, module: torch.nn.Module, fmt: str, schema: int,
                    config: dict[str, Any], extra: dict | None = None) -> Path:  # fmt: skip
    """Write ``module``'s state dict and ``config`` to ``directory`` atomically (a temporary
    sibling swapped in, so a reader never sees half a directory)."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        tensors = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
        save_file(tensors, str(tmp / WEIGHTS_FILE), metadata={"format": fmt})
        meta = {
            "format": fmt,
            "schema": schema,
            "config": config,
            "extra": extra or {},
            "files": {WEIGHTS_FILE: sha256_file(tmp / WEIGHTS_FILE)},
        }
        write_text(tmp / CONFIG_FILE, json.dumps(meta, indent=1, sort_keys=True) + "\n")
        if directory.exists():
            old = directory.with_name(f".{directory.name}.old-{os.getpid()}")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(directory, old)
            os.replace(tmp, directory)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def read_module_meta(directory: str | Path, fmt: str, schema: int, what: str) -> dict[str, Any]:
    """config.json of a ``what`` directory (e.g. "dynamics-head"), checked for format and
    schema."""
    p = Path(directory) / CONFIG_FILE
    if not p.is_file():
        raise ValueError(f"{directory}: no {CONFIG_FILE}; not a {what} directory")
    try:
        meta = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    if meta.get("format") != fmt or meta.get("schema") != schema:
        raise ValueError(
            f"{p}: format {meta.get('format')!r} schema {meta.get('schema')!r}; expected "
            f"{fmt!r} schema {schema}"
        )
    return meta


def load_module_weights(directory: str | Path, meta: dict[str, Any], module: torch.nn.Module,
                        what: str) -> None:  # fmt: skip
    """Load the directory's weights into ``module`` (strict); a missing, changed, truncated
    or mismatched weights file is refused with a ValueError naming it."""
    w = Path(directory) / WEIGHTS_FILE
    if not w.is_file():
        raise ValueError(f"{directory}: {WEIGHTS_FILE} is missing")
    if sha256_file(w) != meta["files"].get(WEIGHTS_FILE):
        raise ValueError(f"{w}: sha256 differs from config.json's (corrupted or swapped)")
    try:
        module.load_state_dict(load_file(str(w)), strict=True)
    except (SafetensorError, RuntimeError) as e:
        raise ValueError(f"{w}: does not fit the {what} config.json describes ({e})") from None
    module.eval()
