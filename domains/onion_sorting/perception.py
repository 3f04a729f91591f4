"""Camera perception for the PyBullet onion-sorting scene: images -> observed (s, a) + score.

Design notes: ``domains/README.md``, "Onion sorting: camera perception".
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rimeo_ppl.errors import RimeoError, SimulationError
from rimeo_ppl.mdp import TabularMDP

from .._pybullet import p
from .geometry import (  # noqa: F401  (re-exported: the regions are part of the perception)
    BELT_TOP,
    BELT_X,
    BELT_Y,
    BIN_DROP,
    BIN_INNER,
    BIN_WALL,
    EE_REGIONS,
    EYE,
    HAND_LINKS,
    HOME,
    ONION_RADIUS,
    ONION_REGIONS,
    PICK_Y,
    PICK_ZONE,
    PLACE_Y,
    PLACED_FROM_Y,
    Box,
)
from .mdp import ACTIONS, EE_LOCATIONS, ONION_LOCATIONS, PREDICTIONS

__all__ = [
    "ACTION_PROTOTYPES",
    "BlemishClassifier",
    "Box",
    "Camera",
    "EE_REGIONS",
    "Frame",
    "FrameEstimate",
    "ONION_REGIONS",
    "PerceivedStep",
    "Perceiver",
    "StateEstimate",
    "ClassifierAssetError",
    "blemish_classifier",
    "blemish_features",
    "choose_pair",
    "choose_state",
    "load_blemish_classifier",
]

#: Bump when the scene's appearance or the features change; then regenerate the packaged
#: classifier (``python -m rimeo_ppl.domains.onion_sorting.training``).
PERCEPTION_VERSION = 3
#: The fitted blemish classifier, shipped as package data (written by :mod:`.training`).
CLASSIFIER_ASSET = Path(__file__).resolve().parent / "assets" / "blemish_classifier.json"

#: Action prototypes: (onion region after, hand region at the key frame, new onion).
#: ``None`` for the hand means "where it was before" (ClaimNewOnion does not move it).
ACTION_PROTOTYPES: dict[str, tuple[str, str | None, bool]] = {
    "ClaimNewOnion": ("conveyor", None, True),
    "Pick": ("home", "conveyor", False),
    "Inspect": ("eye", "eye", False),
    "PlaceInBin": ("bin", "bin", False),
    "PlaceOnConveyor": ("placed", "conveyor", False),
}


# ---------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Frame:
    """One rendered camera frame.

    ``rgb`` ``[H, W, 3]`` float in [0, 1]; ``depth`` ``[H, W]`` metric depth along the
    camera axis (metres); ``body`` / ``link`` ``[H, W]`` segmentation (body unique id,
    link index; -1 for the background and base links).
    """

    rgb: np.ndarray
    depth: np.ndarray
    body: np.ndarray
    link: np.ndarray


@dataclass(frozen=True)
class Camera:
    """A fixed pinhole camera rendered with PyBullet's TinyRenderer.

    The default looks at the work cell from in front of the conveyor and above it, like
    an observer facing the sorter; the eye (inspection) region lies closest to it.
    """

    position: tuple[float, float, float] = (1.10, 0.03, 0.78)
    target: tuple[float, float, float] = (0.42, 0.03, 0.17)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov: float = 48.0  # vertical field of view, degrees
    width: int = 160
    height: int = 120
    near: float = 0.1
    far: float = 3.0

    @property
    def view(self) -> list[float]:
        return p.computeViewMatrix(self.position, self.target, self.up)

    @property
    def projection(self) -> list[float]:
        return p.computeProjectionMatrixFOV(self.fov, self.width / self.height, self.near,
                                            self.far)

    def render(self, client: int) -> Frame:
        """Render RGB, depth and segmentation with the TinyRenderer (headless)."""
        w, h = self.width, self.height
        _, _, rgba, zbuf, seg = p.getCameraImage(
            w, h, self.view, self.projection, renderer=p.ER_TINY_RENDERER,
            flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            lightDirection=[0.6, 0.3, 1.0], shadow=0, physicsClientId=client)
        rgba = np.reshape(np.asarray(rgba, dtype=np.uint8), (h, w, 4))
        zbuf = np.reshape(np.asarray(zbuf, dtype=np.float64), (h, w))
        seg = np.reshape(np.asarray(seg, dtype=np.int64), (h, w))
        depth = self.far * self.near / (self.far - (self.far - self.near) * zbuf)
        body = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
        link = np.where(seg >= 0, (seg >> 24) - 1, -1)
        return Frame(rgba[..., :3].astype(np.float64) / 255.0, depth, body, link)

    # ------------------------------------------------------------ inverse projection
    def _basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = np.asarray(self.target, float) - np.asarray(self.position, float)
        f /= np.linalg.norm(f)
        r = np.cross(f, np.asarray(self.up, float))
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        return f, r, u

    def ray(self, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Viewing-ray directions ``[..., 3]`` through (fractional) pixel coordinates,
        scaled so that their component along the camera axis is 1."""
        f, r, u = self._basis()
        t = math.tan(math.radians(self.fov) / 2)
        x_ndc = (2 * (np.asarray(col, float) + 0.5) / self.width - 1) * t * (
            self.width / self.height)
        y_ndc = (1 - 2 * (np.asarray(row, float) + 0.5) / self.height) * t
        return f + x_ndc[..., None] * r + y_ndc[..., None] * u

    def unproject(self, col, row, depth) -> np.ndarray:
        """World point at metric ``depth`` (along the camera axis) behind pixel (col, row)."""
        return np.asarray(self.position, float) + self.ray(col, row) * np.asarray(
            depth, float)[..., None]

    def project(self, x) -> tuple[float, float, float]:
        """(col, row, depth) of a world point (for tests and calibration)."""
        f, r, u = self._basis()
        d = np.asarray(x, float) - np.asarray(self.position, float)
        z = float(d @ f)
        t = math.tan(math.radians(self.fov) / 2)
        x_ndc = float(d @ r) / z / t / (self.width / self.height)
        y_ndc = float(d @ u) / z / t
        col = (x_ndc + 1) * self.width / 2 - 0.5
        row = (1 - y_ndc) * self.height / 2 - 0.5
        return col, row, z


# ---------------------------------------------------------------------- blemish
def _erode(mask: np.ndarray) -> np.ndarray:
    m = mask.copy()
    m[1:, :] &= mask[:-1, :]
    m[:-1, :] &= mask[1:, :]
    m[:, 1:] &= mask[:, :-1]
    m[:, :-1] &= mask[:, 1:]
    return m


#: Feature names of :func:`blemish_features`.
BLEMISH_FEATURES = ("dark_fraction_0.55", "dark_fraction_0.7", "luminance_spread")
MIN_BLEMISH_PIXELS = 6


def blemish_features(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """Colour statistics of the visible onion pixels, or ``None`` if too few are visible.

    Luminance ``Y`` of the pixels of the eroded mask, relative to their median ``m``:
    fractions of pixels with ``Y < 0.55 m`` and ``Y < 0.7 m`` (dark patches), and the
    spread ``(q90 - q10) / m``.
    """
    inner = _erode(mask)
    if inner.sum() < MIN_BLEMISH_PIXELS:
        return None
    c = rgb[inner]
    y = c @ np.array([0.299, 0.587, 0.114])
    m = max(float(np.median(y)), 1e-3)
    q10, q90 = np.quantile(y, [0.1, 0.9])
    return np.array([np.mean(y < 0.55 * m), np.mean(y < 0.7 * m), (q90 - q10) / m])


@dataclass(frozen=True)
class BlemishClassifier:
    """Logistic regression ``P(blemished | features)`` on standardized features."""

    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    info: Mapping = field(default_factory=dict)

    def prob(self, features: np.ndarray) -> np.ndarray:
        """``P(blemished)`` for features ``[..., F]``."""
        z = (np.asarray(features, float) - np.asarray(self.mean)) / np.asarray(self.scale)
        logit = z @ np.asarray(self.weights) + self.bias
        return 1.0 / (1.0 + np.exp(-logit))

    def to_dict(self) -> dict:
        return {"version": PERCEPTION_VERSION, "features": list(BLEMISH_FEATURES),
                "mean": list(self.mean), "scale": list(self.scale),
                "weights": list(self.weights), "bias": self.bias, "info": dict(self.info)}

    @classmethod
    def from_dict(cls, d: Mapping) -> BlemishClassifier:
        return cls(tuple(d["mean"]), tuple(d["scale"]), tuple(d["weights"]),
                   float(d["bias"]), dict(d.get("info", {})))


class ClassifierAssetError(RimeoError, ValueError):
    """The blemish classifier file is missing, unreadable or for another perception version."""


def load_blemish_classifier(path: str | os.PathLike) -> BlemishClassifier:
    """Read a classifier written by :func:`.training.write_blemish_classifier`; raise
    :class:`ClassifierAssetError` if it is missing, corrupt or for another
    ``PERCEPTION_VERSION``."""
    path = Path(path)
    refit = "regenerate it with `python -m rimeo_ppl.domains.onion_sorting.training`"
    try:
        d = json.loads(path.read_text())
        clf = BlemishClassifier.from_dict(d)
    except FileNotFoundError:
        raise ClassifierAssetError(f"blemish classifier {path} is missing; {refit}") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ClassifierAssetError(f"blemish classifier {path} is unreadable ({exc}); "
                                   f"{refit}") from None
    if d.get("version") != PERCEPTION_VERSION:
        raise ClassifierAssetError(
            f"blemish classifier {path} is for perception version {d.get('version')!r}, the "
            f"code is version {PERCEPTION_VERSION}; {refit}")
    return clf


_CLASSIFIER: BlemishClassifier | None = None


def blemish_classifier() -> BlemishClassifier:
    """The packaged blemish classifier (``assets/blemish_classifier.json``, loaded once per
    process; never refitted at run time: :mod:`.training` fits and writes it)."""
    global _CLASSIFIER
    if _CLASSIFIER is None:
        _CLASSIFIER = load_blemish_classifier(CLASSIFIER_ASSET)
    return _CLASSIFIER


# ---------------------------------------------------------------------- estimates
def region_posterior(x: np.ndarray | None, regions: Mapping[str, Box], tau: float
                     ) -> np.ndarray:
    """Soft nearest-region posterior over ``regions`` (uniform when ``x`` is None)."""
    n = len(regions)
    if x is None:
        return np.full(n, 1.0 / n)
    d = np.array([b.distance(x) for b in regions.values()])
    logit = -(d ** 2) / (2 * tau ** 2)
    q = np.exp(logit - logit.max())
    return q / q.sum()


@dataclass(frozen=True)
class FrameEstimate:
    """Per-frame estimates: 3-D points (None if not visible), location posteriors over
    ``ONION_LOCATIONS`` / ``EE_LOCATIONS`` and the onion's blemish features."""

    onion_xyz: np.ndarray | None
    ee_xyz: np.ndarray | None
    q_onion: np.ndarray
    q_ee: np.ndarray
    features: np.ndarray | None


@dataclass(frozen=True)
class StateEstimate:
    """Factor posteriors of a state (over ``ONION_LOCATIONS``, ``PREDICTIONS``,
    ``EE_LOCATIONS``), the chosen valid state and its score."""

    q_onion: np.ndarray
    q_prediction: np.ndarray
    q_ee: np.ndarray
    state: int
    confidence: float


@dataclass(frozen=True)
class PerceivedStep:
    """One perceived step: the state before the action, the action posterior (over
    ``ACTIONS``), the observed valid pair and its score ``c``."""

    before: StateEstimate
    q_action: np.ndarray
    state: int
    action: int
    confidence: float


def _state_factor_table(states: Sequence[tuple]) -> np.ndarray:
    """``[S, 3]`` factor indices (onion, prediction, ee) of the MDP's states."""
    return np.array([[ONION_LOCATIONS.index(o), PREDICTIONS.index(pr), EE_LOCATIONS.index(e)]
                     for o, pr, e in states], dtype=np.int64)


def choose_state(states: Sequence[tuple], q_onion, q_pred, q_ee) -> tuple[int, float]:
    """Most probable valid state under the product of factor posteriors, and its share."""
    f = _state_factor_table(states)
    j = np.asarray(q_onion)[f[:, 0]] * np.asarray(q_pred)[f[:, 1]] * np.asarray(q_ee)[f[:, 2]]
    s = int(np.argmax(j))
    return s, float(j[s] / j.sum())


def choose_pair(mdp: TabularMDP, states: Sequence[tuple], q_onion, q_pred, q_ee, q_action
                ) -> tuple[int, int, float]:
    """Most probable *valid* pair under ``q_onion q_pred q_ee q_action`` and its score.

    The score is the pair's share of the joint mass over the MDP's valid pairs, in (0, 1].
    """
    f = _state_factor_table(states)
    js = np.asarray(q_onion)[f[:, 0]] * np.asarray(q_pred)[f[:, 1]] * np.asarray(q_ee)[f[:, 2]]
    vp = mdp.valid_pairs.numpy()
    j = js[vp[:, 0]] * np.asarray(q_action)[vp[:, 1]]
    k = int(np.argmax(j))
    total = float(j.sum())
    c = float(j[k] / total) if total > 0 else 1.0 / len(j)
    return int(vp[k, 0]), int(vp[k, 1]), min(max(c, 1e-12), 1.0)


class Perceiver:
    """The learner's camera perception, with its small memory of the attended onion.

    Args:
        camera: the :class:`Camera`.
        mdp, states: the tabular MDP and its state tuples (``factored().states``).
        classifier: the :class:`BlemishClassifier` (default: :func:`blemish_classifier`).
        rng: a ``numpy.random.Generator`` for the sensor noise (deterministic under a seed).
        onion_ids: the PyBullet body ids of all onions (to re-target on a new onion).
        robot_id: the Panda's body id.
        ee_offset: calibrated offset from the hand's visible point to the grasp point.
        pixel_noise, depth_noise, rgb_noise: sensor noise (pixels, metres, [0, 1] units).
        tau: softness of the region rule (metres).
        kappa_floor: floor of the "seen at the eye" evidence: the expert may know an
            onion's quality without an inspection the learner saw (a known-good onion on
            the conveyor looks like an unclassified one); 0.2 balances calibration.
        eps: cue-mismatch floor of the action rule.
        min_pixels: fewer visible pixels count as "not visible".
    """

    def __init__(self, camera: Camera, mdp: TabularMDP, states: Sequence[tuple],
                 onion_ids: Sequence[int], robot_id: int, rng: np.random.Generator,
                 classifier: BlemishClassifier | None = None,
                 ee_offset: Sequence[float] = (0.0, 0.0, 0.0), pixel_noise: float = 0.7,
                 depth_noise: float = 0.05, rgb_noise: float = 0.02, tau: float = 0.025,
                 kappa_floor: float = 0.2, eps: float = 0.05, min_pixels: int = 4):
        self.camera, self.mdp, self.states = camera, mdp, list(states)
        self.onion_ids = tuple(int(i) for i in onion_ids)
        self.robot_id = int(robot_id)
        self.rng = rng
        self.classifier = classifier if classifier is not None else blemish_classifier()
        self.ee_offset = np.asarray(ee_offset, float)
        self.pixel_noise, self.depth_noise, self.rgb_noise = pixel_noise, depth_noise, rgb_noise
        self.tau, self.kappa_floor, self.eps, self.min_pixels = tau, kappa_floor, eps, min_pixels
        self.tracked: int | None = None
        self._reset_memory()
        self._current: FrameEstimate | None = None

    # ------------------------------------------------------------ memory
    def _reset_memory(self) -> None:
        self._kappa = 0.0
        self._sorted = 0.0
        self._pooled: np.ndarray | None = None

    def start(self, frame: Frame, tracked_onion: int) -> StateEstimate:
        """Begin watching: the tracker is initialized on the attended onion's body id."""
        self.tracked = int(tracked_onion)
        self._reset_memory()
        self._current = self._observe(frame)
        return self.state_estimate()

    @property
    def pooled_features(self) -> np.ndarray | None:
        """Blemish features pooled over the views of the attended onion (``None``: unseen)."""
        return self._pooled

    def prime(self, frames: Sequence[Frame]) -> None:
        """Feed earlier frames of the attended onion (history before a recording starts)."""
        for fr in frames:
            self._current = self._observe(fr)

    # ------------------------------------------------------------ one frame
    def _point(self, mask: np.ndarray, frame: Frame) -> np.ndarray | None:
        n = int(mask.sum())
        if n < self.min_pixels:
            return None
        rows, cols = np.nonzero(mask)
        col = cols.mean() + self.rng.normal(0.0, self.pixel_noise)
        row = rows.mean() + self.rng.normal(0.0, self.pixel_noise)
        z = float(np.median(frame.depth[mask])) + self.rng.normal(0.0, self.depth_noise)
        return self.camera.unproject(np.asarray(col), np.asarray(row), np.asarray(z))

    def frame_estimate(self, frame: Frame) -> FrameEstimate:
        """Estimates from one frame for the tracked onion and the hand (adds sensor noise)."""
        if self.tracked is None:
            raise SimulationError("Perceiver.start() must be called first")
        onion_mask = frame.body == self.tracked
        hand_mask = (frame.body == self.robot_id) & np.isin(frame.link, HAND_LINKS)
        xo = self._point(onion_mask, frame)
        if xo is not None:  # visible surface -> centre: one radius further along the ray
            ray = xo - np.asarray(self.camera.position)
            xo = xo + ONION_RADIUS * ray / np.linalg.norm(ray)
        xe = self._point(hand_mask, frame)
        if xe is not None:
            xe = xe + self.ee_offset
        rgb = frame.rgb + self.rng.normal(0.0, self.rgb_noise, frame.rgb.shape)
        feats = blemish_features(rgb, onion_mask)
        return FrameEstimate(xo, xe, region_posterior(xo, ONION_REGIONS, self.tau),
                             region_posterior(xe, EE_REGIONS, self.tau), feats)

    def _centroid_point(self, frame: Frame, oid: int) -> np.ndarray | None:
        """Noise-free 3-D point of an onion's visible pixels (identity tracking only)."""
        mask = frame.body == oid
        if mask.sum() < self.min_pixels:
            return None
        rows, cols = np.nonzero(mask)
        z = float(np.median(frame.depth[mask]))
        return self.camera.unproject(np.asarray(cols.mean()), np.asarray(rows.mean()),
                                     np.asarray(z))

    def _retarget(self, frame: Frame) -> bool:
        """Switch to another onion that sits in the pick zone (a newly claimed onion).

        Identity comes from the segmentation mask (body ids); the tracker keeps its onion
        while that onion is itself still in the pick zone.
        """
        mine = self._centroid_point(frame, self.tracked)
        if mine is not None and PICK_ZONE.distance(mine) < 0.02:
            return False
        best, best_d = None, np.inf
        for oid in self.onion_ids:
            if oid == self.tracked:
                continue
            x = self._centroid_point(frame, oid)
            if x is None:
                continue
            d = float(PICK_ZONE.distance(x))
            if d < best_d:
                best, best_d = oid, d
        if best is None or best_d >= 0.02:
            return False
        self.tracked = int(best)
        self._reset_memory()
        return True

    def _observe(self, frame: Frame) -> FrameEstimate:
        est = self.frame_estimate(frame)
        self._kappa = max(self._kappa, float(est.q_onion[ONION_LOCATIONS.index("eye")]))
        if est.features is not None:
            self._pooled = est.features if self._pooled is None else np.maximum(
                self._pooled, est.features)
        return est

    # ------------------------------------------------------------ state and step
    def prediction_posterior(self) -> np.ndarray:
        """``q(prediction)`` over ``PREDICTIONS`` from the memory (see module docstring)."""
        b = 0.2 if self._pooled is None else float(self.classifier.prob(self._pooled))
        v = max(0.0, 2.0 * b - 1.0)  # evidence of a plainly visible blemish
        kappa = max(self.kappa_floor, self._kappa)
        q = np.array([kappa * b + (1 - kappa) * v, kappa * (1 - b), (1 - kappa) * (1 - v)])
        q = (1 - self._sorted) * q + self._sorted * np.array([0.0, 0.0, 1.0])
        return q / q.sum()

    def state_estimate(self) -> StateEstimate:
        """The state seen in the latest frame (with the memory of the attended onion)."""
        cur = self._current
        q_pred = self.prediction_posterior()
        s, c = choose_state(self.states, cur.q_onion, q_pred, cur.q_ee)
        return StateEstimate(cur.q_onion, q_pred, cur.q_ee, s, c)

    def observe_step(self, key_frames: Sequence[Frame], after: Frame) -> PerceivedStep:
        """Perceive the action between the current frame and ``after`` (the next state's
        frame), given the primitive's key frames; advance to ``after``."""
        before_state = self.state_estimate()
        before = self._current
        key_ests = [self._observe(f) for f in key_frames]
        new_onion = self._retarget(after)
        after_est = self._observe(after)
        q_key = key_ests[0].q_ee if key_ests else after_est.q_ee
        q_act = np.empty(len(ACTIONS))
        eps = self.eps
        for i, a in enumerate(ACTIONS):
            onion_after, hand, new = ACTION_PROTOTYPES[a]
            m_onion = after_est.q_onion[ONION_LOCATIONS.index(onion_after)]
            if hand is None:
                m_hand = float(q_key @ before.q_ee)
            else:
                m_hand = q_key[EE_LOCATIONS.index(hand)]
            m_new = 1.0 if new_onion == new else 0.0
            q_act[i] = np.prod([eps + (1 - eps) * m for m in (m_onion, m_hand, m_new)])
        q_act /= q_act.sum()
        if not new_onion:  # a placed onion's prediction is forgotten (MDP: reset to unknown)
            placed = q_act[ACTIONS.index("PlaceInBin")] + q_act[ACTIONS.index("PlaceOnConveyor")]
            self._sorted = max(self._sorted, float(placed))
        s, a, c = choose_pair(self.mdp, self.states, before_state.q_onion,
                              before_state.q_prediction, before_state.q_ee, q_act)
        self._current = after_est
        return PerceivedStep(before_state, q_act, s, a, c)


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray,
                               bins: int = 10) -> float:
    """Expected calibration error: sum_b |B|/n |accuracy(B) - mean confidence(B)|."""
    confidence = np.asarray(confidence, float)
    correct = np.asarray(correct, float)
    edges = np.linspace(0, 1, bins + 1)
    idx = np.clip(np.digitize(confidence, edges[1:-1]), 0, bins - 1)
    err = 0.0
    for b in range(bins):
        sel = idx == b
        if sel.any():
            err += sel.mean() * abs(correct[sel].mean() - confidence[sel].mean())
    return float(err)
