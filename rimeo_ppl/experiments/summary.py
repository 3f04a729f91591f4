"""Summaries of results: means with Student-t bands, the final-session table, the
pooled sorting table (Fig. 3 right)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["SORTING_COLUMNS", "final_values", "format_summary", "mean_ci", "sorting_table",
           "summarize"]

SORTING_COLUMNS = ("TP", "FP", "TN", "FN", "precision", "recall")


def mean_ci(values, axis: int = 0, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Mean over ``axis`` and the half-width of its Student-t confidence interval
    (``level``; 0 for a single run)."""
    from scipy.stats import t as student_t

    x = np.asarray(values, dtype=np.float64)
    mean = x.mean(axis)
    n = x.shape[axis]
    if n < 2:
        return mean, np.zeros_like(mean)
    sem = x.std(axis, ddof=1) / math.sqrt(n)
    return mean, student_t.ppf(0.5 + level / 2, n - 1) * sem


def _mean_band(rows: list[list[float]]) -> tuple[list[float], list[float]]:
    """Per-session mean and the half-width of its 95% confidence interval over runs."""
    mean, half = mean_ci(rows)
    return mean.tolist(), half.tolist()


def final_values(cols: dict, mask: np.ndarray, metric: str) -> np.ndarray:
    """Per run, the metric's last-session value (or its evaluation, ``session`` NaN) in
    the columns of a tidy table."""
    sel = mask & (cols["metric"] == metric)
    runs = cols["run"][sel]
    sess = np.nan_to_num(cols["session"][sel], nan=0.0)
    vals = cols["value"][sel]
    out = []
    for r in np.unique(runs):
        i = np.flatnonzero(runs == r)
        out.append(vals[i[np.argmax(sess[i])]])
    return np.asarray(out, dtype=np.float64)


def summarize(results: dict) -> dict[str, dict[str, float]]:
    """Final-session mean of each metric per method (with its 95% CI half-width), plus mean
    seconds per session and per run."""
    table = {}
    for m, rec in results["methods"].items():
        row = {}
        for k in ("kl", "lba", "log_likelihood"):
            if rec.get(k) is None:
                row[k] = float("nan")
                continue
            mean, half = _mean_band(rec[k])
            row[k], row[f"{k}_ci"] = mean[-1], half[-1]
        secs = np.asarray(rec["seconds"], dtype=np.float64)
        row["seconds_per_session"] = float(secs.mean())
        row["seconds_per_run"] = float(secs.sum(-1).mean())
        table[m] = row
    return table


def sorting_table(results: dict) -> dict[str, dict[str, float]]:
    """Fig. 3 (right): per method (and ``expert``), the TP / FP / TN / FN counts summed over
    runs and the precision TP / (TP + FP) and recall TP / (TP + FN) of the pooled counts."""
    rows = {m: rec["sorting"] for m, rec in results["methods"].items() if "sorting" in rec}
    if "sorting" in results.get("expert", {}):
        rows["expert"] = results["expert"]["sorting"]
    table = {}
    for m, runs in rows.items():
        c = {k: int(sum(r[k] for r in runs)) for k in ("TP", "FP", "TN", "FN")}
        c["precision"] = c["TP"] / (c["TP"] + c["FP"]) if c["TP"] + c["FP"] else 0.0
        c["recall"] = c["TP"] / (c["TP"] + c["FN"]) if c["TP"] + c["FN"] else 0.0
        table[m] = c
    return table


def format_summary(results: dict) -> str:
    """A plain-text table of :func:`summarize`."""
    table = summarize(results)
    cfg = results["config"]
    breach = any("breach_success_rate" in rec for rec in results["methods"].values())
    labelled = f", {cfg['labelled']} labelled" if cfg.get("labelled") else ""
    lines = [f"{results['experiment']}: {cfg['runs']} runs x {cfg['sessions']} sessions x "
             f"{cfg['trajectories']} trajectories of length {cfg['length']}{labelled} "
             f"(mean ± 95% CI over runs)",
             f"{'method':<14}{'final KL':>18}{'final LBA':>18}{'s/session':>12}{'s/run':>10}"
             + (f"{'breach':>18}" if breach else "")]
    for m, row in table.items():
        kl = ("-" if math.isnan(row["kl"]) else f"{row['kl']:.4f} ± {row['kl_ci']:.4f}")
        lba = f"{row['lba']:.4f} ± {row['lba_ci']:.4f}"
        line = (f"{m:<14}{kl:>18}{lba:>18}{row['seconds_per_session']:>12.4f}"
                f"{row['seconds_per_run']:>10.3f}")
        if breach:
            line += f"{_rate(results['methods'][m].get('breach_success_rate')):>18}"
        lines.append(line)
    if breach and "breach_success_rate" in results.get("expert", {}):
        lines.append(f"{'expert':<14}{'':>58}"
                     f"{_rate(results['expert']['breach_success_rate']):>18}")
    if any("sorting" in rec for rec in results["methods"].values()):
        lines.append("sorting (summed over runs):")
        lines.append(f"{'method':<14}" + "".join(f"{c:>10}" for c in SORTING_COLUMNS))
        for m, row in sorting_table(results).items():
            lines.append(f"{m:<14}" + "".join(
                f"{row[c]:>10.3f}" if isinstance(row[c], float) else f"{row[c]:>10d}"
                for c in SORTING_COLUMNS))
    return "\n".join(lines)


def _rate(rates: list[float] | None) -> str:
    """Mean breach success rate over runs with a 95% band (``-`` if absent)."""
    if not rates:
        return "-"
    mean, half = _mean_band([[r] for r in rates])
    return f"{mean[0]:.3f} ± {half[0]:.3f}"
