"""Parameter sweeps: a Cartesian grid of experiments (``rimeo sweep``).

``rimeo sweep onion-sim --grid noise=0,0.1,0.3 --grid option.confidence_scale=0.25,0.5``
runs one experiment per grid point (a *cell*) over experiment parameters
(:data:`GRID_FIELDS`: noise, sizes, seed) and learner options (``option.KEY`` for every
selected method that has the option, ``option.METHOD:KEY`` for one), on one executor with
one progress bar over all cells and runs.

Output (``OUT/``):

* ``cells/KEY=VALUE,.../``: each cell's experiment folder (``results.csv``, ``runs.npz``,
  ``results.json``, figures, and its shards under ``runs/``), written as soon as the cell
  is complete;
* ``sweep.json``: the experiment, the grid and each cell's parameters and folder;
* ``results.csv``: the merged tidy table, columns ``experiment, <grid keys...>, method,
  run, session, metric, value`` (a parameter's value as JSON text);
* ``final_<metric>_vs_<key>.png`` per grid key: the final-session value (LBA, KL, and any
  evaluation of the final policy) against the parameter, mean with its 95% band over
  runs, one line per method, one panel per combination of the other keys' values.

The sweep is resumable as a whole: every cell keeps its shards, and the same command
skips what is finished (a grid with more values reuses the cells it shares).
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import logging
import math
import os
import re
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..data import atomic_write
from .runner import ExperimentSpec, merge, summarize, tidy_rows, write_results
from .schedule import Cell, execute, prepare_output

__all__ = [
    "GRID_FIELDS",
    "cell_folder",
    "grid_cells",
    "parse_grid",
    "plot_sweep",
    "read_sweep_csv",
    "run_sweep",
    "split_values",
    "sweep_bands",
    "sweep_figures",
]

log = logging.getLogger("rimeo_ppl.experiments")

#: Experiment parameters a grid may vary (an ``option.KEY`` varies a learner option).
GRID_FIELDS = ("noise", "seed", "sessions", "trajectories", "length")
OPTION = "option."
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
        raise ValueError(f"expected KEY=V1,V2,..., got {text!r}")
    key, raw = (s.strip() for s in text.split("=", 1))
    values = split_values(raw)
    if not raw or any(v == "" for v in values):
        raise ValueError(f"{key}: empty value in {raw!r}")
    if key.startswith(OPTION):
        method, _, name = key[len(OPTION):].rpartition(":")
        if not name.isidentifier():
            raise ValueError(f"{key}: not an option name: {name!r}")
        parsed = tuple(_json_or_text(v) for v in values)
    elif key in GRID_FIELDS:
        check = (validators or {}).get(key, _json_or_text)
        parsed = tuple(check(v) for v in values)
    else:
        raise ValueError(f"cannot sweep {key!r}: choose from {', '.join(GRID_FIELDS)} or "
                         f"option.KEY / option.METHOD:KEY")
    if len({json.dumps(v, sort_keys=True) for v in parsed}) != len(parsed):
        raise ValueError(f"{key}: repeated value in {raw!r}")
    return key, parsed


def value_text(value) -> str:
    """A parameter's value as text: JSON, strings unquoted."""
    return value if isinstance(value, str) else json.dumps(value)


def cell_folder(params: dict) -> str:
    """``noise=0.1,option.confidence_scale=0.25`` (characters outside ``[A-Za-z0-9._=,+-]``
    become ``_``)."""
    text = ",".join(f"{k}={value_text(v)}" for k, v in params.items())
    return re.sub(r"[^A-Za-z0-9._=,+\-]", "_", text) or "base"


def grid_cells(base: ExperimentSpec, grid: Sequence[tuple[str, Sequence]],
               out: str | os.PathLike | None, options: Sequence[tuple] = ()) -> list[Cell]:
    """One :class:`.schedule.Cell` per point of the grid (the last key varies fastest).

    ``options``: fixed ``(method or None, key, value)`` learner options (``--option``);
    a grid's ``option.[METHOD:]KEY`` is applied over them.  Options are checked by name
    against each method (:func:`.cli.learner_options`; ``ValueError``)."""
    from .cli import learner_options

    grid = list(grid)
    keys = [k for k, _ in grid]
    if not grid:
        raise ValueError("an empty grid: give at least one KEY=V1,V2,...")
    for k, vals in grid:
        if isinstance(vals, (str, bytes)) or len(vals) == 0:
            raise ValueError(f"{k}: an empty value list (the sweep would have no cells)")
    if len(set(keys)) != len(keys):
        raise ValueError(f"a grid key appears twice: {keys}")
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
            raise ValueError(f"cells {folders[folder]} and {params} share the folder "
                             f"{folder!r}")
        folders[folder] = params
        label = ",".join(f"{k}={value_text(v)}" for k, v in params.items()) or base.name
        cells.append(Cell(spec, None if out is None else Path(out) / CELLS / folder, label,
                          params))
    return cells


def _up_to_date(folder: Path) -> bool:
    """A cell folder whose merged files are newer than every shard."""
    files = [folder / n for n in ("results.csv", "runs.npz", "results.json")]
    if not all(f.exists() for f in files):
        return False
    shards = list((folder / "runs").glob("run-*.npz"))
    newest = max((s.stat().st_mtime for s in shards), default=0.0)
    return min(f.stat().st_mtime for f in files) >= newest


def sweep_rows(cells: Sequence[Cell], results: Sequence[dict]) -> list[tuple]:
    """The merged tidy rows: ``(experiment, *cell values, method, run, session, metric,
    value)``."""
    rows = []
    for cell, res in zip(cells, results):
        vals = tuple(value_text(v) for v in cell.params.values())
        rows += [(e, *vals, m, r, s, metric, v)
                 for e, m, r, s, metric, v in tidy_rows(res)]
    return rows


def _csv_text(keys: Sequence[str], rows: Sequence[tuple]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["experiment", *keys, "method", "run", "session", "metric", "value"])
    n = len(keys)
    for row in rows:
        s, v = row[3 + n], row[5 + n]
        w.writerow([*row[:3 + n], "" if s is None else s, row[4 + n], repr(float(v))])
    return buf.getvalue()


def run_sweep(base: ExperimentSpec, grid: Sequence[tuple[str, Sequence]],
              out: str | os.PathLike, *, options: Sequence[tuple] = (),
              executor: Any = "local", jobs: int | None = None, address: str | None = None,
              retries: int = 1, progress: bool = True, plots: bool = True,
              fresh: bool = False) -> dict[str, Any]:
    """Run the grid (module docstring) and write ``OUT``; returns ``{"experiment",
    "grid", "cells": [{"params", "folder", "summary"}], "wall_seconds"}`` (``summary``:
    :func:`.runner.summarize` of the cell)."""
    t0 = time.perf_counter()
    grid = list(grid)
    grid_cells(base, grid, None, options)  # the grid's own errors before the folder's
    out = prepare_output(out, shards=False)
    cells = grid_cells(base, grid, out, options)
    keys = [k for k, _ in grid]
    info = {"experiment": base.name, "base": base.config(),
            "grid": {k: list(v) for k, v in grid},
            "cells": [{"params": c.params, "folder": str(c.out.relative_to(out))}
                      for c in cells]}
    _write_json(out / "sweep.json", info)
    log.info("sweep %s: %d cells x %d runs (%s)", base.name, len(cells), base.runs,
             " x ".join(f"{k} {len(v)}" for k, v in grid))

    def write_cell(ci: int, per_run) -> None:
        cell = cells[ci]
        if _up_to_date(cell.out):
            return
        merged = merge(per_run, cell.spec)
        write_results(cell.spec, merged.runs, cell.out, results=merged.to_dict(),
                      plots=plots)

    per_cell = execute(cells, executor, jobs=jobs, address=address, retries=retries,
                       progress=progress, fresh=fresh, desc=f"sweep {base.name}",
                       on_cell_done=write_cell)
    results = [merge(runs, c.spec).to_dict() for c, runs in zip(cells, per_cell)]
    text = _csv_text(keys, sweep_rows(cells, results))
    atomic_write(out / "results.csv", lambda fh: fh.write(text.encode()))
    if plots:
        plot_sweep(out)
    log.info("sweep %s: wrote %s", base.name, out)
    return {"experiment": base.name, "grid": info["grid"],
            "cells": [{"params": c.params, "folder": str(c.out), "summary": summarize(r)}
                      for c, r in zip(cells, results)],
            "wall_seconds": time.perf_counter() - t0}


def _write_json(path: Path, obj) -> None:
    text = json.dumps(obj, indent=1)
    atomic_write(path, lambda fh: fh.write(text.encode()))


# ---------------------------------------------------------------------- figures
def read_sweep_csv(path: str | os.PathLike) -> tuple[list[str], dict[str, np.ndarray]]:
    """``(grid keys, columns)`` of a sweep's ``results.csv`` (``session`` NaN for the
    evaluations of the final policy; the grid columns as text)."""
    from .plots import ResultsFileError

    path = Path(path)
    try:
        with open(path, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            tail = ["method", "run", "session", "metric", "value"]
            if not header or header[0] != "experiment" or header[-5:] != tail:
                raise ResultsFileError(f"{path}: not a sweep table (header {header})")
            keys = header[1:-5]
            rows = list(reader)
            if not rows:
                raise ResultsFileError(f"{path}: no rows (only the header): the sweep has "
                                       "no finished cell yet")
    except FileNotFoundError:
        raise ResultsFileError(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ResultsFileError(f"{path}: unreadable ({exc})") from None
    n = len(keys)
    try:
        cols = {"experiment": np.array([r[0] for r in rows], dtype=str)}
        for i, k in enumerate(keys):
            cols[k] = np.array([r[1 + i] for r in rows], dtype=str)
        cols["method"] = np.array([r[1 + n] for r in rows], dtype=str)
        cols["run"] = np.array([int(r[2 + n]) for r in rows], dtype=np.int64)
        cols["session"] = np.array([np.nan if r[3 + n] == "" else float(r[3 + n])
                                    for r in rows])
        cols["metric"] = np.array([r[4 + n] for r in rows], dtype=str)
        cols["value"] = np.array([float(r[5 + n]) for r in rows])
    except (ValueError, IndexError) as exc:
        raise ResultsFileError(f"{path}: malformed row ({exc})") from None
    return keys, cols


def final_values(cols: dict, mask: np.ndarray, metric: str) -> np.ndarray:
    """Per run, the metric's last-session value (or its evaluation, ``session`` NaN)."""
    sel = mask & (cols["metric"] == metric)
    runs = cols["run"][sel]
    sess = np.nan_to_num(cols["session"][sel], nan=0.0)
    vals = cols["value"][sel]
    out = []
    for r in np.unique(runs):
        i = np.flatnonzero(runs == r)
        out.append(vals[i[np.argmax(sess[i])]])
    return np.asarray(out, dtype=np.float64)


def _numeric(texts: Sequence[str]) -> list[float] | None:
    try:
        vals = [json.loads(t) for t in texts]
    except ValueError:
        return None
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return [float(v) for v in vals]
    return None


#: Final-policy metrics drawn against each parameter (when present).
SWEEP_METRICS = (("lba", "final LBA"), ("kl", "final KL(P || P*)"),
                 ("breach_success_rate", "breach success rate"))


def sweep_bands(cols: dict, keys: Sequence[str], key: str, metric: str) -> list[dict]:
    """The points of ``final_<metric>_vs_<key>.png``: per combination of the other keys'
    values (``others``), method and value of ``key`` (``x_text``; ``x`` numeric when
    every value is a number, else its position), the mean and 95% band (``lo``, ``hi``;
    :func:`.plots.session_band`) over runs of the final value, and ``n`` runs."""
    from .plots import _methods, session_band

    xs_text = list(dict.fromkeys(cols[key].tolist()))
    numeric = _numeric(xs_text)
    order = np.argsort(numeric, kind="stable") if numeric is not None \
        else np.arange(len(xs_text))
    xs_text = [xs_text[i] for i in order]
    xs = [numeric[i] for i in order] if numeric is not None else list(range(len(xs_text)))
    others = [k for k in keys if k != key]
    combos = list(dict.fromkeys(zip(*(cols[k].tolist() for k in others)))) if others \
        else [()]
    points = []
    for combo in combos:
        base = np.ones(len(cols["run"]), dtype=bool)
        for k, v in zip(others, combo):
            base &= cols[k] == v
        for m in _methods(cols):
            for x, xt in zip(xs, xs_text):
                v = final_values(cols, base & (cols[key] == xt) & (cols["method"] == m),
                                 metric)
                if not v.size:
                    continue
                mu, lo, hi = session_band(v[:, None], metric)
                points.append({"others": dict(zip(others, combo)), "method": m,
                               "x_text": xt, "x": x, "mean": float(mu[0]),
                               "lo": float(lo[0]), "hi": float(hi[0]), "n": int(v.size)})
    return points


def sweep_figures(sweep_dir: str | os.PathLike) -> dict[str, object]:
    """``{file name: Figure}`` of a sweep folder (:func:`plot_sweep` writes them): one
    panel per combination of the other keys, every panel on the same y-range."""
    from .plots import _figure, _legend_outside, draw_band, kl_linthresh, symlog_axis

    keys, cols = read_sweep_csv(Path(sweep_dir) / "results.csv")
    name = str(cols["experiment"][0]) if len(cols["experiment"]) else ""
    figures = {}
    for key in keys:
        for metric, label in SWEEP_METRICS:
            if not (cols["metric"] == metric).any():
                continue
            points = sweep_bands(cols, keys, key, metric)
            combos = list(dict.fromkeys(tuple(p["others"].items()) for p in points))
            ncols = min(len(combos), 3)
            nrows = math.ceil(len(combos) / ncols)
            fig = _figure(width=3.6 * ncols + 1.8, height=3.0 * nrows + 0.8)
            fig.set_layout_engine("constrained")
            axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
            methods = list(dict.fromkeys(p["method"] for p in points))
            means = [np.array([p["mean"] for p in points if p["method"] == m])
                     for m in methods]
            for ax, combo in zip(axes, combos):
                mine = [p for p in points if tuple(p["others"].items()) == combo]
                for i, m in enumerate(methods):
                    line = [p for p in mine if p["method"] == m]
                    if not line:
                        continue
                    draw_band(ax, [p["x"] for p in line], [p["mean"] for p in line],
                              [p["lo"] for p in line], [p["hi"] for p in line], m, i,
                              len(methods))
                if not isinstance(mine[0]["x"], float):  # categorical values
                    ticks = list(dict.fromkeys((p["x"], p["x_text"]) for p in mine))
                    ax.set_xticks([t for t, _ in ticks])
                    ax.set_xticklabels([t for _, t in ticks], rotation=30, ha="right",
                                       fontsize=7)
                else:  # ticks at the swept values
                    ax.set_xticks(sorted({p["x"] for p in mine}))
                ax.set_xlabel(key)
                ax.set_ylabel(label)
                if combo:
                    ax.set_title(", ".join(f"{k}={v}" for k, v in combo), fontsize=8)
                ax.grid(alpha=0.3)
            # one y-range for every panel (from every panel's data)
            lows = [p["lo"] for p in points if math.isfinite(p["lo"])]
            highs = [p["hi"] for p in points if math.isfinite(p["hi"])]
            for ax in axes[:len(combos)]:
                if metric in ("lba", "breach_success_rate"):  # zoomed on the data
                    ax.set_ylim(max(-0.02, min(lows, default=0.0) - 0.05), 1.02)
                elif metric == "kl":  # as kl.png: the oracle's ~0 stays visible
                    symlog_axis(ax, kl_linthresh(means), max(max(highs, default=0.0),
                                                             1e-12) * 1.3)
                elif lows and highs:
                    pad = 0.05 * (max(highs) - min(lows) or 1.0)
                    ax.set_ylim(min(lows) - pad, max(highs) + pad)
            for ax in axes[len(combos):]:
                ax.set_visible(False)
            _legend_outside(axes[ncols - 1])
            n = max(p["n"] for p in points)
            fig.suptitle(f"{name}: {label} vs {key}\nmean ± 95% CI over {n} run"
                         f"{'s' if n != 1 else ''} per point", fontsize=10)
            safe = re.sub(r"[^A-Za-z0-9._=+\-]", "_", key)
            figures[f"final_{metric}_vs_{safe}.png"] = fig
    return figures


def plot_sweep(sweep_dir: str | os.PathLike, dest: str | os.PathLike | None = None
               ) -> list[Path]:
    """``final_<metric>_vs_<key>.png`` of a sweep folder (module docstring), from its
    ``results.csv`` alone (:func:`sweep_bands`); returns the paths written."""
    from .plots import _save

    out = Path(sweep_dir if dest is None else dest)
    figures = sweep_figures(sweep_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [_save(fig, out / fname) for fname, fig in figures.items()]
