"""Perimeter patrol domain (tabular part): see :mod:`rimeo_ppl.domains.perimeter_patrol.mdp`."""

from .mdp import (
    ACTIONS,
    GRID,
    HEADINGS,
    IDENTITY_OBS_FEATURES,
    NOISY_FEATURES,
    OBS_FEATURES,
    OPEN_CELLS,
    PAPER_OBS_FEATURES,
    REWARD_FEATURES,
    cell_position,
    expert_policy,
    factored,
    is_open,
    mdp,
    simulate,
    state_pose,
    true_reliability,
    true_theta,
)

__all__ = [
    "ACTIONS",
    "GRID",
    "HEADINGS",
    "IDENTITY_OBS_FEATURES",
    "NOISY_FEATURES",
    "OBS_FEATURES",
    "OPEN_CELLS",
    "PAPER_OBS_FEATURES",
    "REWARD_FEATURES",
    "cell_position",
    "expert_policy",
    "factored",
    "figures",
    "is_open",
    "mdp",
    "recorded_reliability",
    "recorded_sessions",
    "simulate",
    "state_pose",
    "true_reliability",
    "true_theta",
]


def __getattr__(name: str):
    """Lazy exports: ``recorded_sessions``, ``recorded_reliability`` (:mod:`.recorded`;
    they record with PyBullet only when called), so that importing the tabular domain
    does not import pybullet; ``figures`` (:mod:`.plots`)."""
    if name in ("recorded_sessions", "recorded_reliability"):
        from . import recorded

        return getattr(recorded, name)
    if name == "figures":  # the experiments' figure hook (imports matplotlib when used)
        from .plots import figures

        return figures
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
