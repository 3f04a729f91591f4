"""The figures' layout, read from the matplotlib artists (not the pixels): one colour and
marker per method across figures and sweeps, transparent bands under the lines, shared
y-ranges in multi-panel figures, labelled ticks near the data on the KL axis.  The PNGs
are written to the test's folder to be looked at."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from rimeo_ppl.experiments.plots import (
    BAND_ALPHA,
    METHOD_COLORS,
    METHOD_MARKERS,
    _save,
    session_figures,
    sweep_figures,
)
from rimeo_ppl.experiments.results import rows_from_tidy
from rimeo_ppl.learners import METHODS


def _table(methods, kl_scale, runs=3, sessions=4, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for i, m in enumerate(methods):
        for r in range(runs):
            for s in range(1, sessions + 1):
                rows.append(("x", m, r, s, "lba", float(np.clip(0.6 + 0.05 * s
                                                               + rng.normal(0, 0.02), 0, 1))))
                rows.append(("x", m, r, s, "kl", kl_scale * (1 + i) * (1 + rng.uniform(0, .2))))
    return rows_from_tidy(rows)


def _method_lines(ax):
    return {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}


def test_every_method_has_its_own_fixed_colour_and_marker():
    assert set(METHOD_COLORS) == set(METHODS) == set(METHOD_MARKERS)
    assert len(set(METHOD_COLORS.values())) == len(METHODS)
    assert len(set(METHOD_MARKERS.values())) == len(METHODS)


def test_a_method_keeps_its_colour_whatever_the_others(tmp_path):
    one = session_figures(_table(["rimeo-ml", "rifom", "rimeo"], 0.5), "one")
    two = session_figures(_table(["rimeo", "rimeo-bayes", "rifom", "mlirl"], 0.5), "two")
    seen: dict[str, set] = {}
    for tag, figs in (("one", one), ("two", two)):
        for metric, fig in figs.items():
            _save(fig, tmp_path / f"{tag}-{metric}.png")
            ax = fig.axes[0]
            lines = _method_lines(ax)
            for m, ln in lines.items():
                seen.setdefault(m, set()).add(ln.get_color())
                assert ln.get_marker() == METHOD_MARKERS[m]
                assert ln.get_markerfacecolor() == "none"     # open: lines below show
            bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
            assert len(bands) == len(lines)
            assert all(0 < b.get_alpha() == BAND_ALPHA < 0.5 for b in bands)
            assert max(b.get_zorder() for b in bands) < min(ln.get_zorder()
                                                            for ln in lines.values())
            order = list(lines)  # the first method drawn on top
            z = [lines[m].get_zorder() for m in order]
            assert z == sorted(z, reverse=True)
    assert {m: c.pop() for m, c in seen.items() if len(c) == 1} == {
        m: METHOD_COLORS[m] for m in seen}


@pytest.mark.parametrize("scale", [3.0, 0.04, 60.0])
def test_the_kl_axis_has_labelled_ticks_near_the_data(scale, tmp_path):
    fig = session_figures(_table(["rimeo", "rifom"], scale), "kl")["kl"]
    _save(fig, tmp_path / "kl.png")
    ax = fig.axes[0]
    assert ax.get_yscale() == "symlog" and ax.get_ylim()[0] == 0.0
    data = np.concatenate([ln.get_ydata() for ln in _method_lines(ax).values()])
    fig.canvas.draw()
    labelled = [float(t.get_position()[1]) for t in ax.get_yticklabels() if t.get_text()]
    lo, hi = ax.get_ylim()
    inside = [t for t in labelled if lo <= t <= hi]
    assert any(data.min() / 2.5 <= t <= data.max() * 2.5 for t in inside if t > 0), (
        inside, data.min(), data.max())
    assert hi >= data.max()


def _sweep_csv(path, methods=("rimeo", "rifom")):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["experiment", "noise", "option.confidence_scale", "method", "run",
                    "session", "metric", "value"])
        for noise in ("0.1", "0.3"):
            for scale, kl in (("0.25", 0.05), ("0.5", 5.0)):   # panels 100x apart
                for i, m in enumerate(methods):
                    for r in range(3):
                        w.writerow(["x", noise, scale, m, r, 2, "lba",
                                    0.9 - float(noise) + 0.01 * r])
                        w.writerow(["x", noise, scale, m, r, 2, "kl",
                                    kl * (1 + i) * (1 + 0.1 * r + float(noise))])


def test_sweep_panels_share_the_y_range_and_the_colours(tmp_path):
    _sweep_csv(tmp_path / "results.csv", ("rimeo-ml", "rimeo"))
    figs = sweep_figures(tmp_path)
    assert set(figs) == {f"final_{m}_vs_{k}.png" for m in ("lba", "kl")
                         for k in ("noise", "option.confidence_scale")}
    for fname, fig in figs.items():
        _save(fig, tmp_path / fname)
        panels = [ax for ax in fig.axes if ax.get_visible() and ax.get_lines()]
        assert len(panels) == 2
        assert len({ax.get_ylim() for ax in panels}) == 1, fname     # one y-range
        for ax in panels:
            for m, ln in _method_lines(ax).items():
                assert ln.get_color() == METHOD_COLORS[m]
            data = np.concatenate([ln.get_ydata() for ln in _method_lines(ax).values()])
            lo, hi = ax.get_ylim()
            assert lo <= data.min() and data.max() <= hi
            xs = sorted({float(x) for ln in _method_lines(ax).values() for x in ln.get_xdata()})
            ticks = [float(t) for t in ax.get_xticks()]
            assert all(any(abs(x - t) < 1e-9 for t in ticks) for x in xs)  # at the values
