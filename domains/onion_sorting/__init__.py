"""Onion sorting domain (tabular part): see :mod:`domains.onion_sorting.mdp`."""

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
    "simulate",
    "true_reliability",
    "true_theta",
]
