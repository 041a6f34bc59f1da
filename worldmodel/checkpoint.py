"""Checkpoints: a directory with ``config.json`` + ``model.safetensors`` (+ training state).

Layout::

    ckpt/
      config.json           format, checkpoint schema, package version, model name + config,
                            dataset normaliser (Normalizer.to_dict()), data schema version,
                            training provenance (``extra``), sha256 of every tensor file,
                            a random ``checkpoint_id`` and ``config_sha256``, the sha256 of
                            the canonical JSON of every other field of config.json
      model.safetensors     the weights (and buffers) - never a pickled module; its header
                            metadata repeats ``checkpoint_id`` and the model name
      training_state.pt     optional: optimizer / scheduler / RNG / loop counters as plain
                            tensors and dicts, read with ``torch.load(weights_only=True)``

Directories are written to a temporary sibling and swapped in with ``os.replace``, so a crash
leaves either the old or the new checkpoint, never half of one. Loading checks the format,
the schema version, the checksums (config.json's own included, so an edited config is
refused instead of loading as another model), that config.json and the weights were saved
together (a config copied from another checkpoint is reported as a mismatch, not as corrupted
weights), and that the weights fit the model the config describes; any mismatch raises
:class:`CheckpointError` naming the problem.

Checkpoints written before ``config_sha256`` existed load with a :class:`CheckpointWarning`
(their tensor files are still checked); saving them again adds the field.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
import warnings
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from core.io import sha256_bytes, sha256_file, write_text

from . import __version__
from .data import SCHEMA_VERSION as DATA_SCHEMA_VERSION
from .data.normalize import Normalizer
from .models import ModelConfig, WorldModel

FORMAT = "spots-worldmodel-checkpoint"
CHECKPOINT_SCHEMA = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STATE_FILE = "training_state.pt"


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupted, of another version or for another model."""

    def __init__(self, path: str | Path, problem: str) -> None:
        super().__init__(f"checkpoint {path}: {problem}")
        self.path, self.problem = Path(path), problem


CONFIG_CHECKSUM = "config_sha256"


class CheckpointWarning(UserWarning):
    """A checkpoint that loads but lacks an integrity check (written by an older package)."""


def config_checksum(meta: dict[str, Any]) -> str:
    """sha256 of the canonical JSON (sorted keys, no whitespace) of ``meta`` without its
    ``config_sha256`` field: what ``config.json`` stores about itself."""
    body = {k: v for k, v in meta.items() if k != CONFIG_CHECKSUM}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return sha256_bytes(text.encode())


def save(
    directory: str | Path,
    model: WorldModel,
    normalizer: Any = None,
    extra: dict[str, Any] | None = None,
    training_state: dict[str, Any] | None = None,
) -> Path:
    """Write ``model`` (+ normaliser, provenance ``extra``, optional ``training_state``) to
    ``directory`` atomically. ``normalizer``: a ``worldmodel.data.Normalizer``, its dict, or
    None. ``training_state``: tensors / numbers / strings / lists / dicts only."""
    directory = Path(directory)
    if not isinstance(model, WorldModel):
        raise TypeError(f"model must be a WorldModel, got {type(model).__name__}")
    norm = normalizer.to_dict() if hasattr(normalizer, "to_dict") else normalizer
    if norm is not None and not isinstance(norm, dict):
        raise TypeError(f"normalizer must be a Normalizer, a dict or None, got {type(norm)}")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        # The id ties the weights to the config.json written with them (a swapped config
        # is then reported as a mismatch, not as corrupted weights).
        checkpoint_id = uuid.uuid4().hex
        header = {"checkpoint_id": checkpoint_id, "model": model.config.name}
        save_file(tensors, str(tmp / WEIGHTS_FILE), metadata=header)
        files = {WEIGHTS_FILE: sha256_file(tmp / WEIGHTS_FILE)}
        if training_state is not None:
            torch.save(training_state, tmp / STATE_FILE)
            files[STATE_FILE] = sha256_file(tmp / STATE_FILE)
        meta = {
            "checkpoint_id": checkpoint_id,
            "format": FORMAT,
            "checkpoint_schema": CHECKPOINT_SCHEMA,
            "package_version": __version__,
            "torch_version": torch.__version__,
            "model": model.config.name,
            "model_config": model.config.to_dict(),
            "normalizer": norm,
            "data_schema_version": int(DATA_SCHEMA_VERSION),
            "extra": extra or {},
            "files": files,
        }
        meta[CONFIG_CHECKSUM] = config_checksum(meta)
        write_text(tmp / CONFIG_FILE, json.dumps(meta, indent=1, sort_keys=True) + "\n")
        old = None
        if directory.exists():
            old = directory.with_name(f".{directory.name}.old-{os.getpid()}")
            if old.exists():
                shutil.rmtree(old)
            os.replace(directory, old)
        os.replace(tmp, directory)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def read_meta(directory: str | Path) -> dict[str, Any]:
    """``config.json`` of a checkpoint, checked for format and schema version."""
    directory = Path(directory)
    cfg = directory / CONFIG_FILE
    if not directory.is_dir():
        raise CheckpointError(directory, "no such checkpoint directory")
    if not cfg.is_file():
        raise CheckpointError(directory, f"{CONFIG_FILE} is missing")
    try:
        meta = json.loads(cfg.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(directory, f"{CONFIG_FILE} is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointError(directory, f"format is {got!r}, expected {FORMAT!r}")
    if meta.get("checkpoint_schema") != CHECKPOINT_SCHEMA:
        raise CheckpointError(
            directory,
            f"checkpoint schema {meta.get('checkpoint_schema')!r} written by package "
            f"{meta.get('package_version')!r}; this package ({__version__}) reads schema "
            f"{CHECKPOINT_SCHEMA}",
        )
    want = meta.get(CONFIG_CHECKSUM)
    if want is None:
        warnings.warn(
            f"checkpoint {directory}: {CONFIG_FILE} has no {CONFIG_CHECKSUM} (written by package "
            f"{meta.get('package_version')!r}), so edits to it cannot be detected; save the "
            "checkpoint again to add it",
            CheckpointWarning,
            stacklevel=3,
        )
    elif config_checksum(meta) != want:
        raise CheckpointError(
            directory,
            f"{CONFIG_FILE} was modified after saving (its content does not match its "
            f"{CONFIG_CHECKSUM}); restore the original {CONFIG_FILE} or save the model again",
        )
    for key in ("model", "model_config", "files"):
        if key not in meta:
            raise CheckpointError(directory, f"{CONFIG_FILE} lacks {key!r}")
    return meta


def _weights_header(path: Path) -> dict[str, str]:
    """The metadata of a safetensors header ({} if unreadable or absent)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError):
        return {}


def _verify(directory: Path, meta: dict[str, Any], name: str) -> Path:
    path = directory / name
    if not path.is_file():
        raise CheckpointError(directory, f"{name} is missing")
    want = meta["files"].get(name)
    if want is None:
        raise CheckpointError(directory, f"{name} is not listed in {CONFIG_FILE}")
    if sha256_file(path) != want:
        if name == WEIGHTS_FILE and meta.get("checkpoint_id") is not None:
            header = _weights_header(path)
            other = header.get("checkpoint_id")
            if other is not None and other != meta["checkpoint_id"]:
                raise CheckpointError(
                    directory,
                    f"{CONFIG_FILE} and {WEIGHTS_FILE} come from different checkpoints "
                    f"({CONFIG_FILE}: model {meta.get('model')!r}, id {meta['checkpoint_id']}; "
                    f"{WEIGHTS_FILE}: model {header.get('model')!r}, id {other})",
                )
        raise CheckpointError(directory, f"{name} is corrupted (sha256 does not match)")
    return path


def load_state_dict_into(model: WorldModel, directory: str | Path) -> dict[str, Any]:
    """Load a checkpoint's weights into an existing ``model``; refuses another model or
    config with a message listing the differing fields. Returns the meta dict."""
    directory = Path(directory)
    meta = read_meta(directory)
    if meta["model"] != model.config.name:
        raise CheckpointError(
            directory, f"holds model {meta['model']!r}, cannot load into {model.config.name!r}"
        )
    mine = model.config.to_dict()
    diff = {k: (v, mine.get(k)) for k, v in meta["model_config"].items() if mine.get(k) != v}
    if diff:
        shown = ", ".join(f"{k}: checkpoint {a!r} vs model {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(directory, f"model config differs ({shown})")
    path = _verify(directory, meta, WEIGHTS_FILE)
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise CheckpointError(directory, f"{WEIGHTS_FILE} cannot be read ({e})") from None
    own = model.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    shapes = [k for k in own if k in tensors and tensors[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        raise CheckpointError(
            directory,
            f"weights do not fit model {model.config.name!r}: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}, wrong shape {shapes[:5]}",
        )
    model.load_state_dict(tensors, strict=True)
    return meta


def load(
    directory: str | Path, map_location: str | torch.device = "cpu", expected: str | None = None
) -> tuple[WorldModel, Any, dict[str, Any]]:
    """Rebuild the model of a checkpoint. Returns ``(model, normalizer, meta)`` with the model
    in eval mode, ``normalizer`` a ``worldmodel.data.Normalizer`` (None if saved without one)
    and ``meta`` the config.json dict. ``expected``: refuse a checkpoint of another model."""
    directory = Path(directory)
    meta = read_meta(directory)
    if expected is not None and meta["model"] != expected:
        raise CheckpointError(directory, f"holds model {meta['model']!r}, expected {expected!r}")
    try:
        config = ModelConfig.from_dict(meta["model_config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(directory, f"invalid model config ({e})") from None
    model = WorldModel(config)
    load_state_dict_into(model, directory)
    model.to(map_location).eval()
    normalizer = None
    if meta.get("normalizer") is not None:
        try:
            normalizer = Normalizer.from_dict(meta["normalizer"])
        except ValueError as e:
            raise CheckpointError(directory, f"invalid normalizer ({e})") from None
    return model, normalizer, meta


def load_training_state(directory: str | Path) -> dict[str, Any]:
    """The optimizer / scheduler / RNG state saved beside the weights (weights_only=True)."""
    directory = Path(directory)
    meta = read_meta(directory)
    path = _verify(directory, meta, STATE_FILE)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, OSError, EOFError) as e:
        raise CheckpointError(directory, f"{STATE_FILE} cannot be read ({e})") from None
