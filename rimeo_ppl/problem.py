"""A tabular IRL problem: the MDP, the true reward, the expert and a simulated perception.

A :class:`TabularProblem` is what an experiment runs on: the paper's domains
(``rimeo_ppl.domains.onion_sorting.problem()``, ``perimeter_patrol.problem()``) and a
user's environments (:mod:`rimeo_ppl.interop`) are instances.  The perception is the
Eq. 6 observation model on ``psi`` with the reliabilities :meth:`true_reliability` gives;
:meth:`simulate` draws sessions, :meth:`labelled` labelled calibration data.  A domain
registers what only it has (its figures, its evaluations, its recorded data) as
:attr:`~TabularProblem.hooks`; the core calls them by name and imports no domain.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .mdp import DTYPE, MDPValidationError, TabularMDP
from .metrics import Misperception, misperception
from .models.perception import sample_observations
from .seeding import Seed, as_generator

log = logging.getLogger(__name__)

__all__ = ["HOOK_NAMES", "LABELLED_SEED_BASE", "MAX_RUN_SEED", "SimulationInfo",
           "TabularProblem", "labelled_seed", "reliability_vector", "session_seed"]

#: Labelled seeds lie at or above this: above every seed a run records under.
LABELLED_SEED_BASE = 2**62
#: Run seeds :func:`labelled_seed` accepts (``spec.seed + run`` below ``2**31``).
MAX_RUN_SEED = 2**31

#: The hooks a domain may register (and ``"evaluate:NAME"`` for any evaluation name).
HOOK_NAMES = ("figures", "recorded_sessions", "recorded_reliability", "recorded_labelled")


def session_seed(seed: int) -> int:
    """The torch seed of the simulated sessions of the run seeded ``seed`` (the runner's
    ``10_007 * seed + 17``)."""
    return 10_007 * int(seed) + 17


def labelled_seed(seed: int) -> int:
    """The seed of the labelled calibration data of the run seeded ``seed``:
    ``LABELLED_SEED_BASE + (session_seed(seed) + 2**31) mod 2**32``, disjoint from the seeds
    of every run ``s < MAX_RUN_SEED``.

    torch seeds its generator with the low 32 bits, ``session_seed(seed) + 2**31``: that is
    run ``s``'s session seed only if ``10_007 (s - seed) = 2**31 (mod 2**32)``, i.e.
    ``s - seed = 2**31 (mod 2**32)`` (10_007 is odd), which two seeds below ``2**31`` never
    satisfy.  Recordings take the whole seed (numpy's ``SeedSequence``): at least
    ``2**62``, above every run's recording seed (``s + 100_003 k``)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not (
            0 <= seed < MAX_RUN_SEED):
        raise MDPValidationError("seed", "expected an int in [0, 2**31)", value=seed)
    return LABELLED_SEED_BASE + (session_seed(seed) + 2**31) % 2**32


def reliability_vector(feature_names: Sequence[str], noisy_features: Sequence[str],
                       noise: float | Mapping[str, float]) -> torch.Tensor:
    """``[M]`` ``P(psi_j) = 1 - flip probability``: a float puts that flip probability on
    ``noisy_features`` (the others are perceived perfectly); a dict ``{feature: flip
    probability}`` sets features of ``feature_names`` by name (others: 0)."""
    names = list(feature_names)
    if isinstance(noise, Mapping):
        items = dict(noise)
    else:
        try:
            items = dict.fromkeys(noisy_features, float(noise))
        except (TypeError, ValueError) as exc:
            raise MDPValidationError("noise", "expected a float or a dict {feature: flip "
                                     "probability}", value=noise) from exc
    flips = torch.zeros(len(names), dtype=DTYPE)
    for name, q in items.items():
        if name not in names:
            raise MDPValidationError("noise", f"unknown observation feature (known: {names})",
                                     value=name)
        if not 0.0 <= float(q) <= 1.0:
            raise MDPValidationError("noise", "flip probability must lie in [0, 1]", name,
                                     float(q))
        flips[names.index(name)] = float(q)
    return 1.0 - flips


class TabularProblem:
    """An MDP with its true reward, its expert and a simulated perception.

    Args:
        name: a label (used in experiment outputs).
        mdp: the :class:`TabularMDP` (with observation features).
        reward: ``[S, A]`` expected reward ``r(s, a)``; the expert is optimal under it.
            ``None``: ``phi @ theta``, and the expert is optimal under ``theta`` on ``mdp``.
        theta: true weights of ``mdp``'s reward features when ``r = phi @ theta``, else
            ``None`` (then ``reward`` is needed).
        noisy_features: names of the observation features that a float ``noise`` perturbs
            in :meth:`true_reliability` (default: all).
        noise: the default flip rate of :meth:`true_reliability` and :meth:`simulate`.
        hooks: ``{name: callable or "module:attribute"}`` of a domain's own functions
            (resolved on first use by :meth:`hook`): ``"figures"`` ``(arrays, out, name) ->
            [paths]``, ``"evaluate:NAME"`` ``(policy, seed=, **options)``, and the recorded
            data ``"recorded_sessions"``, ``"recorded_reliability"``,
            ``"recorded_labelled"`` ``(count, seed, length=) -> (noisy, truth)``.
    """

    def __init__(self, name: str, mdp: TabularMDP, reward: torch.Tensor | None = None,
                 theta: torch.Tensor | None = None,
                 noisy_features: Sequence[str] | None = None, *,
                 noise: float | Mapping[str, float] = 0.2,
                 hooks: Mapping[str, Callable | str] | None = None):
        if mdp.obs_features is None:
            raise MDPValidationError("obs_features", "a problem needs observation features")
        if theta is not None:
            theta = torch.as_tensor(theta, dtype=DTYPE)
            if tuple(theta.shape) != (mdp.num_reward_features,):
                raise MDPValidationError("theta", f"expected [{mdp.num_reward_features}]",
                                         value=tuple(theta.shape))
        elif reward is None:
            raise MDPValidationError("reward", "give the reward [S, A] or theta")
        self._plan_on_theta = reward is None
        reward = mdp.reward_features @ theta if reward is None else torch.as_tensor(
            reward, dtype=DTYPE)
        if tuple(reward.shape) != (mdp.num_states, mdp.num_actions):
            raise MDPValidationError("reward", f"expected [{mdp.num_states}, "
                                     f"{mdp.num_actions}]", value=tuple(reward.shape))
        self.name, self._mdp, self.reward, self._theta = str(name), mdp, reward, theta
        names = list(mdp.obs_feature_names)
        self.noisy_features = tuple(names if noisy_features is None else noisy_features)
        unknown = [f for f in self.noisy_features if f not in names]
        if unknown:
            raise MDPValidationError("noisy_features", f"unknown features (known: {names})",
                                     value=unknown)
        reliability_vector(names, self.noisy_features, noise)  # checked once here
        self.noise = noise
        self.hooks = dict(hooks or {})
        for key, ref in self.hooks.items():
            if key not in HOOK_NAMES and not (isinstance(key, str) and key.startswith("evaluate:")):
                raise MDPValidationError("hooks", f"unknown hook (known: {list(HOOK_NAMES)} and "
                                         "'evaluate:NAME')", value=key)
            if not (callable(ref) or isinstance(ref, str) and ref.count(":") == 1):
                raise MDPValidationError("hooks", "expected a callable or 'module:attribute'",
                                         key, ref)
        self._expert: torch.Tensor | None = None
        self._absorbing: torch.Tensor | None = None

    def __repr__(self) -> str:
        m = self._mdp
        return (f"TabularProblem({self.name!r}: S={m.num_states}, A={m.num_actions}, "
                f"K={m.num_reward_features}, M={m.num_obs_features}, "
                f"horizon={m.horizon}, discount={m.discount})")

    def mdp(self) -> TabularMDP:
        return self._mdp

    def hook(self, name: str) -> Callable | None:
        """The domain's registered hook ``name`` (``None`` if it has none)."""
        ref = self.hooks.get(name)
        if isinstance(ref, str):
            module, _, attr = ref.partition(":")
            ref = self.hooks[name] = getattr(importlib.import_module(module), attr)
        return ref

    def __getattr__(self, name: str):
        """The hooks of :data:`HOOK_NAMES` as attributes (``problem.recorded_sessions``),
        as the experiment runner reads them from a domain module."""
        hook = self.hook(name) if name in HOOK_NAMES and "hooks" in self.__dict__ else None
        if hook is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return hook

    @property
    def absorbing_states(self) -> torch.Tensor:
        """``[S]`` bool: the states that every allowed action leaves with probability 0
        (terminal states made absorbing, FrozenLake's holes and goal).  No action matters
        there, so :func:`~rimeo_ppl.metrics.learned_behavior_accuracy` leaves them out when
        given the problem."""
        if self._absorbing is None:
            m = self._mdp
            stay = m.dense_transitions().diagonal(dim1=0, dim2=2).T  # [S, A]: T[s, a, s]
            self._absorbing = ((stay >= 1.0 - 1e-9) | ~m.allowed).all(-1)
        return self._absorbing.clone()

    def true_theta(self) -> torch.Tensor | None:
        return None if self._theta is None else self._theta.clone()

    def reward_mdp(self) -> TabularMDP:
        """The same dynamics with the single reward feature ``r(s, a)`` (weight 1)."""
        m = self._mdp
        return TabularMDP(m.transitions, self.reward[..., None], m.initial, m.discount,
                          m.horizon, allowed=m.allowed, state_names=m.state_names,
                          action_names=m.action_names, reward_feature_names=["reward"])

    def expert_policy(self) -> torch.Tensor:
        """A deterministic optimal policy under the true reward (cached)."""
        if self._expert is None:
            from .planning import optimal_policy

            self._expert = (optimal_policy(self._mdp, self._theta) if self._plan_on_theta
                            else optimal_policy(self.reward_mdp(), torch.ones(1, dtype=DTYPE)))
        return self._expert.clone()

    def true_reliability(self, noise: float | Mapping[str, float] | None = None
                         ) -> torch.Tensor:
        """``[M]`` ``P(psi_j) = 1 - flip probability`` (:func:`reliability_vector` on
        :attr:`noisy_features`; ``None``: the problem's default :attr:`noise`)."""
        return reliability_vector(self._mdp.obs_feature_names, self.noisy_features,
                                  self.noise if noise is None else noise)

    def simulate(self, num_trajectories: int, length: int,
                 noise: float | Mapping[str, float] | None = None, seed: Seed = None,
                 policy: torch.Tensor | None = None, *, wrong_steps: float | None = None,
                 return_info: bool = False):
        """Simulated demonstrations ``(noisy, truth)``: the expert (or ``policy``) rolled out
        from the initial distribution, each pair perceived through the Eq. 6 observation
        model with :meth:`true_reliability` ``(noise)``; the confidence is the Eq. 6
        kernel value (:func:`rimeo_ppl.models.perception.sample_observations`).  A seeded
        ``torch.Generator`` is advanced (a stream of sessions); an int seeds one call.

        ``noise`` is a flip probability *per observation feature*: with the binary psi of
        a converted environment (state bits and a one-hot action) 0.1 misperceives about
        half of the steps.  ``wrong_steps`` instead targets the expected fraction of
        misperceived steps (the flip rate on :attr:`noisy_features` is solved for on the
        rolled-out pairs).  The fractions drawn are logged (INFO) and, with
        ``return_info=True``, returned as a third element: a :class:`SimulationInfo`.
        """
        m = self._mdp
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
            raise MDPValidationError("length", "expected a positive int", value=length)
        if m.horizon is not None and length > m.horizon:
            raise MDPValidationError("length", f"longer than the horizon {m.horizon} of "
                                     f"problem {self.name!r} (simulate at most {m.horizon} "
                                     "steps)", value=length)
        if wrong_steps is not None and noise is not None:
            raise MDPValidationError("noise", "give noise (a flip rate per feature) or "
                                     "wrong_steps (a fraction of steps), not both",
                                     value=noise)
        gen = as_generator(seed)  # one stream for the rollout and the perception
        pol = self.expert_policy() if policy is None else torch.as_tensor(policy, dtype=DTYPE)
        truth = m.rollout(pol, num_trajectories, int(length), seed=gen)
        if wrong_steps is not None:
            noise = self.flip_rate_for(wrong_steps, truth)
        noise = self.noise if noise is None else noise
        reliability = self.true_reliability(noise)
        noisy = sample_observations(m, truth, reliability, gen)
        if not (return_info or log.isEnabledFor(logging.INFO)):
            return noisy, truth
        drawn = misperception(m, noisy, truth)
        log.info("%s: simulated noise %s: %s", self.name, _noise_label(noise), drawn)
        if not return_info:
            return noisy, truth
        return noisy, truth, SimulationInfo(**vars(drawn), noise=noise,
                                            reliability=reliability)

    def labelled(self, count: int, seed: int, *, data: str = "sim", length: int | None = None,
                 noise: float | Mapping[str, float] | None = None):
        """``count`` labelled trajectories ``(noisy, truth)`` for calibration, matching step
        by step, drawn under :func:`labelled_seed` ``(seed)``: never a seed the experiment
        run ``seed`` draws its sessions from.

        ``data="sim"``: :meth:`simulate` (``length`` default 10, at most the horizon;
        ``noise`` default :attr:`noise`); ``data="recorded"``: the domain's labelled
        calibration recording (its ``"recorded_labelled"`` hook; ``length`` its default).
        """
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
            raise MDPValidationError("count", "expected a positive int", value=count)
        key = labelled_seed(seed)
        if data == "recorded":
            hook = self.hook("recorded_labelled")
            if hook is None:
                raise MDPValidationError("data", f"problem {self.name!r} has no labelled "
                                         "recording", value=data)
            return hook(int(count), key, **({} if length is None else {"length": length}))
        if data != "sim":
            raise MDPValidationError("data", "expected 'sim' or 'recorded'", value=data)
        if length is None:
            length = min(10, self._mdp.horizon or 10)
        return self.simulate(int(count), length, noise, key)

    def expected_wrong_steps(self, noise: float | Mapping[str, float],
                             truth: Sequence) -> float:
        """The expected fraction of misperceived steps on the true pairs of ``truth`` at
        flip rate ``noise``: the mean of ``1 - P(o = g | g)`` (Eq. 6, normalized)."""
        from .data import observed_batch
        from .models.observation import FeatureNoise

        m = self._mdp
        batch = observed_batch(m, truth, field="truth")
        g, counts = batch.pairs[batch.mask].unique(return_counts=True)
        model = FeatureNoise(None, self.true_reliability(noise))
        log_stay = model.log_prob(m, g).gather(-1, g[:, None]).squeeze(-1)
        return float((counts * (1.0 - log_stay.exp())).sum() / counts.sum())

    def flip_rate_for(self, wrong_steps: float, truth: Sequence) -> float:
        """The flip rate on :attr:`noisy_features` at which the expected fraction of
        misperceived steps of ``truth`` is ``wrong_steps`` (bisection on ``[0, 0.5]``)."""
        target = float(wrong_steps) if isinstance(wrong_steps, (int, float)) and not \
            isinstance(wrong_steps, bool) else float("nan")
        top = self.expected_wrong_steps(0.5, truth)
        if not 0.0 <= target <= top:
            raise MDPValidationError("wrong_steps", f"expected a fraction of misperceived "
                                     f"steps in [0, {top:.3f}] (at flip rate 0.5 on "
                                     f"{len(self.noisy_features)} features every "
                                     "observation is a guess)", value=wrong_steps)
        lo, hi = 0.0, 0.5
        while hi - lo > 1e-12:
            mid = 0.5 * (lo + hi)
            if self.expected_wrong_steps(mid, truth) < target:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)


@dataclass(frozen=True)
class SimulationInfo(Misperception):
    """What :meth:`TabularProblem.simulate` drew (``return_info=True``): the
    :class:`~rimeo_ppl.metrics.Misperception` of the drawn data, plus

    Attributes:
        noise: the flip rate (per feature, or by feature name) used.
        reliability: ``[M]`` the true ``P(psi_j)``.
    """

    noise: float | Mapping[str, float]
    reliability: torch.Tensor


def _noise_label(noise) -> str:
    if isinstance(noise, Mapping):
        return "{" + ", ".join(f"{k}: {float(v):.3g}" for k, v in noise.items()) + "}"
    return f"{float(noise):.3g} per feature"
