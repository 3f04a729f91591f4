"""PyBullet simulation of onion sorting: a Panda demonstrates, a camera watches.

Design notes: ``domains/README.md``, "Onion sorting in PyBullet".
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.errors import SimulationError
from rimeo_ppl.mdp import MDPValidationError

from ..common import check_policy, save_recording, trajectories_from_steps
from . import perception as P
from . import training
from .geometry import BELT_CENTER_X, ONION_RADIUS, ONION_Z, QUEUE_SLOTS, QUEUE_SPACING
from .mdp import ACTIONS, expert_policy, factored
from .primitives import GRASP_SIGMA, GRASP_TOLERANCE, Outcome
from .scene import OnionScene, make_perceiver
from .training import render_blemish_examples

__all__ = [
    "BELT_CENTER_X",
    "GRASP_SIGMA",
    "GRASP_TOLERANCE",
    "ONION_RADIUS",
    "ONION_Z",
    "QUEUE_SPACING",
    "OnionScene",
    "Outcome",
    "SortingResult",
    "StepRecord",
    "demonstration_steps",
    "evaluate_sorting",
    "perception_report",
    "record_demonstrations",
    "render_blemish_examples",
]


# ---------------------------------------------------------------------- perception glue
_perceiver = make_perceiver  # the learner's perception of a scene


@dataclass(frozen=True)
class StepRecord:
    """One demonstrated step: ground truth and the learner's perception of it."""

    true_state: int
    true_action: int
    next_state: int
    success: bool
    perceived: P.PerceivedStep


def _sample_action(policy: torch.Tensor, s: int, rng: np.random.Generator) -> int:
    row = policy[s].numpy().astype(float)
    row = row / row.sum()
    return int(rng.choice(len(row), p=row))


def demonstration_steps(num_trajectories: int, length: int, seed: int = 0,
                        policy: torch.Tensor | None = None, scene: OnionScene | None = None,
                        **perceiver_kwargs) -> list[list[StepRecord]]:
    """Act out ``num_trajectories`` trajectories of ``length`` steps and perceive them.

    The lower-level form of :func:`record_demonstrations`: returns, per trajectory, the
    :class:`StepRecord` of each step (ground truth, outcome, perception details).
    """
    fm = factored()
    m = fm.mdp
    pol = check_policy(expert_policy() if policy is None else policy, m, allowed_only=True)
    if num_trajectories <= 0 or length <= 0:
        raise MDPValidationError("num_trajectories/length", "must be positive",
                                 value=(num_trajectories, length))
    own = scene is None
    scene = scene or OnionScene(seed)
    try:
        rng = np.random.default_rng([int(seed), 3])
        perceiver = _perceiver(scene, seed, **perceiver_kwargs)
        T = m.dense_transitions()
        p0 = m.initial.numpy()
        out = []
        for _ in range(num_trajectories):
            s0 = int(rng.choice(m.num_states, p=p0 / p0.sum()))
            prefix = scene.setup(fm.states[s0])
            perceiver.start(scene.render(), scene.current.body)
            for a in prefix:
                res = scene.execute(a, force_success=True)
                perceiver.observe_step(res.key_frames, res.after)
            if scene.state() != fm.states[s0]:
                raise SimulationError(f"setup reached {scene.state()}, wanted {fm.states[s0]}")
            steps = []
            s = s0
            for _t in range(length):
                a = _sample_action(pol, s, rng)
                res = scene.execute(ACTIONS[a])
                step = perceiver.observe_step(res.key_frames, res.after)
                nxt = scene.state()
                if nxt not in fm.index or T[s, a, fm.index[nxt]] <= 0:
                    raise SimulationError(f"simulation left the MDP: {fm.states[s]} --"
                                       f"{ACTIONS[a]}--> {nxt}")
                s_next = fm.index[nxt]
                steps.append(StepRecord(s, a, s_next, res.success, step))
                s = s_next
            out.append(steps)
        return out
    finally:
        if own:
            scene.close()


def record_demonstrations(num_trajectories: int, length: int, seed: int = 0,
                          policy: torch.Tensor | None = None,
                          save_to: str | os.PathLike | None = None, **perception
                          ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """Record demonstrations in the simulation: ``(noisy observations, ground truth)``.

    The demonstrator follows ``policy`` ([S, A], default the expert's; sampled if it is
    stochastic, and it may only use allowed actions) from the MDP's initial distribution.
    The learner's camera perception yields, per step, the most confident *valid* pair of
    the MDP (an invalid combination of per-factor estimates is never reported) and its
    score ``c`` in (0, 1] (see :mod:`.perception`).  Deterministic under ``seed``.

    ``perception`` keyword arguments go to :class:`.perception.Perceiver` (e.g.
    ``depth_noise=0.08`` for a noisier camera).  With ``save_to`` (a directory), writes
    ``noisy.jsonl`` and ``truth.jsonl`` there (JSON Lines, see
    :func:`rimeo_ppl.data.save_trajectories`) so that experiments can replay them.
    """
    records = demonstration_steps(num_trajectories, length, seed=seed, policy=policy,
                                  **perception)
    truth, noisy = (list(x) for x in zip(*(trajectories_from_steps(st) for st in records)))
    if save_to is not None:
        save_recording(save_to, noisy, truth)
    return noisy, truth


# ---------------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class SortingResult:
    """Sorting performance (the paper's Fig. 3 right).

    TP: blemished onions in the bin; FP: good onions in the bin; TN: good onions left or
    placed on the conveyor; FN: blemished onions left on the conveyor.  Precision is
    TP / (TP + FP) and recall TP / (TP + FN) (0 when undefined).
    """

    tp: int
    fp: int
    tn: int
    fn: int
    steps: int
    capped: int  # onions abandoned at the step cap
    per_collection: tuple = field(default=())

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0

    def to_dict(self) -> dict:
        return {"TP": self.tp, "FP": self.fp, "TN": self.tn, "FN": self.fn,
                "precision": self.precision, "recall": self.recall, "steps": self.steps,
                "capped": self.capped}


def evaluate_sorting(policy: torch.Tensor, collections: int = 6,
                     onions_per_collection: int = 4, blemished: int = 2, seed: int = 0,
                     max_steps_per_onion: int = 8) -> SortingResult:
    """The robot sorts onions with ``policy`` ([S, A]) acting on its own perception.

    Per collection, ``onions_per_collection`` onions (``blemished`` of them blemished, in
    random order and orientation) come along the belt.  At every step the robot estimates
    the state from the camera (:meth:`.perception.Perceiver.state_estimate`), takes the
    policy's most probable action there (ties: the first) and executes it (see
    :meth:`OnionScene.execute` with ``evaluation=True``: an action that cannot be done in
    the true scene, e.g. because the perceived state was wrong, is a no-op).  An onion
    gets at most ``max_steps_per_onion`` steps; then it is put back on the belt if held
    and the next one is claimed.  Onions are counted
    at the end of each collection (in the bin or not), and the bin is emptied.
    """
    fm = factored()
    m = fm.mdp
    pol = check_policy(policy, m, allowed_only=False)
    if not 0 <= blemished <= onions_per_collection or onions_per_collection <= 0:
        raise MDPValidationError("blemished", "need 0 <= blemished <= onions_per_collection "
                                 "and onions_per_collection > 0",
                                 value=(blemished, onions_per_collection))
    if onions_per_collection > QUEUE_SLOTS + 1 + 2:
        raise MDPValidationError("onions_per_collection", "at most 6 onions per collection "
                                 "fit the scene", value=onions_per_collection)
    best = pol.argmax(-1).numpy()
    tp = fp = tn = fn = steps = capped = 0
    per = []
    with OnionScene(seed) as scene:
        rng = np.random.default_rng([int(seed), 5])
        perceiver = _perceiver(scene, seed)
        for _c in range(collections):
            quals = [True] * blemished + [False] * (onions_per_collection - blemished)
            quals = [bool(x) for x in rng.permutation(quals)]
            scene.start_collection(quals)
            batch = [scene.current] + [o for o in scene.onions if o.where == "belt"
                                       and o is not scene.current]
            batch_ids = [o.body for o in batch]
            perceiver.start(scene.render(), scene.current.body)
            while scene.current is not None:
                onion = scene.current
                for _k in range(max_steps_per_onion):
                    est = perceiver.state_estimate()
                    a = ACTIONS[int(best[est.state])]
                    res = scene.execute(a, evaluation=True)
                    perceiver.observe_step(res.key_frames, res.after)
                    steps += 1
                    if scene.current is not onion:
                        break
                else:
                    capped += 1
                    res = scene.execute("ClaimNewOnion", force_success=True, evaluation=True)
                    perceiver.observe_step(res.key_frames, res.after)
            counts = {"TP": 0, "FP": 0, "TN": 0, "FN": 0}
            for o in scene.onions:
                if o.body not in batch_ids:
                    continue
                in_bin = o.where != "parked" and scene.bin_box.contains(scene.onion_position(o))
                key = ("TP" if o.blemished else "FP") if in_bin else (
                    "FN" if o.blemished else "TN")
                counts[key] += 1
            tp += counts["TP"]
            fp += counts["FP"]
            tn += counts["TN"]
            fn += counts["FN"]
            per.append(counts)
    return SortingResult(tp, fp, tn, fn, steps, capped, tuple(per))


def perception_report(num_trajectories: int = 30, length: int = 3, seed: int = 100,
                      policy: torch.Tensor | None = None, blemish_examples: int = 120
                      ) -> dict:
    """Per-factor accuracy and calibration of the perception on rendered labelled data.

    Steps come from :func:`demonstration_steps` (default policy: uniform over the allowed
    actions, so that every state and action shows up); the blemish classifier is also
    scored on a fresh set of :func:`render_blemish_examples`.  Returns a dict of numbers.
    """
    fm = factored()
    m = fm.mdp
    if policy is None:
        policy = m.allowed.to(m.dtype)
        policy = policy / policy.sum(-1, keepdim=True)
    records = [r for tr in demonstration_steps(num_trajectories, length, seed, policy)
               for r in tr]
    rows = {"onion": [], "prediction": [], "ee": [], "action": [], "pair": []}
    for r in records:
        st, ob = fm.states[r.true_state], fm.states[r.perceived.state]
        b = r.perceived.before
        for f, (q, names) in {"onion": (b.q_onion, P.ONION_LOCATIONS),
                              "prediction": (b.q_prediction, P.PREDICTIONS),
                              "ee": (b.q_ee, P.EE_LOCATIONS)}.items():
            k = fm.factor_names.index(f)
            rows[f].append((ob[k] == st[k], float(q[names.index(ob[k])])))
        rows["action"].append((r.perceived.action == r.true_action,
                               float(r.perceived.q_action[r.perceived.action])))
        rows["pair"].append((r.perceived.state == r.true_state
                             and r.perceived.action == r.true_action,
                             r.perceived.confidence))
    report: dict = {"steps": len(records)}
    for f, vals in rows.items():
        ok = np.array([v[0] for v in vals], float)
        conf = np.array([v[1] for v in vals], float)
        report[f] = {
            "accuracy": float(ok.mean()),
            "mean_confidence": float(conf.mean()),
            "confidence_correct": float(conf[ok > 0].mean()) if ok.any() else float("nan"),
            "confidence_wrong": float(conf[ok == 0].mean()) if (ok == 0).any() else float(
                "nan"),
            "ece": P.expected_calibration_error(conf, ok),
        }
    if blemish_examples <= 0:
        return report
    x, y = training.render_blemish_examples(blemish_examples, seed=seed + 1)
    prob = P.blemish_classifier().prob(x)
    pred = prob > 0.5
    conf = np.where(pred, prob, 1 - prob)
    ok = pred == (y > 0.5)
    report["blemish_classifier"] = {
        "accuracy": float(ok.mean()),
        "confidence_correct": float(conf[ok].mean()) if ok.any() else float("nan"),
        "confidence_wrong": float(conf[~ok].mean()) if (~ok).any() else float("nan"),
        "ece": P.expected_calibration_error(conf, ok),
        "log_loss": float(-np.mean(y * np.log(prob + 1e-12)
                                   + (1 - y) * np.log(1 - prob + 1e-12))),
    }
    return report
