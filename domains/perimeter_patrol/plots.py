"""The perimeter-patrol domain's own figure (its ``figures`` hook for
:func:`rimeo_ppl.experiments.plots.plot_dir`)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from rimeo_ppl.experiments.plots import _figure, _save

from .mdp import NUM_COLS, NUM_ROWS, state_pose
from .mdp import mdp as patrol_mdp

__all__ = ["figures", "plot_patrol"]


def figures(arrays: dict, out: Path, name: str = "") -> list[Path | None]:
    """The domain's figures of a results folder's arrays: ``patrol.png``."""
    return [plot_patrol(arrays, Path(out), name)]


_PATROL_GLYPH = {"TurnLeft": "↺", "TurnRight": "↻", "Stop": "•"}
_HEADING_ARROW = ("→", "↑", "←", "↓")
_HEADING_OFFSET = ((0.28, 0.0), (0.0, -0.28), (-0.28, 0.0), (0.0, 0.28))  # (dx, dy) in cells


def plot_patrol(arrays: dict, out: Path, name: str = "") -> Path | None:
    """``patrol.png``: learned reward (colour: mean over headings of the best action's
    reward, each run's reward scaled to max |r| = 1, then averaged) and the greedy action
    of the run-averaged final policy for each heading, on the hallway grid; the expert's
    (true theta) first."""
    mdp = patrol_mdp()
    poses = [state_pose(s) for s in range(mdp.num_states)]
    phi = mdp.reward_features.numpy()
    panels = []
    if "true_theta" in arrays:
        panels.append(("expert (true reward)", np.asarray(arrays["true_theta"])[None],
                       np.asarray(arrays["expert_policy"])))
    for k in sorted(a for a in arrays if a.endswith(".theta")):
        m = k[: -len(".theta")]
        if f"{m}.policy" in arrays:
            panels.append((m, np.asarray(arrays[k])[:, -1, :],
                           np.asarray(arrays[f"{m}.policy"]).mean(0)))
    if not panels:
        return None
    fig = _figure(width=2.6 * len(panels) + 1.2, height=5.6)
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    import matplotlib as mpl

    norm = mpl.colors.Normalize(-1, 1)
    cmap = mpl.colormaps["RdBu_r"]
    for ax, (label, thetas, policy) in zip(axes, panels):
        r = np.einsum("sak,nk->nsa", phi, thetas)
        r = r / np.maximum(np.abs(r).max(axis=(1, 2), keepdims=True), 1e-12)
        best = r.max(-1).mean(0)  # [S]
        grid = np.full((NUM_ROWS, NUM_COLS), np.nan)
        acc = defaultdict(list)
        for s, (row, col, _h) in enumerate(poses):
            acc[row, col].append(best[s])
        for (row, col), v in acc.items():
            grid[row, col] = float(np.mean(v))
        ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, norm=norm)
        greedy = policy.argmax(-1)
        for s, (row, col, h) in enumerate(poses):
            a = mdp.action_names[int(greedy[s])]
            glyph = _HEADING_ARROW[h] if a == "MoveForward" else _PATROL_GLYPH.get(a, "?")
            dx, dy = _HEADING_OFFSET[h]
            ax.text(col + dx, row + dy, glyph, ha="center", va="center", fontsize=6)
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    n = max(t.shape[0] for _, t, _ in panels)
    fig.suptitle(f"{name}: reward (colour) and greedy action per heading, on the hallway\n"
                 f"reward scaled per run, mean over {n} run{'s' if n != 1 else ''}",
                 fontsize=10)
    sm = mpl.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=list(axes), shrink=0.6, label="scaled reward")
    return _save(fig, out / "patrol.png")
