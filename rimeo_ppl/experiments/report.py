"""``docs/results.md``: our numbers beside the paper's, from the experiments' result files.

``rimeo report [--runs-dir runs] [--out docs/results.md]`` reads every
``RUNS/NAME/results.json`` it finds (onion-sim, patrol-sim, onion-pybullet,
patrol-pybullet, onion-sorting), copies their figures next to the report and writes one
markdown file with a table per experiment and a side-by-side comparison with the paper's
headline figures.  ``make results`` runs the experiments at full size first.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

from .runner import summarize

__all__ = ["PAPER", "write_report"]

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


def _experiment_section(name: str, results: dict, fig_dir: Path, src: Path) -> list[str]:
    cfg = results["config"]
    lines = [f"## {name}", "",
             f"{cfg['runs']} runs x {cfg['sessions']} sessions x {cfg['trajectories']} "
             f"trajectories of length {cfg['length']}, " + (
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
    for fig in ("kl.png", "lba.png"):
        if (src / fig).exists():
            dest = fig_dir / f"{name}-{fig}"
            shutil.copyfile(src / fig, dest)
            lines.append(f"![{name} {fig[:-4]}](figures/{dest.name})")
    lines.append("")
    return lines


def _sorting_section(path: Path) -> list[str]:
    data = json.loads(path.read_text())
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


def write_report(runs_dir: str | Path = "runs", out: str | Path = "docs/results.md") -> Path:
    """Write the results report from ``runs_dir/NAME/results.json`` files; returns its path."""
    runs_dir, out = Path(runs_dir), Path(out)
    fig_dir = out.parent / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    lines = ["# Results", "",
             "Generated by `rimeo report` from the result files of `rimeo experiment` "
             "(`make results` reruns everything at full size). Means with 95% "
             "normal-approximation half-widths over runs; final session.", ""]
    found = 0
    for name in ORDER:
        src = runs_dir / name
        if (src / "results.json").exists():
            found += 1
            results = json.loads((src / "results.json").read_text())
            lines += _experiment_section(name, results, fig_dir, src)
        if name == "onion-sorting" and (src / "sorting.json").exists():
            lines += _sorting_section(src / "sorting.json")
    if not found:
        lines += [f"No result files under `{runs_dir}/`: run `make results` first.", ""]
    out.write_text("\n".join(lines))
    return out
