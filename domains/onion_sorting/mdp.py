"""Onion sorting (the paper's Section 6, primary domain): the tabular MDP.

A human (the expert) sorts onions on a conveyor: claim (attend to) a new onion, pick it
up, bring it to the eye and inspect it, then drop a blemished one in the bin and put an
unblemished one back on the conveyor.  State factors ``onion`` (where the attended onion
is), ``prediction`` (bad, good, unknown) and ``ee`` (where the hand is): 19 states, 29
valid pairs.  The model, every choice and every departure from the paper and the authors'
code: ``domains/README.md``, "Onion sorting".

Public API: :func:`problem` (the domain as a :class:`~rimeo_ppl.problem.TabularProblem`),
:func:`mdp`, :func:`factored`, and the problem's methods as functions (:func:`true_theta`,
:func:`expert_policy`, :func:`true_reliability`, :func:`simulate`, :func:`labelled`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import torch

from rimeo_ppl.errors import MDPValidationError
from rimeo_ppl.mdp import DTYPE, FactoredMDP, TabularMDP, factored_mdp
from rimeo_ppl.problem import TabularProblem
from rimeo_ppl.seeding import Seed

from ..common import check_identifiable

__all__ = [
    "ACTIONS",
    "DISCOUNT",
    "EE_LOCATIONS",
    "HOOKS",
    "IDENTITY_OBS_FEATURES",
    "NOISY_FEATURES",
    "OBS_FEATURES",
    "ONION_LOCATIONS",
    "PAPER_OBS_FEATURES",
    "PREDICTIONS",
    "REWARD_FEATURES",
    "SUCCESS",
    "TRUE_THETA",
    "expert_policy",
    "factored",
    "labelled",
    "mdp",
    "problem",
    "simulate",
    "true_reliability",
    "true_theta",
]

ONION_LOCATIONS = ("conveyor", "eye", "bin", "home", "placed")
PREDICTIONS = ("bad", "good", "unknown")
EE_LOCATIONS = ("conveyor", "eye", "bin", "home")
ACTIONS = ("ClaimNewOnion", "Pick", "Inspect", "PlaceInBin", "PlaceOnConveyor")

#: Probability that an action reaches its intended outcome (else the state is unchanged).
SUCCESS = 0.95
DISCOUNT = 0.99

#: Reward features phi (K = 11), in the order of the authors' code and true weights.
REWARD_FEATURES = (
    "GoodPlacedOnConveyor",     # 1 good onion placed on the conveyor
    "BadNotPlacedOnConveyor",   # 2 bad onion not placed on the conveyor
    "GoodNotPlacedInBin",       # 3 good onion not placed in the bin
    "BadPlacedInBin",           # 4 bad onion placed in the bin
    "NotStayingStill",          # 5 the intended next state differs from the state
    "ClaimNewOnion",            # 6 a new (unknown) onion is claimed on the conveyor
    "CreateList",               # 7 list variant only: identically 0 here
    "PickUnknownOnion",         # 8 pick an onion of unknown quality
    "PickKnownBadOnion",        # 9 pick an onion already known to be blemished
    "FinishList",               # 10 list variant only: identically 0 here
    "InspectPickedOnion",       # 11 inspect a picked onion of unknown quality
)
TRUE_THETA = (0.13986, 0.13986, 0.13986, 0.13986, 0.013986, 0.006993, 0.0, 0.27972, 0.0,
              0.0, 0.27972)

#: The 8 observation features of the paper / the authors' code, in the code's order.
PAPER_OBS_FEATURES = (
    "BlemishedOnion",      # prediction is bad
    "OnionMovesWithHand",  # Pick, PlaceInBin or PlaceOnConveyor
    "OnionRotates",        # Inspect
    "OnionToTable",        # PlaceOnConveyor
    "Pick",                # Pick
    "OnionOnConveyor",     # the onion is (still) on the conveyor
    "OnionToBin",          # PlaceInBin
    "HandAtEye",           # the hand is in the eye / inspection region
)
#: Exact identification features (perceived perfectly): with them psi separates every
#: valid pair, so noise-free perception returns the true pair (README: "Observation
#: features").
IDENTITY_OBS_FEATURES = ("OnionClassified", "HandAtConveyor", "HandAtBin")
OBS_FEATURES = PAPER_OBS_FEATURES + IDENTITY_OBS_FEATURES
#: The features the paper's Fig. 3 (left) puts noise on.
NOISY_FEATURES = ("BlemishedOnion", "OnionToBin", "OnionToTable")

_MANIPULATIONS = ("Pick", "PlaceInBin", "PlaceOnConveyor")


# ---------------------------------------------------------------------- the model
def _valid(s: dict) -> bool:
    """A held onion is where the hand is; a sorted onion lies where the hand left it."""
    o, e = s["onion"], s["ee"]
    if o in ("eye", "home", "bin"):
        return e == o
    if o == "placed":
        return e == "conveyor"
    return True


def _allowed(s: dict, a: str) -> bool:
    o, p = s["onion"], s["prediction"]
    if o == "conveyor":
        if p == "bad":  # a known-blemished onion must be removed
            return a == "Pick"
        return a in ("Pick", "ClaimNewOnion")
    if o == "home":
        return a == {"unknown": "Inspect", "bad": "PlaceInBin", "good": "PlaceOnConveyor"}[p]
    if o == "eye":
        if p == "unknown":
            return a == "Inspect"
        return a in ("PlaceInBin", "PlaceOnConveyor")
    return a == "ClaimNewOnion"  # bin, placed


def _outcomes(s: dict, a: str) -> list[tuple[float, dict]]:
    """Intended outcomes ``[(prob, next_state)]`` of ``a`` in ``s`` (before failures)."""
    if a == "Pick":
        return [(1.0, {"onion": "home", "prediction": s["prediction"], "ee": "home"})]
    if a == "Inspect":
        if s["prediction"] == "unknown":
            return [(0.5, {"onion": "eye", "prediction": p, "ee": "eye"})
                    for p in ("bad", "good")]
        return [(1.0, {"onion": "eye", "prediction": s["prediction"], "ee": "eye"})]
    if a == "PlaceInBin":
        return [(1.0, {"onion": "bin", "prediction": "unknown", "ee": "bin"})]
    if a == "PlaceOnConveyor":
        return [(1.0, {"onion": "placed", "prediction": "unknown", "ee": "conveyor"})]
    if a == "ClaimNewOnion":
        return [(1.0, {"onion": "conveyor", "prediction": "unknown", "ee": s["ee"]})]
    raise MDPValidationError("action", "unknown action", value=a)


def _dynamics(s: dict, a: str) -> list[tuple[float, dict]]:
    return [(SUCCESS * p, ns) for p, ns in _outcomes(s, a)] + [(1.0 - SUCCESS, dict(s))]


def _reward_features(s: dict, a: str) -> list[float]:
    """phi(s, a), evaluated on the intended outcome ``s'`` (as the authors' code does)."""
    nxt = _outcomes(s, a)[0][1]  # Inspect's two outcomes agree on every feature below
    p = s["prediction"]
    return [float(x) for x in (
        p == "good" and nxt["onion"] == "placed",
        p == "bad" and nxt["onion"] != "placed",
        p == "good" and nxt["onion"] != "bin",
        p == "bad" and nxt["onion"] == "bin",
        nxt != s,
        a == "ClaimNewOnion",
        False,
        s["onion"] == "conveyor" and p == "unknown" and a == "Pick",
        s["onion"] == "conveyor" and p == "bad" and a == "Pick",
        False,
        s["onion"] == "home" and p == "unknown" and a == "Inspect",
    )]


def _obs_features(s: dict, a: str) -> list[float]:
    """psi(s, a): binary observation features (paper's 8, then the identity block)."""
    return [float(x) for x in (
        s["prediction"] == "bad",
        a in _MANIPULATIONS,
        a == "Inspect",
        a == "PlaceOnConveyor",
        a == "Pick",
        s["onion"] == "conveyor",
        a == "PlaceInBin",
        s["ee"] == "eye",
        s["prediction"] != "unknown",
        s["ee"] == "conveyor",
        s["ee"] == "bin",
    )]


@functools.lru_cache(maxsize=1)
def factored() -> FactoredMDP:
    """The onion-sorting MDP with its state bookkeeping (cached)."""
    start = [{"onion": "conveyor", "prediction": p, "ee": e}
             for p in PREDICTIONS for e in EE_LOCATIONS]
    fm = factored_mdp(
        {"onion": ONION_LOCATIONS, "prediction": PREDICTIONS, "ee": EE_LOCATIONS},
        ACTIONS, _dynamics, _reward_features,
        discount=DISCOUNT, horizon=None, allowed=_allowed, obs_features=_obs_features,
        valid=_valid, start=start, initial="uniform",
        reward_feature_names=REWARD_FEATURES, obs_feature_names=OBS_FEATURES)
    check_identifiable(fm.mdp)
    return fm


def mdp() -> TabularMDP:
    """The onion-sorting :class:`~rimeo_ppl.mdp.TabularMDP` (cached; do not modify)."""
    return factored().mdp


#: The domain's hooks on its problem (resolved when first used: no pybullet at import).
RECORDED_HOOKS = ("recorded_sessions", "recorded_reliability", "recorded_labelled")
HOOKS = {"evaluate:sorting": f"{__package__}.sim:evaluate_sorting",
          **{h: f"{__package__}.recorded:{h}" for h in RECORDED_HOOKS}}


@functools.lru_cache(maxsize=1)
def problem() -> TabularProblem:
    """The onion-sorting :class:`~rimeo_ppl.problem.TabularProblem` (cached): :func:`mdp`, the
    authors' true reward, flip rate 0.3 on :data:`NOISY_FEATURES` (the paper's Fig. 3 left)
    and :data:`HOOKS` (the sorting evaluation, the recorded PyBullet data)."""
    return TabularProblem("onion_sorting", mdp(), theta=torch.tensor(TRUE_THETA, dtype=DTYPE),
                          noisy_features=NOISY_FEATURES, noise=0.3, hooks=HOOKS)


def true_theta() -> torch.Tensor:
    """The expert's true reward weights ``[K = 11]`` (the authors' code)."""
    return problem().true_theta()


def expert_policy() -> torch.Tensor:
    """The deterministic optimal policy ``[S, A]`` under :func:`true_theta` (one-hot)."""
    return problem().expert_policy()


def true_reliability(noise: float | Mapping[str, float] = 0.3) -> torch.Tensor:
    """``[M]`` ``P(psi_j)`` (:meth:`~rimeo_ppl.problem.TabularProblem.true_reliability`)."""
    return problem().true_reliability(noise)


def simulate(num_trajectories: int, length: int, noise: float | Mapping[str, float] = 0.3,
             seed: Seed = None, policy: torch.Tensor | None = None):
    """Simulated ``(noisy, truth)`` (:meth:`~rimeo_ppl.problem.TabularProblem.simulate`)."""
    return problem().simulate(num_trajectories, length, noise, seed, policy)


def labelled(count: int, seed: int, **options):
    """Labelled ``(noisy, truth)`` (:meth:`~rimeo_ppl.problem.TabularProblem.labelled`)."""
    return problem().labelled(count, seed, **options)
