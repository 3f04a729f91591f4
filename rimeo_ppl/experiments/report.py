"""The results report: our numbers beside the paper's, from the experiments' result files.

``rimeo report [--runs-dir runs] [--out FILE|-]`` finds every ``results.json``
anywhere under the runs folder (named experiments first, in the paper's order, then any
other), copies their figures next to the report and writes one markdown file with a
table per experiment and a side-by-side comparison with the paper's headline figures.
The report goes next to the runs (``RUNS_DIR/results.md``, figures in
``RUNS_DIR/figures/``) unless ``--out`` names a file (``make results``: ``docs/results.md``)
or ``-`` (printed, figures linked where they are).  ``make results`` runs the
experiments at full size first.

With no result file it writes nothing and raises :class:`ReportError` (the CLI exits
non-zero); a corrupt file is named in the error.  The report and the figures are written
atomically.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from ..data import atomic_write
from ..errors import RimeoError
from .summary import summarize

__all__ = ["PAPER", "ReportError", "find_results", "render_report", "write_report"]


class ReportError(RimeoError, ValueError):
    """No result files, or a result file that cannot be read (named in the message)."""

#: The paper's headline figures (CoRL 2022, Section 6; ``../shared/reference``).
PAPER = {
    "onion-pybullet": {"lba": {"rimeo": 0.96, "rifom": 0.70, "airl": 0.48},
                       "note": "Fig. 3 middle is on human demonstrations (SA-Net/YOLO); "
                               "ours are PyBullet demonstrations seen by a simulated camera."},
    "onion-sim": {"note": "Fig. 3 left: KL of RIMEO below RIFOM in every session, "
                          "stabilizing after session 6 (values not given in the text)."},
    "patrol-sim": {"note": "Fig. 4 middle: KL of RIMEO below RIFOM (values not given)."},
    "patrol-pybullet": {"note": "Fig. 4 right: LBA of RIMEO above RIFOM, AIRL and MLIRL."},
    "seconds": {"rimeo": 96.69, "rifom": 85.99, "airl": 480.0,
                "note": "time to converge, Xeon E5-1603 2.8 GHz (AIRL: 'about 8 minutes')"},
}

ORDER = ("onion-sim", "onion-pybullet", "onion-sorting", "patrol-sim", "patrol-pybullet")


def _fmt(x: float, ci: float | None = None, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}" + (f" ± {ci:.{digits}f}" if ci is not None else "")


def _experiment_section(name: str, results: dict, fig_dir: Path | None, src: Path,
                        label: str | None = None) -> list[str]:
    cfg = results["config"]
    lines = [f"## {name}" + (f" (`{label}`)" if label else ""), "",
             f"{cfg['runs']} runs x {cfg['sessions']} sessions x {cfg['trajectories']} "
             f"trajectories of length {cfg['length']}, " + (
                 f"{cfg['labelled']} labelled trajectories given to calibrate first, "
                 if cfg.get("labelled") else "") + (
                 "data: PyBullet recordings (the simulated perception's own errors)."
                 if cfg.get("data") == "recorded" else
                 f"data: the domain's Eq. 6 noise {cfg.get('noise')}."), ""]
    paper = PAPER.get(name, {})
    if paper.get("note"):
        lines += [f"Paper: {paper['note']}", ""]
    table = summarize(results)
    paper_lba = paper.get("lba", {})
    secs = PAPER["seconds"] if name.startswith("onion") else {}
    lines += ["| method | final KL | final LBA | paper LBA | LBA - paper | s/run | paper s |",
              "|---|---|---|---|---|---|---|"]
    for m, row in table.items():
        kl = _fmt(row["kl"], row.get("kl_ci"))
        lba = _fmt(row["lba"], row.get("lba_ci"))
        p = paper_lba.get(m)
        diff = "-" if p is None else f"{row['lba'] - p:+.3f}"
        lines.append(f"| {m} | {kl} | {lba} | {_fmt(p, digits=2)} | {diff} | "
                     f"{row['seconds_per_run']:.3f} | {_fmt(secs.get(m), digits=2)} |")
    lines.append("")
    extra = {m: rec for m, rec in results["methods"].items() if "breach_success_rate" in rec}
    if extra:
        lines += ["| method | breach success rate |", "|---|---|"]
        for m, rec in extra.items():
            vals = [v for v in rec["breach_success_rate"] if v is not None]
            lines.append(f"| {m} | {_fmt(sum(vals) / len(vals) if vals else float('nan'))} |")
        lines.append("")
    stem = name if label is None else label.replace("/", "-")
    for fig in ("lba.png", "kl.png", "reliability.png", "sorting.png", "patrol.png"):
        if (src / fig).exists() and fig_dir is None:  # printed: link the figure in place
            lines.append(f"![{name} {fig[:-4]}]({(src / fig).as_posix()})")
        elif (src / fig).exists():
            dest = fig_dir / f"{stem}-{fig}"
            data = (src / fig).read_bytes()
            atomic_write(dest, lambda fh, data=data: fh.write(data))
            lines.append(f"![{name} {fig[:-4]}](figures/{dest.name})")
    lines.append("")
    return lines


def _sorting_section(path: Path) -> list[str]:
    data = _read_json(path)
    rows = data.get("rows", data) if isinstance(data, dict) else data
    lines = ["## onion-sorting (Fig. 3 right)", "",
             "Paper: the expert has high precision and low recall; RIMEO's precision is "
             "closest to the expert's; AIRL is worst.", "",
             "| policy | TP | FP | TN | FN | precision | recall |", "|---|---|---|---|---|---|---|"]
    items = rows.items() if isinstance(rows, dict) else ((r.get("method"), r) for r in rows)
    for m, r in items:
        r = {str(k).lower(): v for k, v in r.items()}  # SortingResult uses TP/FP/TN/FN
        lines.append(f"| {m} | {r.get('tp')} | {r.get('fp')} | {r.get('tn')} | {r.get('fn')} | "
                     f"{_fmt(r.get('precision'))} | {_fmt(r.get('recall'))} |")
    return lines + [""]


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: "
                          f"{exc.msg}); rerun its experiment or remove the file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: unreadable ({exc})") from None


def find_results(runs_dir: str | Path) -> list[tuple[Path, dict]]:
    """Every ``results.json`` under ``runs_dir`` (any depth), read and checked:
    ``[(folder, results)]``, the paper's experiments first (in :data:`ORDER`), then by
    name and path."""
    runs_dir = Path(runs_dir)
    found = []
    for path in sorted(runs_dir.rglob("results.json")):
        results = _read_json(path)
        if not (isinstance(results, dict) and isinstance(results.get("config"), dict)
                and isinstance(results.get("methods"), dict) and "experiment" in results):
            raise ReportError(f"{path}: not a result file of `rimeo experiment` (expected "
                              f"'experiment', 'config' and 'methods')")
        found.append((path.parent, results))

    def key(item):
        name = item[1]["experiment"]
        return (ORDER.index(name) if name in ORDER else len(ORDER), name, str(item[0]))

    return sorted(found, key=key)


def write_report(runs_dir: str | Path = "runs", out: str | Path | None = None) -> Path:
    """Write the results report from every ``results.json`` under ``runs_dir``; returns
    its path: ``out``, default ``runs_dir/results.md`` (next to the runs; the figures
    copied to ``figures/`` beside it).  Raises :class:`ReportError` (writing nothing) if
    there is none."""
    runs_dir = Path(runs_dir)
    out = runs_dir / "results.md" if out is None else Path(out)
    fig_dir = out.parent / "figures"
    text = _report_text(runs_dir, fig_dir, out)
    atomic_write(out, lambda fh: fh.write(text.encode()))
    return out


def render_report(runs_dir: str | Path = "runs") -> str:
    """The report as markdown text, writing nothing (figures linked where they are)."""
    return _report_text(Path(runs_dir), None, None)


def _report_text(runs_dir: Path, fig_dir: Path | None, out: Path | None) -> str:
    found = find_results(runs_dir)
    sorting = sorted(runs_dir.rglob("sorting.json"))
    if not found and not sorting:
        raise ReportError(f"no result files (results.json) under {runs_dir}/: run "
                          f"`rimeo experiment NAME --out {runs_dir}/NAME` or `make results` "
                          f"first" + ("" if out is None else f"; {out} was left unchanged"))
    if fig_dir is not None:
        fig_dir.mkdir(parents=True, exist_ok=True)
    lines = ["# Results", "",
             "Generated by `rimeo report` from the result files of `rimeo experiment` "
             "(`make results` reruns everything at full size). Means with 95% "
             "confidence half-widths (Student t) over runs; final session.", ""]
    names = [r["experiment"] for _, r in found]
    for src, results in found:
        name = results["experiment"]
        label = (str(src.relative_to(runs_dir)) if names.count(name) > 1 else None)
        lines += _experiment_section(name, results, fig_dir, src, label)
        if (src / "sorting.json").exists():
            lines += _sorting_section(src / "sorting.json")
            sorting = [p for p in sorting if p != src / "sorting.json"]
    for path in sorting:  # a sorting table without its results.json
        lines += _sorting_section(path)
    return "\n".join(lines + ([] if out is None else _kept_blocks(out)))


def _kept_blocks(path: Path) -> list[str]:
    """Blocks of ``path`` written by other tools (``<!-- NAME -->`` ... ``<!-- /NAME -->``,
    e.g. ``benchmarks/noise_sweep.py``), kept at the end of a regenerated report."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError):
        return []
    found = re.finditer(r"<!-- ([\w:.-]+) -->.*?<!-- /\1 -->", text, flags=re.S)
    return [line for m in found for line in ("", m.group(0))]
