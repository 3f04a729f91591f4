"""Parameter sweeps (``rimeo sweep``): every cell of a grid (:mod:`.grid`) on one
executor with one progress bar over all cells and runs, resumable as a whole (every cell
keeps its shards); the sweep folder's files: ``docs/experiments.md``."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..jsonio import write_json
from .grid import grid_cells
from .plots import plot_sweep
from .results import sweep_rows, write_tidy_csv
from .runner import merge, write_results
from .schedule import execute, prepare_output
from .spec import ExperimentSpec
from .summary import summarize

__all__ = ["run_sweep"]

log = logging.getLogger("rimeo_ppl.experiments")


def _up_to_date(folder: Path) -> bool:
    """A cell folder whose merged files are newer than every shard."""
    files = [folder / n for n in ("results.csv", "runs.npz", "results.json")]
    if not all(f.exists() for f in files):
        return False
    shards = list((folder / "runs").glob("run-*.npz"))
    newest = max((s.stat().st_mtime for s in shards), default=0.0)
    return min(f.stat().st_mtime for f in files) >= newest


def run_sweep(base: ExperimentSpec, grid: Sequence[tuple[str, Sequence]],
              out: str | os.PathLike, *, options: Sequence[tuple] = (),
              executor: Any = "local", jobs: int | None = None, address: str | None = None,
              retries: int = 1, progress: bool = True, plots: bool = True,
              fresh: bool = False) -> dict[str, Any]:
    """Run the grid and write ``OUT``; returns ``{"experiment", "grid", "cells":
    [{"params", "folder", "summary"}], "wall_seconds"}`` (``summary``:
    :func:`.summary.summarize` of the cell)."""
    t0 = time.perf_counter()
    grid = list(grid)
    grid_cells(base, grid, None, options)  # the grid's own errors before the folder's
    out = prepare_output(out, shards=False)
    cells = grid_cells(base, grid, out, options)
    info = {"experiment": base.name, "base": base.config(),
            "grid": {k: list(v) for k, v in grid},
            "cells": [{"params": c.params, "folder": str(c.out.relative_to(out))}
                      for c in cells]}
    write_json(out / "sweep.json", info)
    log.info("sweep %s: %d cells x %d runs (%s)", base.name, len(cells), base.runs,
             " x ".join(f"{k} {len(v)}" for k, v in grid))

    def write_cell(ci: int, per_run) -> None:
        cell = cells[ci]
        if not _up_to_date(cell.out):
            merged = merge(per_run, cell.spec)
            write_results(cell.spec, merged.runs, cell.out, results=merged.to_dict(),
                          plots=plots)

    per_cell = execute(cells, executor, jobs=jobs, address=address, retries=retries,
                       progress=progress, fresh=fresh, desc=f"sweep {base.name}",
                       on_cell_done=write_cell)
    results = [merge(runs, c.spec).to_dict() for c, runs in zip(cells, per_cell)]
    write_tidy_csv(out / "results.csv", sweep_rows(cells, results), [k for k, _ in grid])
    if plots:
        plot_sweep(out)
    log.info("sweep %s: wrote %s", base.name, out)
    return {"experiment": base.name, "grid": info["grid"],
            "cells": [{"params": c.params, "folder": str(c.out), "summary": summarize(r)}
                      for c, r in zip(cells, results)],
            "wall_seconds": time.perf_counter() - t0}
