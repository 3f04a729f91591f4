"""The result files of an experiment and of a sweep: written from the runs' results and
read back (``rimeo plot``, ``rimeo report``).  Their formats: ``docs/experiments.md``."""

from __future__ import annotations

import csv
import io
import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..data import atomic_write
from ..errors import RimeoError
from ..jsonio import write_json
from ..metrics import first_step_policy
from .grid import value_text
from .spec import ExperimentSpec, load_domain
from .summary import SORTING_COLUMNS, sorting_table

__all__ = ["CSV_COLUMNS", "SESSION_METRICS", "ResultsFileError", "collect_results",
           "load_results", "read_results_csv", "read_sweep_csv", "rows_from_tidy",
           "run_arrays", "sweep_rows", "tidy_rows", "write_files", "write_sorting_table",
           "write_tidy_csv"]

#: Per-session metrics of every method (``kl`` only for methods with an observation model).
SESSION_METRICS = ("kl", "lba", "seconds", "log_likelihood")
_TAIL = ("method", "run", "session", "metric", "value")
#: The columns of ``results.csv``; a sweep's has its grid keys after ``experiment``.
CSV_COLUMNS = ("experiment", *_TAIL)
#: A run's evaluations of the expert's policy are kept under this key.
EXPERT = "_expert"
_EXTRA_KEYS = ("sorting", "breach", "breach_success_rate")


class ResultsFileError(RimeoError, ValueError):
    """A results file is missing, corrupt or not of this format (names the file)."""


# ---------------------------------------------------------------------- writing
def collect_results(spec: ExperimentSpec, per_run: Sequence, wall_seconds: float | None = None
                    ) -> dict[str, Any]:
    """The nested results dict (``results.json``) of the runs' results, in run order."""
    per_run = sorted(per_run, key=lambda r: r.run)
    methods = {m: {k: [r.metrics[m][k] for r in per_run] for k in SESSION_METRICS}
               for m in spec.methods}
    for m in methods.values():
        if all(v is None for run in m["kl"] for v in run):
            m["kl"] = None
    for m in spec.methods:
        for k in _EXTRA_KEYS:
            if per_run and k in per_run[0].evaluations.get(m, {}):
                methods[m][k] = [r.evaluations[m][k] for r in per_run]
    results = {"experiment": spec.name, "config": spec.config(), "methods": methods,
               "wall_seconds": wall_seconds}
    if spec.evaluate is not None and per_run:
        results["expert"] = {k: [r.evaluations[EXPERT][k] for r in per_run]
                             for k in _EXTRA_KEYS if k in per_run[0].evaluations[EXPERT]}
    return results


def tidy_rows(results: dict) -> list[tuple]:
    """The long table of a results dict: ``(experiment, method, run, session, metric,
    value)`` rows; ``session`` is ``None`` for evaluations of the final policy."""
    name = results["experiment"]
    rows: list[tuple] = []
    for m, rec in results["methods"].items():
        for metric in SESSION_METRICS:
            for r, per_session in enumerate(rec.get(metric) or ()):
                rows += [(name, m, r, s, metric, float(v))
                         for s, v in enumerate(per_session, start=1) if v is not None]
    evaluated = dict(results["methods"])
    if "expert" in results:
        evaluated["expert"] = results["expert"]
    for m, rec in evaluated.items():
        for r, d in enumerate(rec.get("sorting", [])):
            rows += [(name, m, r, None, f"sorting_{k}", float(v)) for k, v in d.items()]
        rows += [(name, m, r, None, "breach_success_rate", float(v))
                 for r, v in enumerate(rec.get("breach_success_rate", [])) if v is not None]
    return rows


def sweep_rows(cells: Sequence, results: Sequence[dict]) -> list[tuple]:
    """A sweep's tidy rows: ``(experiment, *cell values, method, run, session, metric,
    value)``, a value as JSON text (strings unquoted)."""
    rows = []
    for cell, res in zip(cells, results):
        vals = tuple(value_text(v) for v in cell.params.values())
        rows += [(e, *vals, m, r, s, metric, v) for e, m, r, s, metric, v in tidy_rows(res)]
    return rows


def write_tidy_csv(path: str | os.PathLike, rows: Sequence[tuple], keys: Sequence[str] = ()
                   ) -> Path:
    """A tidy table (``results.csv``; a sweep's with its grid ``keys``), atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["experiment", *keys, *_TAIL])
    n = len(keys)
    for row in rows:
        s, v = row[3 + n], row[5 + n]
        w.writerow([*row[:3 + n], "" if s is None else s, row[4 + n], repr(float(v))])
    text = buf.getvalue()
    atomic_write(path, lambda fh: fh.write(text.encode()))
    return Path(path)


def run_arrays(spec: ExperimentSpec, per_run: Sequence) -> dict[str, np.ndarray]:
    """The ``runs.npz`` arrays: per-run arrays stacked over runs, plus the domain's."""
    per_run = sorted(per_run, key=lambda r: r.run)
    keys = sorted({k for r in per_run for k in r.arrays})
    out = {k: np.stack([r.arrays[k] for r in per_run]) for k in keys
           if all(k in r.arrays for r in per_run)}
    dom = load_domain(spec.domain)
    mdp = dom.mdp()
    out["expert_policy"] = first_step_policy(dom.expert_policy()).numpy()
    theta = getattr(dom, "true_theta", None)
    theta = theta() if callable(theta) else None
    if theta is not None:
        out["true_theta"] = np.asarray(theta, dtype=np.float64)
    for what in ("obs_feature", "reward_feature", "state", "action"):
        out[f"{what}_names"] = np.array(getattr(mdp, f"{what}_names"), dtype=str)
    out["runs"] = np.array([r.run for r in per_run], dtype=np.int64)
    out["config"] = np.array(json.dumps(spec.config()))
    return out


def write_files(spec: ExperimentSpec, per_run: Sequence, out: str | os.PathLike,
                results: dict) -> list[Path]:
    """``results.csv``, ``runs.npz``, ``results.json`` (and ``sorting.*``) of the runs,
    each atomically; returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [write_tidy_csv(out / "results.csv", tidy_rows(results)), out / "runs.npz",
               out / "results.json"]
    arrays = run_arrays(spec, per_run)
    atomic_write(written[1], lambda fh: np.savez(fh, **arrays))
    write_json(written[2], results)
    if spec.evaluate == "sorting":
        written += write_sorting_table(results, out)
    return written


def write_sorting_table(results: dict, out: str | os.PathLike) -> list[Path]:
    """Write :func:`.summary.sorting_table` to ``sorting.json`` and ``sorting.csv``."""
    out = Path(out)
    table = sorting_table(results)
    write_json(out / "sorting.json", {"experiment": results["experiment"],
                                      "runs": results["config"]["runs"], "rows": table})
    lines = ["method," + ",".join(SORTING_COLUMNS)]
    for m, row in table.items():
        lines.append(",".join([m] + [f"{row[k]:.4f}" if isinstance(row[k], float)
                                     else str(row[k]) for k in SORTING_COLUMNS]))
    text = "\n".join(lines) + "\n"
    atomic_write(out / "sorting.csv", lambda fh: fh.write(text.encode()))
    return [out / "sorting.json", out / "sorting.csv"]


# ---------------------------------------------------------------------- reading
def rows_from_tidy(rows, keys: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Columns of tidy rows ``(experiment, *keys, method, run, session, metric, value)``;
    ``session`` is NaN for evaluations of the final policy, the keys' values text."""
    rows = list(rows)
    n = len(keys)
    cols = {"experiment": np.array([r[0] for r in rows], dtype=str)}
    cols.update({k: np.array([r[1 + i] for r in rows], dtype=str) for i, k in enumerate(keys)})
    cols.update({
        "method": np.array([r[1 + n] for r in rows], dtype=str),
        "run": np.array([int(r[2 + n]) for r in rows], dtype=np.int64),
        "session": np.array([np.nan if r[3 + n] is None else float(r[3 + n]) for r in rows]),
        "metric": np.array([r[4 + n] for r in rows], dtype=str),
        "value": np.array([float(r[5 + n]) for r in rows]),
    })
    return cols


def _read_tidy_csv(path: Path, sweep: bool) -> tuple[list[str], list[tuple]]:
    """``(grid keys, rows)`` of a tidy table (:class:`ResultsFileError` naming the file
    and the line of a malformed row)."""
    try:
        with open(path, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if not sweep and (header is None or tuple(header) != CSV_COLUMNS):
                raise ResultsFileError(f"{path}: expected the header {','.join(CSV_COLUMNS)}"
                                       f" (got {header})")
            if sweep and (not header or header[0] != "experiment"
                          or tuple(header[-5:]) != _TAIL):
                raise ResultsFileError(f"{path}: not a sweep table (header {header})")
            keys, rows = header[1:-5], []
            n = len(keys)
            for lineno, rec in enumerate(reader, start=2):
                try:
                    *head, r, s, metric, v = rec
                    if len(head) != 2 + n:
                        raise ResultsFileError(f"{len(rec)} columns, expected {len(header)}")
                    rows.append((*head, int(r), None if s == "" else int(s), metric,
                                 float(v)))
                except ValueError as exc:
                    raise ResultsFileError(f"{path} line {lineno}: malformed row {rec} "
                                           f"({exc})") from None
    except FileNotFoundError:
        raise ResultsFileError(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ResultsFileError(f"{path}: unreadable ({exc})") from None
    return keys, rows


def read_results_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The columns of an experiment's ``results.csv`` (:func:`rows_from_tidy`)."""
    return rows_from_tidy(_read_tidy_csv(Path(path), sweep=False)[1])


def read_sweep_csv(path: str | os.PathLike) -> tuple[list[str], dict[str, np.ndarray]]:
    """``(grid keys, columns)`` of a sweep's ``results.csv`` (the grid columns as text)."""
    keys, rows = _read_tidy_csv(Path(path), sweep=True)
    if not rows:
        raise ResultsFileError(f"{path}: no rows (only the header): the sweep has no "
                               "finished cell yet")
    return keys, rows_from_tidy(rows, keys)


def load_results(results_dir: str | os.PathLike) -> tuple[dict, dict, dict]:
    """``(table, arrays, config)`` of a results folder: the columns of ``results.csv``, the
    arrays of ``runs.npz`` and the experiment's config."""
    d = Path(results_dir)
    table = read_results_csv(d / "results.csv")
    if not len(table["experiment"]):
        raise ResultsFileError(f"{d / 'results.csv'}: no rows (only the header): nothing "
                               "to plot")
    npz = d / "runs.npz"
    if not npz.is_file():
        raise ResultsFileError(f"{npz}: missing (an incomplete results folder: rerun the "
                               "experiment's command to finish it)")
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        config = json.loads(str(arrays.pop("config", "{}")))
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ResultsFileError(f"{npz}: unreadable ({exc})") from None
    if not config and (d / "results.json").exists():
        try:
            config = json.loads((d / "results.json").read_text()).get("config", {})
        except (OSError, ValueError) as exc:
            raise ResultsFileError(f"{d / 'results.json'}: unreadable ({exc})") from None
    if not config.get("name"):
        config["name"] = str(table["experiment"][0])
    return table, arrays, config
