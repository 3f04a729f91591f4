"""The learner's perception of the patroller: a fixed range sensor with a field of view.

Design notes: ``domains/README.md``, "Perimeter patrol: the learner's sensor".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.special import log_ndtr, logsumexp

from rimeo_ppl.errors import MDPValidationError
from rimeo_ppl.mdp import TabularMDP

from .._pybullet import p

__all__ = [
    "CELL",
    "HALLWAY_OBSERVER",
    "PerceivedPair",
    "PoseReading",
    "Observer",
    "PatrolPerceiver",
    "WALL_HEIGHT",
    "cell_center",
    "pair_posterior",
    "sense",
    "state_log_posterior",
]

CELL = 1.0
WALL_HEIGHT = 0.6
#: Body-frame points (x forward, y left, z up) on the patroller's chassis that the sensor
#: casts rays to (the scaled Husky is 0.5 x 0.34 x 0.2 m).
SAMPLE_POINTS = ((0.0, 0.0, 0.1), (0.2, 0.12, 0.1), (0.2, -0.12, 0.1),
                 (-0.2, 0.12, 0.1), (-0.2, -0.12, 0.1))


def cell_center(row, col) -> np.ndarray:
    """World ``(x, y)`` of the centre of cell ``(row, col)`` (arrays broadcast)."""
    return np.stack([np.asarray(col, float) * CELL, -np.asarray(row, float) * CELL], -1)


@dataclass(frozen=True)
class Observer:
    """The learner's fixed sensor: pose, field of view, range and noise model."""

    x: float = 8.35
    y: float = 0.0
    height: float = 0.15
    yaw: float = math.pi          # looking west, along the top row
    fov: float = math.radians(90.0)
    max_range: float = 8.0
    pos_sigma0: float = 0.08      # m
    pos_sigma_per_m: float = 0.05
    heading_sigma0: float = math.radians(15.0)
    heading_sigma_per_m: float = math.radians(2.0)

    def in_cone(self, pts: np.ndarray) -> np.ndarray:
        """``[N]`` whether world points ``[N, 2|3]`` are inside the cone and range."""
        d = np.asarray(pts, float)[:, :2] - np.array([self.x, self.y])
        dist = np.linalg.norm(d, axis=-1)
        bearing = np.arctan2(d[:, 1], d[:, 0]) - self.yaw
        bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
        return (dist <= self.max_range) & (dist > 1e-6) & (np.abs(bearing) <= self.fov / 2)


#: A second vantage point: the south end of the long hallway (cell ``(16, 1)``) looking
#: north; it sees column 1 from row 16 up to row 9 (8 m) and none of the rows' wings.
HALLWAY_OBSERVER = Observer(x=1.0, y=-16.35, yaw=math.pi / 2)


@dataclass(frozen=True)
class PoseReading:
    """One sensor reading of the patroller (estimates are ``None`` when out of view)."""

    visible: bool
    fraction: float               # share of SAMPLE_POINTS seen
    distance: float               # true range from the sensor to the patroller's centre
    xy: tuple | None              # estimated centre (m)
    yaw: float | None             # estimated yaw (rad)
    sigma_pos: float
    sigma_yaw: float


def sense(client: int, observer: Observer, body: int, rng: np.random.Generator
          ) -> PoseReading:
    """Cast rays from the sensor to the patroller ``body`` and read its noisy pose."""
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=client)
    yaw = p.getEulerFromQuaternion(orn)[2]
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.array([[pos[0] + c * bx - s * by, pos[1] + s * bx + c * by, bz]
                    for bx, by, bz in SAMPLE_POINTS])
    noise = rng.standard_normal(3)  # always drawn: the stream is independent of visibility
    cone = observer.in_cone(pts)
    seen = np.zeros(len(pts), bool)
    if cone.any():
        src = [observer.x, observer.y, observer.height]
        hits = p.rayTestBatch([src] * int(cone.sum()), pts[cone].tolist(),
                              physicsClientId=client)
        seen[np.flatnonzero(cone)] = [h[0] == body for h in hits]
    frac = float(seen.mean())
    dist = float(math.hypot(pos[0] - observer.x, pos[1] - observer.y))
    sp = (observer.pos_sigma0 + observer.pos_sigma_per_m * dist) / math.sqrt(max(frac, 1e-3))
    sy = observer.heading_sigma0 + observer.heading_sigma_per_m * dist
    if not seen.any():
        return PoseReading(False, 0.0, dist, None, None, sp, sy)
    xy = (pos[0] + sp * noise[0], pos[1] + sp * noise[1])
    return PoseReading(True, frac, dist, xy, float(yaw + sy * noise[2]), sp, sy)


def _log_interval(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``log(Phi(hi) - Phi(lo))`` stably (``lo < hi``), elementwise; ``-inf`` only if 0."""
    flip = lo > 0  # use the symmetric lower tail where both bounds are positive
    a = np.where(flip, -hi, lo)
    b = np.where(flip, -lo, hi)
    la, lb = log_ndtr(a), log_ndtr(b)
    with np.errstate(divide="ignore"):
        return lb + np.log1p(-np.exp(la - lb))


def state_log_posterior(reading: PoseReading, rows: np.ndarray, cols: np.ndarray,
                        headings: np.ndarray) -> np.ndarray:
    """``[S]`` log posterior over the MDP states ``(rows, cols, headings)`` of a reading.

    Cell: the estimate's Gaussian mass on each cell's square, renormalized over the open
    cells (the states' cells); heading: the wrapped-normal mass of each 90-degree sector.
    """
    if not reading.visible:
        raise MDPValidationError("reading", "no pose estimate: the patroller was out of view")
    ctr = cell_center(rows, cols)
    est = np.asarray(reading.xy)
    half = CELL / 2
    lo = (ctr - half - est) / reading.sigma_pos
    hi = (ctr + half - est) / reading.sigma_pos
    log_cell = _log_interval(lo, hi).sum(-1)
    # Heading sectors centred on h * pi / 2, wrapped normal (three wraps suffice).
    centre = headings * (math.pi / 2)
    wraps = np.array([-2 * math.pi, 0.0, 2 * math.pi])
    d = reading.yaw - centre[:, None] + wraps[None, :]
    lo_h = (d - math.pi / 4) / reading.sigma_yaw
    hi_h = (d + math.pi / 4) / reading.sigma_yaw
    log_head = logsumexp(_log_interval(-hi_h, -lo_h), axis=-1)
    out = log_cell + log_head
    if not np.isfinite(out).any():  # numerically nowhere: fall back to the nearest state
        dist = np.linalg.norm(ctr - est, axis=-1)
        out = np.where(dist == dist.min(), 0.0, -np.inf)
    return out - logsumexp(out)


def pair_posterior(log_q: np.ndarray, log_q_next: np.ndarray, transitions: np.ndarray,
                   allowed: np.ndarray) -> np.ndarray:
    """``[S, A]`` posterior ``P(s, a | z_t, z_t+1)`` over the valid pairs (0 elsewhere).

    ``transitions`` is the dense ``[S, A, S]`` model, ``allowed`` the ``[S, A]`` valid-pair
    mask; the action prior is uniform over the allowed actions.
    """
    m = log_q_next.max()
    lik = transitions @ np.exp(log_q_next - m)  # [S, A], scaled by exp(-m)
    with np.errstate(divide="ignore"):
        logp = log_q[:, None] + np.log(lik)
    logp = np.where(allowed, logp, -np.inf)
    if not np.isfinite(logp).any():
        # The two readings are incompatible with every transition: use the first alone.
        logp = np.where(allowed, log_q[:, None], -np.inf)
    return np.exp(logp - logsumexp(logp))


@dataclass(frozen=True)
class PerceivedPair:
    """The learner's perception of one step: a valid pair and its confidence."""

    state: int
    action: int
    confidence: float


class PatrolPerceiver:
    """Turns two consecutive :class:`PoseReading` s into a :class:`PerceivedPair`."""

    def __init__(self, mdp: TabularMDP, states):
        st = np.asarray(states, dtype=np.int64)
        self.rows, self.cols, self.headings = st[:, 0], st[:, 1], st[:, 2]
        self.transitions = mdp.dense_transitions().to(torch.float64).numpy()
        self.allowed = mdp.allowed.numpy()

    def log_posterior(self, reading: PoseReading) -> np.ndarray:
        return state_log_posterior(reading, self.rows, self.cols, self.headings)

    def observe(self, reading: PoseReading, reading_next: PoseReading) -> PerceivedPair | None:
        """The most probable valid pair, or ``None`` unless both readings are in view."""
        if not (reading.visible and reading_next.visible):
            return None
        post = pair_posterior(self.log_posterior(reading), self.log_posterior(reading_next),
                              self.transitions, self.allowed)
        flat = int(np.argmax(post))
        s, a = divmod(flat, post.shape[1])
        conf = float(min(max(post[s, a], 1e-12), 1.0))
        return PerceivedPair(s, a, conf)
