"""Figures of an experiment or a sweep, drawn from its files alone (``rimeo plot DIR``;
the figures are listed in ``docs/experiments.md``).

Every method has one colour and one (open) marker in every figure and sweep
(:data:`METHOD_COLORS`, :data:`METHOD_MARKERS`); bands are transparent with thin edges,
under every line.  Matplotlib is used through its object API with an Agg canvas (never
pyplot: a notebook's backend is left alone).
"""

from __future__ import annotations

import importlib
import json
import math
import os
import re
import zlib
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..data import atomic_write
from .results import load_results, read_sweep_csv
from .summary import final_values, mean_ci

__all__ = [
    "BAND_ALPHA",
    "METHOD_COLORS",
    "METHOD_MARKERS",
    "draw_band",
    "method_color",
    "method_marker",
    "plot_dir",
    "plot_reliability",
    "plot_sessions",
    "plot_sorting",
    "plot_sweep",
    "session_band",
    "session_figures",
    "sweep_bands",
    "sweep_figures",
    "symlog_axis",
]

LEVEL = "95% CI"


# ---------------------------------------------------------------------- reading
def _series(table: dict, method: str, metric: str) -> np.ndarray:
    """``[runs, sessions]`` values of one method's per-session metric (NaN if missing)."""
    sel = (table["method"] == method) & (table["metric"] == metric) & ~np.isnan(
        table["session"])
    if not sel.any():
        return np.zeros((0, 0))
    runs = np.unique(table["run"][sel])
    sessions = int(np.nanmax(table["session"][sel]))
    out = np.full((len(runs), sessions), np.nan)
    ri = np.searchsorted(runs, table["run"][sel])
    out[ri, table["session"][sel].astype(int) - 1] = table["value"][sel]
    return out


def _methods(table: dict) -> list[str]:
    seen: dict[str, None] = {}
    for m in table["method"]:
        seen.setdefault(str(m), None)
    return list(seen)


# ---------------------------------------------------------------------- drawing
def _figure(width: float = 6.8, height: float = 3.8):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", bbox_inches="tight"))
    return path


def _title(name: str, what: str, n: int) -> str:
    return f"{name}: {what}\nmean ± {LEVEL} over {n} run{'s' if n != 1 else ''}"


def _legend_outside(ax) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, fontsize=8)


def session_band(values: np.ndarray, metric: str) -> tuple[np.ndarray, np.ndarray,
                                                          np.ndarray]:
    """``(mean, lo, hi)`` per session of ``values [runs, sessions]``: the 95% CI band,
    clipped to [0, 1] for LBA and at 0 for KL (both are bounded there)."""
    mean, half = mean_ci(values)
    lo, hi = mean - half, mean + half
    if metric == "lba":
        return mean, np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
    if metric == "kl":
        return mean, np.maximum(lo, 0.0), hi
    return mean, lo, hi


def kl_linthresh(means: list[np.ndarray], floor: float = 1e-4) -> float:
    """The symlog axis' linear threshold: the decade below the smallest positive mean KL
    of the methods that learn (mean above ``floor`` somewhere); methods below it (the
    robust oracle, given the true P(psi)) sit in the linear part near 0."""
    lows = [m[m > 0].min() for m in means if m.size and m.max() > floor]
    return 10.0 ** math.floor(math.log10(min(lows))) if lows else floor / 100


#: One colour (and marker) per method, the same in every figure and sweep: a method keeps
#: its colour whatever the other methods drawn beside it (tab10 order; the learners with
#: an observation model first).
METHOD_COLORS: dict[str, str] = {
    "rimeo": "C0", "rifom": "C1", "rimeo-bayes": "C2", "rimeo-ml": "C3", "mlirl": "C4",
    "airl": "C5", "i2rl": "C6", "robust-oracle": "C7", "rimeo-ml-oracle": "C8",
}
#: Open markers of distinct shapes: a line drawn over another leaves its markers visible.
METHOD_MARKERS: dict[str, str] = {
    "rimeo": "o", "rifom": "s", "rimeo-bayes": "^", "rimeo-ml": "D", "mlirl": "v",
    "airl": "P", "i2rl": "X", "robust-oracle": "*", "rimeo-ml-oracle": "h",
}
_SPARE = ("C9", "#17becf", "#393b79", "#8c6d31", "#843c39", "#7b4173")
BAND_ALPHA = 0.15


def method_color(method: str) -> str:
    """The fixed colour of a method (:data:`METHOD_COLORS`); other names get a spare
    colour chosen by their name (stable across figures and processes)."""
    if method in METHOD_COLORS:
        return METHOD_COLORS[method]
    return _SPARE[zlib.crc32(method.encode()) % len(_SPARE)]


def method_marker(method: str) -> str:
    return METHOD_MARKERS.get(method, "o")


def _colors(methods: list[str]) -> dict[str, str]:
    """One colour per method, the same in every figure (:func:`method_color`)."""
    return {m: method_color(m) for m in methods}


def draw_band(ax, x, mean, lo, hi, method: str, order: int = 0, count: int = 1) -> None:
    """A method's mean line with open markers over its transparent 95% band (edges
    drawn thin): bands below every line, the first methods' lines on top."""
    color = method_color(method)
    ax.fill_between(x, lo, hi, alpha=BAND_ALPHA, color=color, linewidth=0, zorder=1)
    ax.plot(x, lo, color=color, linewidth=0.6, alpha=0.5, zorder=1.5)
    ax.plot(x, hi, color=color, linewidth=0.6, alpha=0.5, zorder=1.5)
    ax.plot(x, mean, color=color, marker=method_marker(method), ms=5, mfc="none", mew=1.2,
            linewidth=1.5, label=method, zorder=3 + (count - order) / (count + 1))


def symlog_axis(ax, linthresh: float, top: float | None = None) -> None:
    """A symmetric-log y axis from 0 with labelled ticks near the data: 1, 2 and 5 per
    decade (decades only when the range spans more than four), labelled as numbers."""
    from matplotlib.ticker import FuncFormatter, NullLocator, SymmetricalLogLocator

    ax.set_yscale("symlog", linthresh=linthresh, linscale=0.5)
    ax.set_ylim(0.0, top)
    hi = ax.get_ylim()[1]
    decades = math.log10(max(hi, linthresh * 10) / linthresh)
    subs = (1.0, 2.0, 5.0) if decades <= 4 else (1.0,)
    ax.yaxis.set_major_locator(SymmetricalLogLocator(linthresh=linthresh, base=10,
                                                     subs=subs))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_locator(NullLocator())


def session_figures(table: dict, name: str | None = None,
                    methods: list[str] | None = None) -> dict[str, object]:
    """``{"lba": Figure, "kl": Figure}`` of the per-session curves (``kl`` only with a
    learned observation model); :func:`plot_sessions` writes them."""
    name = name or (str(table["experiment"][0]) if len(table["experiment"]) else "")
    methods = methods or _methods(table)
    figures = {}
    for metric, ylabel in (("lba", "LBA"), ("kl", "KL(P || P*)")):
        curves = {m: _series(table, m, metric) for m in methods}
        curves = {m: v for m, v in curves.items() if v.size}
        if metric == "kl" and not curves:
            continue
        fig = _figure()
        ax = fig.subplots()
        n = max((v.shape[0] for v in curves.values()), default=0)
        means, tops = [], []
        for i, (m, v) in enumerate(curves.items()):
            mean, lo, hi = session_band(v, metric)
            means.append(mean)
            tops.append(np.nanmax(hi) if np.isfinite(hi).any() else 0.0)
            draw_band(ax, np.arange(1, len(mean) + 1), mean, lo, hi, m, i, len(curves))
        if metric == "kl" and curves:
            symlog_axis(ax, kl_linthresh(means), max(max(tops), 1e-12) * 1.3)
        if metric == "lba":
            ax.set_ylim(-0.02, 1.02)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel("session")
        ax.set_ylabel(ylabel)
        ax.set_title(_title(name, ylabel, n), fontsize=10)
        ax.grid(alpha=0.3)
        if curves:
            _legend_outside(ax)
        figures[metric] = fig
    return figures


def plot_sessions(table: dict, out: Path, name: str | None = None,
                  methods: list[str] | None = None) -> list[Path]:
    """``lba.png`` and ``kl.png`` (see the module docstring)."""
    out = Path(out)
    return [_save(fig, out / f"{metric}.png")
            for metric, fig in session_figures(table, name, methods).items()]


def plot_reliability(arrays: dict, out: Path, name: str = "",
                     methods: list[str] | None = None) -> Path | None:
    """``reliability.png``: learned vs reference ``P(psi)`` per feature (final session)."""
    found = [k[: -len(".reliability")] for k in arrays if k.endswith(".reliability")]
    methods = methods or sorted(found)
    colors = _colors(methods)
    keys = [f"{m}.reliability" for m in methods if m in found]
    if not keys or "true_reliability" not in arrays:
        return None
    truth = np.asarray(arrays["true_reliability"], dtype=np.float64)  # [runs, M]
    M = truth.shape[-1]
    names = [str(x) for x in arrays.get("obs_feature_names", [f"psi{j}" for j in range(M)])]
    fig = _figure(width=max(6.0, 0.45 * M + 2.5), height=3.8)
    ax = fig.subplots()
    x = np.arange(M)
    width = 0.8 / (len(keys) + 1)
    mean, half = mean_ci(truth)
    ax.errorbar(x - 0.4 + width / 2, mean, yerr=half, fmt="k_", ms=12, capsize=0,
                label="reference P(psi)")
    for i, k in enumerate(keys, start=1):
        final = np.asarray(arrays[k], dtype=np.float64)[:, -1, :]  # [runs, M]
        mean, half = mean_ci(final)
        lo, hi = np.clip(mean - half, 0, 1), np.clip(mean + half, 0, 1)
        m = k[: -len(".reliability")]
        ax.errorbar(x - 0.4 + (i + 0.5) * width, mean, yerr=[mean - lo, hi - mean],
                    fmt=method_marker(m), ms=4, capsize=2, label=m, color=colors[m])
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("P(feature perceived correctly)")
    ax.set_title(_title(name, "learned vs reference reliability (final session)",
                        truth.shape[0]), fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    _legend_outside(ax)
    return _save(fig, out / "reliability.png")


_SORTING = ("TP", "FP", "TN", "FN")


def plot_sorting(table: dict, out: Path, name: str = "") -> Path | None:
    """``sorting.png``: the sorting table (Fig. 3 right) as a figure."""
    sel = np.char.startswith(table["metric"].astype(str), "sorting_")
    if not sel.any():
        return None
    counts: dict[str, dict[str, float]] = defaultdict(lambda: dict.fromkeys(_SORTING, 0.0))
    runs = defaultdict(set)
    for m, r, metric, v in zip(table["method"][sel], table["run"][sel], table["metric"][sel],
                               table["value"][sel]):
        k = str(metric)[len("sorting_"):]
        if k in _SORTING:
            counts[str(m)][k] += v
            runs[str(m)].add(int(r))
    methods = list(counts)
    prec = [c["TP"] / (c["TP"] + c["FP"]) if c["TP"] + c["FP"] else 0.0
            for c in counts.values()]
    rec = [c["TP"] / (c["TP"] + c["FN"]) if c["TP"] + c["FN"] else 0.0
           for c in counts.values()]
    fig = _figure(width=max(5.5, 1.1 * len(methods) + 2.5), height=4.4)
    ax = fig.subplots()
    x = np.arange(len(methods))
    ax.bar(x - 0.2, prec, 0.4, label="precision")
    ax.bar(x + 0.2, rec, 0.4, label="recall")
    ax.set_xticks(x)
    ax.set_xticklabels([])
    ax.set_ylim(0, 1.05)
    n = max((len(v) for v in runs.values()), default=0)
    ax.set_title(f"{name}: sorting with each final policy\ncounts summed over {n} run"
                 f"{'s' if n != 1 else ''} (TP: blemished onion in the bin)", fontsize=10)
    cells = [[f"{int(counts[m][k])}" for m in methods] for k in _SORTING]
    cells += [[f"{p:.2f}" for p in prec], [f"{r:.2f}" for r in rec]]
    tab = ax.table(cellText=cells, rowLabels=list(_SORTING) + ["precision", "recall"],
                   colLabels=methods, loc="bottom", cellLoc="center")
    tab.set_fontsize(8)
    tab.scale(1.0, 1.1)
    _legend_outside(ax)
    return _save(fig, out / "sorting.png")


def plot_dir(results_dir: str | os.PathLike, dest: str | os.PathLike | None = None
             ) -> list[Path]:
    """Draw every figure of a results folder (its ``results.csv`` and ``runs.npz``) into
    ``dest`` (default: the folder itself); returns the paths written."""
    table, arrays, config = load_results(results_dir)
    out = Path(results_dir if dest is None else dest)
    out.mkdir(parents=True, exist_ok=True)
    name = config.get("name", "")
    methods = list(config.get("methods") or _methods(table))
    methods += [m for m in _methods(table) if m not in methods]
    written = plot_sessions(table, out, name, methods)
    for path in (plot_reliability(arrays, out, name, methods), plot_sorting(table, out, name)):
        if path is not None:
            written.append(path)
    hook = _domain_figures(config.get("domain"))
    if hook is not None and arrays:  # a domain's own figures (``figures(arrays, out, name)``)
        written += [p for p in hook(arrays, out, name) if p is not None]
    return written


def _domain_figures(domain):
    """The ``figures`` hook a domain module registers (``None`` for a domain without one,
    or one given as an object rather than an importable module path)."""
    if not isinstance(domain, str) or not domain:
        return None
    try:
        module = importlib.import_module(domain)
    except ImportError:
        return None
    hook = getattr(module, "figures", None)
    return hook if callable(hook) else None


# ---------------------------------------------------------------------- sweeps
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
    out = Path(sweep_dir if dest is None else dest)
    figures = sweep_figures(sweep_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [_save(fig, out / fname) for fname, fig in figures.items()]
