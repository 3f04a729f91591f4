"""Onion sorting domain (tabular part): see :mod:`rimeo_ppl.domains.onion_sorting.mdp`."""

from rimeo_ppl.problem import HOOK_NAMES

from .mdp import (
    ACTIONS,
    IDENTITY_OBS_FEATURES,
    NOISY_FEATURES,
    OBS_FEATURES,
    PAPER_OBS_FEATURES,
    REWARD_FEATURES,
    expert_policy,
    factored,
    labelled,
    mdp,
    problem,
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
    "labelled",
    "mdp",
    "problem",
    "recorded_labelled",
    "recorded_reliability",
    "recorded_sessions",
    "simulate",
    "true_reliability",
    "true_theta",
]


def __getattr__(name: str):
    """Lazy exports: the problem's hooks (:data:`.mdp.HOOKS`: ``recorded_sessions``,
    ``recorded_reliability``, ``recorded_labelled`` of :mod:`.recorded`, which record with
    PyBullet only when called, so that importing the tabular domain does not import
    pybullet)."""
    hook = problem().hook(name) if name in HOOK_NAMES else None
    if hook is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return hook
