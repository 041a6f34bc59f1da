"""Pushing datasets: HDF5 schema, writer/reader, training windows, normaliser, ablations.

Readable without MuJoCo or gymnasium (people train on real-robot data without a
simulator). The torch-based parts (PushDataset, Normalizer, ablations) import lazily so
the collection side can write files without importing torch.
"""

from __future__ import annotations

from typing import Any

from worldmodel.data.schema import FIELDS, SCHEMA_VERSION, DataFormatError
from worldmodel.data.storage import EpisodeReader, EpisodeWriter, find_files

_LAZY = {
    "PushDataset": "worldmodel.data.dataset",
    "split_trials": "worldmodel.data.dataset",
    "Normalizer": "worldmodel.data.normalize",
    "anaesthetise": "worldmodel.data.ablation",
    "occlude": "worldmodel.data.ablation",
    "import_real": "worldmodel.data.importer",
    "inspect_dataset": "worldmodel.data.inspection",
}

__all__ = [
    "FIELDS",
    "SCHEMA_VERSION",
    "DataFormatError",
    "EpisodeReader",
    "EpisodeWriter",
    "find_files",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'worldmodel.data' has no attribute {name!r}")
