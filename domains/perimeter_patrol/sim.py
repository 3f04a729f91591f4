"""PyBullet simulation of the perimeter patrol: a patroller acts out the tabular MDP, the
learner watches it from a vantage point with a limited field of view, then tries to
slip past it.

Design notes: ``domains/README.md``, "Perimeter patrol in PyBullet".
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.errors import MDPValidationError, SimulationError

from .._pybullet import p, pybullet_data
from ..common import check_policy, save_recording, trajectories_from_steps
from . import perception as P
from .mdp import (
    ACTIONS,
    HEADING_DELTA,
    NUM_COLS,
    NUM_ROWS,
    OPEN_CELLS,
    SUCCESS,
    expert_policy,
    factored,
    is_open,
)

__all__ = [
    "BreachPlan",
    "BreachResult",
    "GOAL",
    "PatrolScene",
    "START",
    "StepRecord",
    "demonstration_steps",
    "detection_matrix",
    "evaluate_breach",
    "plan_breach",
    "predict_patroller",
    "record_demonstrations",
]

SUBSTEPS = 4
JITTER_POS = 0.02
JITTER_YAW = math.radians(2.0)
HESITATE = 1.0 / 3.0
ROBOT_SCALE = 0.5
START = (0, 8)
GOAL = (16, 1)
SIGHT = 2
PARK_XY = (-5.0, 5.0)

_CELL_ID = np.full((NUM_ROWS, NUM_COLS), -1, dtype=np.int64)
for _i, (_r, _c) in enumerate(OPEN_CELLS):
    _CELL_ID[_r, _c] = _i


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@contextlib.contextmanager
def _quiet_stdout():
    """Silence PyBullet's C-level URDF importer warnings (the Husky has inertia-less links)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def _quat(yaw: float) -> list[float]:
    return list(p.getQuaternionFromEuler((0.0, 0.0, yaw)))


class PatrolScene:
    """The hallway with the patroller (and the learner).  A context manager.

    Args:
        seed: seeds the outcome draws and execution jitter (``np.random.default_rng``).
        observer: the learner's sensor.
        on_substep: optional callback ``f(scene)`` after every interpolated pose.
    """

    def __init__(self, seed: int = 0, observer: P.Observer | None = None,
                 on_substep: Callable[[PatrolScene], None] | None = None):
        self.rng = np.random.default_rng([int(seed), 0])
        self.observer = observer or P.Observer()
        self.on_substep = on_substep
        self.fm = factored()
        self.client = p.connect(p.DIRECT)
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ construction
    def _box(self, center, half, rgba) -> int:
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba,
                                  physicsClientId=c)
        return p.createMultiBody(0.0, col, vis, basePosition=center, physicsClientId=c)

    def _build(self) -> None:
        c = self.client
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        h = P.WALL_HEIGHT / 2
        grey = (0.55, 0.55, 0.58, 1)
        cx, cy = (NUM_COLS - 1) / 2 * P.CELL, -(NUM_ROWS - 1) / 2 * P.CELL
        self._box((cx, cy, -0.05), ((NUM_COLS + 2) / 2 * P.CELL, (NUM_ROWS + 2) / 2 * P.CELL,
                                    0.05), (0.85, 0.85, 0.8, 1))
        self.walls = []
        for r in range(-1, NUM_ROWS + 1):
            for col in range(-1, NUM_COLS + 1):
                if not is_open(r, col):
                    x, y = P.cell_center(r, col)
                    self.walls.append(self._box((x, y, h), (P.CELL / 2,) * 2 + (h,), grey))
        with _quiet_stdout():
            self.patroller = p.loadURDF("husky/husky.urdf", [0, 0, 0],
                                        globalScaling=ROBOT_SCALE, physicsClientId=c)
        self.learner = p.loadURDF("r2d2.urdf", [*PARK_XY, 0.24], globalScaling=ROBOT_SCALE,
                                  physicsClientId=c)
        for body, rgba in ((self.patroller, (0.8, 0.1, 0.1, 1)),
                           (self.learner, (0.1, 0.7, 0.2, 1))):
            for link in range(-1, p.getNumJoints(body, physicsClientId=c)):
                p.changeVisualShape(body, link, rgbaColor=rgba, physicsClientId=c)
        self._pose = (0.0, 0.0, 0.0)
        self.set_patroller(0)

    def close(self) -> None:
        if getattr(self, "client", None) is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    def __enter__(self) -> PatrolScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ patroller
    def _place(self, x: float, y: float, yaw: float) -> None:
        p.resetBasePositionAndOrientation(self.patroller, [x, y, 0.0], _quat(yaw),
                                          physicsClientId=self.client)
        self._pose = (x, y, yaw)

    def _jittered(self, row: int, col: int, heading: int) -> tuple[float, float, float]:
        x, y = P.cell_center(row, col)
        e = self.rng.standard_normal(3)
        return (float(x + JITTER_POS * e[0]), float(y + JITTER_POS * e[1]),
                heading * math.pi / 2 + JITTER_YAW * e[2])

    def set_patroller(self, state: int) -> None:
        """Put the patroller at MDP state ``state`` (exactly on the cell centre)."""
        r, c, h = self.fm.states[state]
        x, y = P.cell_center(r, c)
        self._place(float(x), float(y), h * math.pi / 2)

    def patroller_pose(self) -> tuple[float, float, float]:
        """``(x, y, yaw)`` of the patroller, read from PyBullet."""
        pos, orn = p.getBasePositionAndOrientation(self.patroller, physicsClientId=self.client)
        return pos[0], pos[1], p.getEulerFromQuaternion(orn)[2]

    def patroller_state(self) -> int:
        """The MDP state of the patroller's pose: nearest cell centre and heading."""
        x, y, yaw = self.patroller_pose()
        r, c = int(round(-y / P.CELL)), int(round(x / P.CELL))
        h = int(round(_wrap(yaw) / (math.pi / 2))) % 4
        if not is_open(r, c):
            raise SimulationError(f"patroller off the map at {(x, y)} (cell {(r, c)})")
        return self.fm.index[(r, c, h)]

    def _interpolate(self, target: tuple[float, float, float], frac: float = 1.0,
                     back: bool = False) -> None:
        x0, y0, a0 = self._pose
        x1, y1, a1 = target
        da = _wrap(a1 - a0)
        path = [frac * (k + 1) / SUBSTEPS for k in range(SUBSTEPS)]
        if back:
            path += path[-2::-1] + [0.0]
        for u in path:
            p.resetBasePositionAndOrientation(
                self.patroller, [x0 + u * (x1 - x0), y0 + u * (y1 - y0), 0.0],
                _quat(a0 + u * da), physicsClientId=self.client)
            if self.on_substep is not None:
                self.on_substep(self)
        if not back:
            self._pose = (x1, y1, a0 + da)

    def execute(self, action: int | str, success: bool | None = None) -> bool:
        """Act out one MDP action; returns whether the intended outcome happened.

        ``success`` forces the outcome (``None``: drawn with probability ``SUCCESS`` from
        the scene's generator).  Moving into a wall and ``Stop`` never change the state.
        """
        a = ACTIONS.index(action) if isinstance(action, str) else int(action)
        if not 0 <= a < len(ACTIONS):
            raise MDPValidationError("action", "unknown action", value=action)
        u = self.rng.random()  # always drawn: the stream does not depend on the action
        ok = (u < SUCCESS) if success is None else bool(success)
        r, c, h = self.fm.states[self.patroller_state()]
        name = ACTIONS[a]
        if name == "MoveForward":
            dr, dc = HEADING_DELTA[h]
            target = (r + dr, c + dc, h) if is_open(r + dr, c + dc) else None
        elif name == "TurnLeft":
            target = (r, c, (h + 1) % 4)
        elif name == "TurnRight":
            target = (r, c, (h - 1) % 4)
        else:
            target = None
        if target is None:  # Stop, or a wall ahead: stay where it is
            self._place(*self._jittered(r, c, h))
            return True
        x, y = P.cell_center(target[0], target[1])
        goal = (float(x), float(y), target[2] * math.pi / 2)
        if ok:
            self._interpolate(goal)
            self._place(*self._jittered(*target))
        else:
            self._interpolate(goal, HESITATE, back=True)
            self._place(*self._jittered(r, c, h))
        return ok

    # ------------------------------------------------------------ learner
    def set_learner(self, cell: tuple[int, int] | None, yaw: float = 0.0) -> None:
        """Put the learner robot on ``(row, col)`` (``None``: park it off the map)."""
        if cell is None:
            pos = [*PARK_XY, 0.24]
        else:
            x, y = P.cell_center(*cell)
            pos = [float(x), float(y), 0.24]
        # r2d2 faces +y in its model frame.
        p.resetBasePositionAndOrientation(self.learner, pos, _quat(yaw - math.pi / 2),
                                          physicsClientId=self.client)

    def learner_cell(self) -> tuple[int, int]:
        pos, _ = p.getBasePositionAndOrientation(self.learner, physicsClientId=self.client)
        return int(round(-pos[1] / P.CELL)), int(round(pos[0] / P.CELL))

    def sense(self, rng: np.random.Generator) -> P.PoseReading:
        """The learner's sensor reading of the patroller."""
        return P.sense(self.client, self.observer, self.patroller, rng)


# ---------------------------------------------------------------------- demonstrations
@dataclass(frozen=True)
class StepRecord:
    """One demonstrated step: ground truth, whether it was observed, the perception."""

    true_state: int
    true_action: int
    next_state: int
    success: bool
    in_view: bool
    perceived: P.PerceivedPair | None


def _sample_action(policy: np.ndarray, s: int, rng: np.random.Generator) -> int:
    return int(rng.choice(policy.shape[1], p=policy[s]))


def demonstration_steps(num_trajectories: int, length: int, seed: int = 0,
                        policy: torch.Tensor | None = None, scene: PatrolScene | None = None,
                        observer: P.Observer | None = None) -> list[list[StepRecord]]:
    """Act out and sense ``num_trajectories`` trajectories of ``length`` steps (all steps,
    observed or not; see :func:`record_demonstrations`).  ``observer`` replaces the
    scene's sensor (e.g. :data:`.perception.HALLWAY_OBSERVER`)."""
    fm = factored()
    m = fm.mdp
    pol = check_policy(expert_policy() if policy is None else policy, m).numpy()
    if num_trajectories <= 0 or length <= 0:
        raise MDPValidationError("num_trajectories/length", "must be positive",
                                 value=(num_trajectories, length))
    own = scene is None
    scene = scene or PatrolScene(seed)
    saved_observer = scene.observer
    if observer is not None:
        scene.observer = observer
    try:
        rng = np.random.default_rng([int(seed), 3])
        noise = np.random.default_rng([int(seed), 7])
        perceiver = P.PatrolPerceiver(m, fm.states)
        T = perceiver.transitions
        p0 = m.initial.numpy()
        p0 = p0 / p0.sum()
        scene.set_learner(None)
        out = []
        for _ in range(num_trajectories):
            s = int(rng.choice(m.num_states, p=p0))
            scene.set_patroller(s)
            reading = scene.sense(noise)
            steps = []
            for _t in range(length):
                a = _sample_action(pol, s, rng)
                ok = scene.execute(a)
                s_next = scene.patroller_state()
                if T[s, a, s_next] <= 0:
                    raise SimulationError(f"simulation left the MDP: {fm.states[s]} --"
                                       f"{ACTIONS[a]}--> {fm.states[s_next]}")
                nxt = scene.sense(noise)
                seen = perceiver.observe(reading, nxt)
                steps.append(StepRecord(s, a, s_next, ok, seen is not None, seen))
                s, reading = s_next, nxt
            out.append(steps)
        return out
    finally:
        scene.observer = saved_observer
        if own:
            scene.close()


def in_view_segments(steps: list[StepRecord]) -> list[list[StepRecord]]:
    """Maximal runs of consecutive observed steps of one trajectory."""
    segs, cur = [], []
    for r in steps:
        if r.in_view:
            cur.append(r)
        elif cur:
            segs.append(cur)
            cur = []
    if cur:
        segs.append(cur)
    return segs


def record_demonstrations(num_trajectories: int, length: int, seed: int = 0,
                          policy: torch.Tensor | None = None,
                          save_to: str | os.PathLike | None = None,
                          observer: P.Observer | None = None
                          ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """Record demonstrations in the simulation: ``(noisy in-view segments, truth segments)``.

    The patroller follows ``policy`` ([S, A], default the expert's; sampled if stochastic)
    from the MDP's initial distribution.  Out-of-view steps are dropped and each trajectory
    is split into its in-view segments (module docstring); ``truth[i]`` is the ground truth
    of ``noisy[i]``.  Observed pairs are valid pairs with confidences in (0, 1].
    Deterministic under ``seed``.  With ``save_to`` (a directory), writes ``noisy.jsonl``
    and ``truth.jsonl`` there (:func:`rimeo_ppl.data.save_trajectories`).  ``observer``:
    another sensor (default :class:`.perception.Observer` ()).
    """
    records = demonstration_steps(num_trajectories, length, seed=seed, policy=policy,
                                  observer=observer)
    noisy, truth = [], []
    for steps in records:
        for seg in in_view_segments(steps):
            t, n = trajectories_from_steps(seg)
            truth.append(t)
            noisy.append(n)
    if save_to is not None:
        save_recording(save_to, noisy, truth)
    return noisy, truth


# ---------------------------------------------------------------------- breach
def detection_matrix(sight: int = SIGHT) -> np.ndarray:
    """``[S, C]`` bool: the patroller in state ``s`` sees open cell ``c`` (same cell, or
    within ``sight`` cells straight ahead with open cells in between)."""
    st = np.asarray(factored().states, dtype=np.int64)
    r, c, h = st[:, 0], st[:, 1], st[:, 2]
    delta = np.asarray(HEADING_DELTA)[h]
    D = np.zeros((len(st), len(OPEN_CELLS)), bool)
    clear = np.ones(len(st), bool)
    rows = np.arange(len(st))
    for d in range(sight + 1):
        rr, cc = r + d * delta[:, 0], c + d * delta[:, 1]
        inside = (rr >= 0) & (rr < NUM_ROWS) & (cc >= 0) & (cc < NUM_COLS)
        cell = np.where(inside, _CELL_ID[np.clip(rr, 0, NUM_ROWS - 1),
                                         np.clip(cc, 0, NUM_COLS - 1)], -1)
        clear &= cell >= 0
        D[rows[clear], cell[clear]] = True
    return D


def predict_patroller(policy: torch.Tensor, initial: torch.Tensor | np.ndarray,
                      horizon: int) -> np.ndarray:
    """``[horizon + 1, S]`` predicted state distributions ``b_t`` of the patroller under
    ``policy`` and the tabular dynamics, from ``b_0 = initial``."""
    m = factored().mdp
    pol = check_policy(policy, m).numpy()
    T = m.dense_transitions().to(torch.float64).numpy()
    Ppi = np.einsum("sa,sat->st", pol, T)
    b = np.zeros((horizon + 1, m.num_states))
    b[0] = np.asarray(initial, float)
    for t in range(horizon):
        b[t + 1] = b[t] @ Ppi
    return b


def _adjacency() -> np.ndarray:
    cells = np.asarray(OPEN_CELLS)
    d = np.abs(cells[:, None, :] - cells[None, :, :]).sum(-1)
    return d <= 1  # neighbours and staying


@dataclass(frozen=True)
class BreachPlan:
    """A timed path: ``cells[t]`` is the learner's cell at time ``t``; ``risk`` the summed
    predicted detection probability (an upper bound on P(seen))."""

    cells: tuple
    risk: float


def plan_breach(belief: np.ndarray, start: tuple[int, int] = START,
                goal: tuple[int, int] = GOAL, threshold: float = 0.2,
                sight: int = SIGHT) -> BreachPlan | None:
    """Earliest-arrival timed path with summed detection risk ``<= threshold``.

    ``belief`` is ``[H + 1, S]`` (:func:`predict_patroller`); time-expanded dynamic
    programme over ``(cell, t)``: ``cost[t + 1, y] = min_{x adj y or x = y} cost[t, x]
    + r_{t+1}(y)`` with ``r_t = b_t D``.  ``None`` if no such path within ``H`` steps.
    """
    risk = belief @ detection_matrix(sight).astype(float)  # [H + 1, C]
    adj = _adjacency()
    big = np.where(adj, 0.0, np.inf)
    s_id, g_id = _CELL_ID[start], _CELL_ID[goal]
    if s_id < 0 or g_id < 0:
        raise MDPValidationError("start/goal", "must be open cells", value=(start, goal))
    cost = np.full(len(OPEN_CELLS), np.inf)
    cost[s_id] = risk[0, s_id]
    parents = []
    for t in range(1, len(risk)):
        if cost[g_id] <= threshold:
            break
        cand = cost[:, None] + big          # [from, to]
        par = np.argmin(cand, axis=0)
        cost = cand[par, np.arange(len(cost))] + risk[t]
        parents.append(par)
    if not cost[g_id] <= threshold:
        return None
    path = [g_id]
    for par in reversed(parents):
        path.append(int(par[path[-1]]))
    path.reverse()
    return BreachPlan(tuple(OPEN_CELLS[i] for i in path), float(cost[g_id]))


@dataclass(frozen=True)
class BreachResult:
    """Outcome of :func:`evaluate_breach`: ``successes`` reached G unseen, ``detections``
    were seen, ``timeouts`` neither (no safe plan: waited at S); ``planned`` had a plan."""

    success_rate: float
    trials: int
    successes: int
    detections: int
    timeouts: int
    planned: int
    mean_steps: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _seen(D: np.ndarray, state: int, cell: tuple[int, int]) -> bool:
    return bool(D[state, _CELL_ID[cell]])


def evaluate_breach(patroller_policy: torch.Tensor, trials: int = 20, seed: int = 0,
                    horizon: int = 120, threshold: float = 0.2, sight: int = SIGHT,
                    start: tuple[int, int] = START, goal: tuple[int, int] = GOAL,
                    true_policy: torch.Tensor | None = None,
                    scene: PatrolScene | None = None, greedy: bool = False) -> BreachResult:
    """Success rate of the learner's breach S -> G planned against ``patroller_policy``
    (the *predicted* policy, e.g. the one learned by IRL) while the true patroller
    (``true_policy``, default the expert) acts in the simulation (module docstring).

    The prediction follows ``patroller_policy`` as given: a soft (learned) policy spreads
    the predicted patrol so widely that no timed path stays under ``threshold`` (success 0
    whatever was learned).  ``greedy=True`` predicts with its most probable action in each
    state (lowest index on ties), as the experiment runner does for ``evaluate="breach"``."""
    fm = factored()
    m = fm.mdp
    true_pol = check_policy(expert_policy() if true_policy is None else true_policy,
                             m).numpy()
    check_policy(patroller_policy, m)
    if greedy:
        patroller_policy = torch.nn.functional.one_hot(
            patroller_policy.argmax(-1), patroller_policy.shape[-1]).to(patroller_policy.dtype)
    if trials <= 0 or horizon <= 0:
        raise MDPValidationError("trials/horizon", "must be positive", value=(trials, horizon))
    D = detection_matrix(sight)
    s_id = _CELL_ID[start]
    candidates = np.flatnonzero(~D[:, s_id])
    own = scene is None
    scene = scene or PatrolScene(seed)
    successes = detections = timeouts = planned = 0
    steps_used = []
    try:
        for i in range(trials):
            rng = np.random.default_rng([int(seed), 11, i])
            s = int(candidates[rng.integers(len(candidates))])
            b0 = np.zeros(m.num_states)
            b0[s] = 1.0
            plan = plan_breach(predict_patroller(patroller_policy, b0, horizon), start, goal,
                               threshold, sight)
            planned += plan is not None
            path = plan.cells if plan is not None else (start,) * (horizon + 1)
            scene.set_patroller(s)
            scene.set_learner(start, math.pi)
            seen = _seen(D, scene.patroller_state(), scene.learner_cell())
            t = 0
            while not seen and t + 1 < len(path):
                a = _sample_action(true_pol, s, rng)
                ok = rng.random() < SUCCESS  # the trial's own stream (common random numbers)
                old_cell = scene.learner_cell()
                scene.execute(a, success=ok)
                nxt = path[t + 1]
                yaw = math.atan2(-(nxt[0] - old_cell[0]), nxt[1] - old_cell[1])
                scene.set_learner(nxt, yaw)
                s_new = scene.patroller_state()
                swap = (fm.states[s_new][:2] == old_cell
                        and fm.states[s][:2] == scene.learner_cell())
                s = s_new
                t += 1
                seen = swap or _seen(D, s, scene.learner_cell())
            steps_used.append(t)
            if seen:
                detections += 1
            elif scene.learner_cell() == tuple(goal):
                successes += 1
            else:
                timeouts += 1
        scene.set_learner(None)
    finally:
        if own:
            scene.close()
    return BreachResult(successes / trials, trials, successes, detections, timeouts, planned,
                        float(np.mean(steps_used)))
