"""Onion sorting domain (tabular part): see :mod:`rimeo_ppl.domains.onion_sorting.mdp`."""

from .mdp import (
    ACTIONS,
    IDENTITY_OBS_FEATURES,
    NOISY_FEATURES,
    OBS_FEATURES,
    PAPER_OBS_FEATURES,
    REWARD_FEATURES,
    expert_policy,
    factored,
    mdp,
    simulate,
    true_reliability,
    true_theta,
)

__all__ = [
    "ACTIONS",
    "IDENTITY_OBS_FEATURES",
    "NOISY_FEATURES",
    "OBS_FEATURES",
    "PAPER_OBS_FEATURES",
    "REWARD_FEATURES",
    "expert_policy",
    "factored",
    "mdp",
    "recorded_reliability",
    "recorded_sessions",
    "simulate",
    "true_reliability",
    "true_theta",
]


def __getattr__(name: str):
    """Lazy exports: ``recorded_sessions``, ``recorded_reliability`` (:mod:`.recorded`;
    they record with PyBullet only when called), so that importing the tabular domain
    does not import pybullet."""
    if name in ("recorded_sessions", "recorded_reliability"):
        from . import recorded

        return getattr(recorded, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
