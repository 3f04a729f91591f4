"""A sweep's grid (``rimeo sweep --grid KEY=V1,V2``): one experiment spec per point.

Keys are experiment parameters (:data:`GRID_FIELDS`) and learner options (``option.KEY``
for every selected method that has the option, ``option.METHOD:KEY`` for one)."""

from __future__ import annotations

import itertools
import json
import os
import re
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from .spec import Cell, ExperimentError, ExperimentSpec, learner_options

__all__ = ["CELLS", "GRID_FIELDS", "cell_folder", "grid_cells", "parse_grid", "split_values",
           "value_text"]

#: Experiment parameters a grid may vary (an ``option.KEY`` varies a learner option).
GRID_FIELDS = ("noise", "seed", "sessions", "trajectories", "length", "labelled")
OPTION = "option."
#: The sweep folder's subfolder of cells.
CELLS = "cells"


def split_values(text: str) -> list[str]:
    """``"0,0.1,[1, 2]"`` -> ``["0", "0.1", "[1, 2]"]``: commas outside brackets and
    quotes separate values."""
    out, depth, cur, quote = [], 0, [], False
    for ch in text:
        if ch == '"':
            quote = not quote
        elif not quote and ch in "[{":
            depth += 1
        elif not quote and ch in "]}":
            depth -= 1
        if ch == "," and depth == 0 and not quote:
            out.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    out.append("".join(cur).strip())
    return out


def _json_or_text(raw: str):
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def parse_grid(text: str, validators: dict | None = None) -> tuple[str, tuple]:
    """``KEY=V1,V2,...`` -> ``(KEY, values)``; ``KEY`` is one of :data:`GRID_FIELDS`
    (values checked by ``validators[KEY]``, a function of the text) or ``option.KEY`` /
    ``option.METHOD:KEY`` (values read as JSON, else as plain strings).  Raises
    ``ValueError`` naming the problem."""
    if "=" not in text:
        raise ExperimentError(f"expected KEY=V1,V2,..., got {text!r}")
    key, raw = (s.strip() for s in text.split("=", 1))
    values = split_values(raw)
    if not raw or any(v == "" for v in values):
        raise ExperimentError(f"{key}: empty value in {raw!r}")
    if key.startswith(OPTION):
        method, _, name = key[len(OPTION):].rpartition(":")
        if not name.isidentifier():
            raise ExperimentError(f"{key}: not an option name: {name!r}")
        parsed = tuple(_json_or_text(v) for v in values)
    elif key in GRID_FIELDS:
        check = (validators or {}).get(key, _json_or_text)
        parsed = tuple(check(v) for v in values)
    else:
        raise ExperimentError(f"cannot sweep {key!r}: choose from {', '.join(GRID_FIELDS)} or "
                         f"option.KEY / option.METHOD:KEY")
    if len({json.dumps(v, sort_keys=True) for v in parsed}) != len(parsed):
        raise ExperimentError(f"{key}: repeated value in {raw!r}")
    return key, parsed


def value_text(value) -> str:
    """A parameter's value as text: JSON, strings unquoted."""
    return value if isinstance(value, str) else json.dumps(value)


def cell_folder(params: dict) -> str:
    """``noise=0.1,option.confidence_scale=0.25`` (characters outside ``[A-Za-z0-9._=,+-]``
    become ``_``)."""
    text = ",".join(f"{k}={value_text(v)}" for k, v in params.items())
    return re.sub(r"[^A-Za-z0-9._=,+\-]", "_", text) or "base"


def _check_grid(grid: list) -> list[str]:
    keys = [k for k, _ in grid]
    if not grid:
        raise ExperimentError("an empty grid: give at least one KEY=V1,V2,...")
    for k, vals in grid:
        if isinstance(vals, (str, bytes)) or len(vals) == 0:
            raise ExperimentError(f"{k}: an empty value list (the sweep would have no cells)")
    if len(set(keys)) != len(keys):
        raise ExperimentError(f"a grid key appears twice: {keys}")
    return keys


def grid_cells(base: ExperimentSpec, grid: Sequence[tuple[str, Sequence]],
               out: str | os.PathLike | None, options: Sequence[tuple] = ()) -> list[Cell]:
    """One :class:`.spec.Cell` per point of the grid (the last key varies fastest).

    ``options``: fixed ``(method or None, key, value)`` learner options (``--option``);
    a grid's ``option.[METHOD:]KEY`` is applied over them.  Options are checked by name
    against each method (:func:`.spec.learner_options`; ``ValueError``)."""
    grid = list(grid)
    keys = _check_grid(grid)
    cells, folders = [], {}
    for combo in itertools.product(*(vals for _, vals in grid)):
        params = dict(zip(keys, combo))
        fields = {k: v for k, v in params.items() if not k.startswith(OPTION)}
        opts = list(options)
        for k, v in params.items():
            if k.startswith(OPTION):
                method, _, name = k[len(OPTION):].rpartition(":")
                opts.append((method or None, name, v))
        method_options = learner_options(base.methods, opts)
        merged = {m: {**base.method_options.get(m, {}), **method_options.get(m, {})}
                  for m in set(base.method_options) | set(method_options)}
        spec = replace(base, **fields, method_options=merged)
        folder = cell_folder(params)
        if folder in folders:
            raise ExperimentError(f"cells {folders[folder]} and {params} share the folder "
                             f"{folder!r}")
        folders[folder] = params
        label = ",".join(f"{k}={value_text(v)}" for k, v in params.items()) or base.name
        cells.append(Cell(spec, None if out is None else Path(out) / CELLS / folder, label,
                          params))
    return cells
