"""Perimeter patrol (the paper's Section 6, second domain): the patroller's tabular MDP.

A patroller robot moves through a U-shaped hallway (the map of the authors' code, 17 rows
x 9 columns, 31 open cells); a learner robot must infer its preferences from noisy
observations to slip past it.  States ``(row, col, heading)`` (124), actions
``MoveForward``, ``TurnLeft``, ``TurnRight``, ``Stop`` (496 pairs).  Geometry is kept as
data for the simulator (:data:`GRID`, :data:`OPEN_CELLS`, :func:`cell_position`,
:func:`state_pose`); headings 0 east, 1 north, 2 west, 3 south.  The model and every
choice: ``domains/README.md``, "Perimeter patrol".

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
    "GRID",
    "HEADINGS",
    "HEADING_DELTA",
    "HOOKS",
    "IDENTITY_OBS_FEATURES",
    "NOISY_FEATURES",
    "NUM_COLS",
    "NUM_ROWS",
    "OBS_FEATURES",
    "OPEN_CELLS",
    "PAPER_OBS_FEATURES",
    "REWARD_FEATURES",
    "SUCCESS",
    "TRUE_THETA",
    "cell_position",
    "expert_policy",
    "factored",
    "labelled",
    "is_open",
    "mdp",
    "problem",
    "simulate",
    "state_pose",
    "true_reliability",
    "true_theta",
]

NUM_ROWS, NUM_COLS = 17, 9
#: The patroller's map (authors' code ``boyd2PatrollerMap``): ``GRID[row][col] == 1`` open.
GRID = tuple(
    tuple(1 if (r in (0, NUM_ROWS - 1) and c >= 1) or c == 1 else 0 for c in range(NUM_COLS))
    for r in range(NUM_ROWS)
)
#: Open cells, row-major: the cell index used by :func:`cell_position`.
OPEN_CELLS = tuple((r, c) for r in range(NUM_ROWS) for c in range(NUM_COLS) if GRID[r][c])

HEADINGS = ("east", "north", "west", "south")
#: ``(d_row, d_col)`` of one MoveForward step for each heading.
HEADING_DELTA = ((0, 1), (-1, 0), (0, -1), (1, 0))
ACTIONS = ("MoveForward", "TurnLeft", "TurnRight", "Stop")

SUCCESS = 0.95
DISCOUNT = 0.99

#: Reward features phi (K = 6), in the order of the authors' code and true weights.
REWARD_FEATURES = (
    "Moved",                  # MoveForward into an open cell
    "TurnInLongHallway",      # a turn with 1 <= row <= 15
    "TurnAtCorner",           # a turn with (row <= 1 or row >= 15) and col <= 2
    "TurnInCols2to3",         # a turn with 2 <= col <= 3
    "TurnInCols4to5",         # a turn with 4 <= col <= 5
    "TurnInCols6to8",         # a turn with 6 <= col <= 8
)
TRUE_THETA = (1.0, 0.0, 0.0, 0.0, 0.75, 0.0)

#: The paper's 4 observation features (the code's TurnLeft replaced by TurnRight, as the
#: paper says; the code's "column 0" test, never true on this map, as the hallway column).
PAPER_OBS_FEATURES = ("MoveForward", "TurnRight", "InHallwayColumn", "InTopRow")
#: Exact identification features (perceived perfectly): with them psi separates every
#: valid pair (README: "Observation features").  Binary codes of heading, row and column.
IDENTITY_OBS_FEATURES = (("Turning", "HeadingBit0", "HeadingBit1")
                         + tuple(f"RowBit{i}" for i in range(5))
                         + tuple(f"ColBit{i}" for i in range(4)))
OBS_FEATURES = PAPER_OBS_FEATURES + IDENTITY_OBS_FEATURES
#: The features the paper's Fig. 4 puts noise on.
NOISY_FEATURES = ("MoveForward", "TurnRight")


# ---------------------------------------------------------------------- geometry
def is_open(row: int, col: int) -> bool:
    """Whether ``(row, col)`` is an open (traversable) cell of the map."""
    return 0 <= row < NUM_ROWS and 0 <= col < NUM_COLS and GRID[row][col] == 1


def cell_position(cell: int) -> tuple[int, int]:
    """``(row, col)`` of open cell number ``cell`` (an index into :data:`OPEN_CELLS`)."""
    return OPEN_CELLS[cell]


def state_pose(state: int) -> tuple[int, int, int]:
    """``(row, col, heading)`` of MDP state index ``state``."""
    return tuple(factored().states[state])


def _ahead(s: dict) -> tuple[int, int]:
    dr, dc = HEADING_DELTA[s["heading"]]
    return s["row"] + dr, s["col"] + dc


# ---------------------------------------------------------------------- the model
def _outcome(s: dict, a: str) -> dict:
    """The intended next state of ``a`` in ``s``."""
    if a == "MoveForward":
        r, c = _ahead(s)
        return {**s, "row": r, "col": c} if is_open(r, c) else dict(s)
    if a == "TurnLeft":
        return {**s, "heading": (s["heading"] + 1) % 4}
    if a == "TurnRight":
        return {**s, "heading": (s["heading"] - 1) % 4}
    if a == "Stop":
        return dict(s)
    raise MDPValidationError("action", "unknown action", value=a)


def _dynamics(s: dict, a: str) -> list[tuple[float, dict]]:
    return [(SUCCESS, _outcome(s, a)), (1.0 - SUCCESS, dict(s))]


def _reward_features(s: dict, a: str) -> list[float]:
    r, c = s["row"], s["col"]
    moved = a == "MoveForward" and is_open(*_ahead(s))
    turn = a in ("TurnLeft", "TurnRight")
    return [float(x) for x in (
        moved,
        turn and 1 <= r <= 15,
        turn and (r <= 1 or r >= 15) and c <= 2,
        turn and 2 <= c <= 3,
        turn and 4 <= c <= 5,
        turn and 6 <= c <= 8,
    )]


def _obs_features(s: dict, a: str) -> list[float]:
    r, c, h = s["row"], s["col"], s["heading"]
    return [float(x) for x in (
        a == "MoveForward",
        a == "TurnRight",
        c == 1,
        r == 0,
        a in ("TurnLeft", "TurnRight"),
        h & 1, (h >> 1) & 1,
        *((r >> i) & 1 for i in range(5)),
        *((c >> i) & 1 for i in range(4)),
    )]


@functools.lru_cache(maxsize=1)
def factored() -> FactoredMDP:
    """The patrol MDP with its state bookkeeping (cached)."""
    fm = factored_mdp(
        {"row": range(NUM_ROWS), "col": range(NUM_COLS), "heading": range(4)},
        ACTIONS, _dynamics, _reward_features,
        discount=DISCOUNT, horizon=None, obs_features=_obs_features,
        valid=lambda s: is_open(s["row"], s["col"]), initial="uniform",
        reward_feature_names=REWARD_FEATURES, obs_feature_names=OBS_FEATURES)
    check_identifiable(fm.mdp)
    return fm


def mdp() -> TabularMDP:
    """The patrol :class:`~rimeo_ppl.mdp.TabularMDP` (cached; do not modify)."""
    return factored().mdp


#: The domain's hooks on its problem (resolved when first used: no pybullet at import).
RECORDED_HOOKS = ("recorded_sessions", "recorded_reliability", "recorded_labelled")
HOOKS = {"evaluate:breach": f"{__package__}.sim:evaluate_breach",
          "figures": f"{__package__}.plots:figures",
          **{h: f"{__package__}.recorded:{h}" for h in RECORDED_HOOKS}}


@functools.lru_cache(maxsize=1)
def problem() -> TabularProblem:
    """The patrol :class:`~rimeo_ppl.problem.TabularProblem` (cached): :func:`mdp`, the
    authors' true reward, flip rate 0.3 on :data:`NOISY_FEATURES` (the paper's Fig. 4)
    and :data:`HOOKS` (the breach evaluation, the patrol figure, the recorded PyBullet data)."""
    return TabularProblem("perimeter_patrol", mdp(), theta=torch.tensor(TRUE_THETA, dtype=DTYPE),
                          noisy_features=NOISY_FEATURES, noise=0.3, hooks=HOOKS)


def true_theta() -> torch.Tensor:
    """The patroller's true reward weights ``[K = 6]`` (the authors' code)."""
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
