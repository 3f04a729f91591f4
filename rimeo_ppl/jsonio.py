"""JSON files of the library: options and results as plain data, written atomically."""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from .data import atomic_write

__all__ = ["json_ready", "write_json"]


def json_ready(d: dict, *, strict: bool = False) -> dict:
    """``d`` with its tensor and numpy array values as nested lists; ``strict``: raise
    ``TypeError`` for a value JSON cannot hold (what a saved file must refuse)."""
    out = {}
    for k, v in d.items():
        if torch.is_tensor(v) or isinstance(v, np.ndarray):
            v = v.tolist()
        if strict:
            json.dumps(v)
        out[k] = v
    return out


def write_json(path: str | os.PathLike, obj) -> None:
    """``obj`` as indented JSON text at ``path``, atomically (:func:`.data.atomic_write`)."""
    text = json.dumps(obj, indent=1)
    atomic_write(path, lambda fh: fh.write(text.encode()))
