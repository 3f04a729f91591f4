"""PyBullet simulation of onion sorting: a Panda demonstrates, a camera watches.

The tabular MDP (:mod:`rimeo_ppl.domains.onion_sorting.mdp`) is acted out by a Franka Panda in a
headless PyBullet scene (``p.DIRECT``, TinyRenderer images).  Each MDP action is a
motion primitive; the learner's camera perception (:mod:`.perception`) turns the rendered
frames into observed (state, action) pairs with confidence scores, and the ground truth is
logged beside them.

Scene geometry
--------------
Metres, world frame with the Panda's base at the origin, +x towards the conveyor and the
camera, z up, table top at z = 0.  The numbers live in :mod:`.perception` so that the
camera model and the scene share them.

* **Conveyor**: a dark belt ``x in [0.45, 0.63], y in [-0.42, 0.42]``, top at 0.04,
  moving onions along +y.  Onions wait in a queue 0.12 apart upstream (y < 0); the
  attended onion sits at the pick point (0.54, 0); sorted good onions are put back
  downstream at (0.54, 0.18): the belt past y = 0.09 is the ``placed`` region.  The belt
  is kinematic: claiming a new onion slides every onion on it 0.12 along +y (onions that
  run off its end are removed).
* **Bin** for blemished onions: an open box, inner ``x in [0.12, 0.34], y in [0.22,
  0.44]``, walls 0.09 high, on the table behind the belt's downstream half.  A released
  onion falls into it under physics.
* **Home / hover** region: held onions wait at (0.45, 0, 0.23), just above the belt's
  back edge.
* **Eye / inspection** region: (0.53, 0, 0.31), raised and towards the camera.  Seen from
  the camera the two regions lie almost on one viewing ray, 0.11 m apart in depth: the
  hover / eye ambiguity of the paper's Fig. 1(b).
* **Camera** (:class:`.perception.Camera`): at (1.10, 0.03, 0.78) looking at
  (0.42, 0.03, 0.17), 48 degrees vertical field of view, 160 x 120 pixels.
* **Onions**: spheres of radius 0.035 with procedurally generated skins (numpy -> PNG in
  a temporary directory -> ``p.loadTexture``; 6 good and 12 blemished skins per scene):
  golden-brown with veins and mottling, a darker root and neck; blemished onions carry
  dark patches on one part of the surface only.  Every random choice (skins, onion
  orientations, hand errors, failures) derives from the scene's seed.

Motion primitives (:meth:`OnionScene.execute`)
----------------------------------------------
The arm is driven kinematically for speed: inverse kinematics
(``p.calculateInverseKinematics`` for the grasp point, gripper pointing down), then the
joints are teleported along a linear joint-space path (a few sub-steps per segment); a
held onion is rigidly attached to the hand (a fixed grasp transform, fingers closed).
Releases run physics (the onion drops into the bin or onto the belt and settles).

* ``ClaimNewOnion``: the belt advances one slot; the next onion arrives at the pick point.
  The hand does not move (the MDP keeps the end effector where it was).
* ``Pick``: over the onion, down, close the fingers, up to home.  The hand lands with a
  Gaussian placement error; the grasp holds only if the grasp point is within
  ``GRASP_TOLERANCE`` of the onion's centre, which happens with probability ``SUCCESS``
  (0.95, the MDP's number) by the choice of the error's scale.  A slipped grasp leaves
  the onion on the belt and the hand returns to where it started (state unchanged).
* ``Inspect``: to the eye region; three views: the front, the onion rolled 120 degrees
  between the fingers (its underside towards the camera), the back (the wrist turned half
  a turn; also the frame after the action).  The outcome (bad / good) is the onion's true
  quality; onions are blemished with probability 1/2, the MDP's number.
* ``PlaceInBin`` / ``PlaceOnConveyor``: over the bin (release: the onion falls in) or down
  to the belt's placed point (release).

Outcomes that the simulation does not produce physically (the 5% failures of Inspect,
the placements and Claim) are drawn with the MDP's success probability from the scene's
seeded generator: the primitive then hesitates (part of the way and back; for Claim the
belt jams) and the state is unchanged.  After every demonstrated action the scene's
state is read back (where the onion and the hand are, the expert's prediction) and
checked against the MDP: it must have positive probability under ``T(. | s, a)``.

Demonstrations (:func:`record_demonstrations`) start from the MDP's initial distribution.
A start state such as (eye, bad, eye) is reached by a short forced prefix (Pick, Inspect)
that the learner watches but that is not recorded, so that its memory (which onion it
tracks, whether it saw an inspection) is consistent with the state.  Onions waiting on
the belt with an ``unknown`` prediction have their blemish facing away from the camera
(not immediately visible); a start state (conveyor, bad, .) shows it.  The sorting
evaluation (:func:`evaluate_sorting`) lets the robot act on its own perception.
"""

from __future__ import annotations

import math
import os
import struct
import tempfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.mdp import MDPValidationError

from .._pybullet import p, pybullet_data
from ..common import check_policy, save_recording, trajectories_from_steps
from . import perception as P
from .mdp import ACTIONS, SUCCESS, expert_policy, factored

__all__ = [
    "GRASP_TOLERANCE",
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

ONION_RADIUS = P.ONION_RADIUS
ONION_MASS = 0.12
ONION_Z = P.BELT_TOP + ONION_RADIUS  # centre height of an onion on the belt
BELT_CENTER_X = sum(P.BELT_X) / 2
QUEUE_SPACING = 0.12
QUEUE_SLOTS = 3          # onions waiting upstream of the pick point
NUM_ONION_BODIES = 10
#: Grasp holds if the grasp point is this close (horizontally) to the onion's centre.
GRASP_TOLERANCE = 0.015
#: Std of the hand's placement error per axis, so that P(grasp holds) = SUCCESS:
#: for a 2-D isotropic Gaussian error, P(|e| < r) = 1 - exp(-r^2 / (2 sigma^2)).
GRASP_SIGMA = GRASP_TOLERANCE / math.sqrt(-2.0 * math.log(1.0 - SUCCESS))
POSE_JITTER = 0.015      # visit-to-visit variation of the hand's home / eye poses
INSPECT_ROLL = math.radians(120.0)  # turn of the onion between the fingers at the eye
SUBSTEPS = 5             # joint-space interpolation sub-steps per motion segment
SETTLE_STEPS_BIN = 90    # physics steps after a release over the bin (1/240 s each)
SETTLE_STEPS_BELT = 30
PARK = (0.30, -0.40, -0.965)  # parked onions rest on a hidden floor under the table
REST_POSE = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785)
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
GRASP_LINK = 11
FINGER_OPEN, FINGER_CLOSED = 0.04, 0.034

_STATE_NAMES = ("onion", "prediction", "ee")


# ---------------------------------------------------------------------- textures
def _write_png(path: Path, img: np.ndarray) -> None:
    """Write an ``[H, W, 3]`` uint8 image as a PNG (no third-party imaging library)."""
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    path.write_bytes(png)


TEX_H, TEX_W = 64, 128


def texel_directions() -> np.ndarray:
    """Unit vectors ``[TEX_H, TEX_W, 3]`` (body frame) of the texels of PyBullet's sphere.

    The TinyRenderer's sphere maps ``v`` to the polar angle from +y (``v = 0`` at +y) and
    ``u`` to the longitude about y (``u = 0.5`` at +z, ``u = 0.75`` at +x).
    """
    v = (np.arange(TEX_H) + 0.5) / TEX_H
    u = (np.arange(TEX_W) + 0.5) / TEX_W
    th = np.pi * v[:, None]
    ph = 2 * np.pi * (u[None, :] - 0.5)
    return np.stack([np.sin(th) * np.sin(ph), np.cos(th) * np.ones_like(ph),
                     np.sin(th) * np.cos(ph)], -1)


def _unit(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(size=3)
    return x / np.linalg.norm(x)


def onion_texture(rng: np.random.Generator, blemished: bool
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """A procedural onion skin ``[TEX_H, TEX_W, 3]`` uint8, and the blemish's main
    direction in the body frame (``None`` for a good onion)."""
    d = texel_directions()
    base = np.array([0.74, 0.53, 0.25]) * rng.uniform(0.92, 1.08) + rng.normal(0, 0.015, 3)
    u = (np.arange(TEX_W) + 0.5) / TEX_W
    veins = 1.0 + 0.05 * np.sin(2 * np.pi * (rng.integers(10, 16) * u
                                             + rng.uniform())[None, :]
                                + 0.8 * rng.normal(size=(TEX_H, 1)))
    shade = np.ones((TEX_H, TEX_W))
    for _ in range(6):  # smooth light / dark mottling
        n = _unit(rng)
        shade += rng.uniform(-0.06, 0.06) * np.exp(6.0 * (d @ n - 1.0))
    caps = 1.0 - 0.25 * np.clip((np.abs(d[..., 1]) - 0.9) / 0.08, 0.0, 1.0)  # root, neck
    img = base[None, None, :] * (veins * shade * caps)[..., None]
    direction = None
    if blemished:
        direction = _unit(rng)
        dark = np.array([0.20, 0.14, 0.08]) * rng.uniform(0.8, 1.2)
        spots = [(direction, rng.uniform(0.5, 0.8))]
        for _ in range(int(rng.integers(1, 3))):  # satellites near the main patch
            n = direction + 0.7 * _unit(rng)
            spots.append((n / np.linalg.norm(n), rng.uniform(0.18, 0.32)))
        wobble = np.zeros((TEX_H, TEX_W))
        for _ in range(4):
            wobble += 0.08 * rng.normal() * np.sin(d @ (6 * _unit(rng)) + rng.uniform(0, 6))
        alpha = np.zeros((TEX_H, TEX_W))
        for n, radius in spots:
            ang = np.arccos(np.clip(d @ n, -1.0, 1.0))
            alpha = np.maximum(alpha, np.clip((radius * (1 + wobble) - ang) / 0.06, 0, 1))
        img = img * (1 - alpha[..., None]) + dark[None, None, :] * alpha[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8), direction


# ---------------------------------------------------------------------- scene
@dataclass
class Onion:
    """Book-keeping for one onion body."""

    body: int
    blemished: bool = False
    texture: int = -1
    direction: np.ndarray | None = None  # blemish direction, body frame
    where: str = "parked"  # parked | belt | held | bin | loose


@dataclass(frozen=True)
class Outcome:
    """What one primitive did: success flag, key frames for the camera, the frame after."""

    action: str
    success: bool
    key_frames: tuple
    after: P.Frame


class OnionScene:
    """The PyBullet work cell (headless).  Use as a context manager or call :meth:`close`.

    Args:
        seed: seeds the textures and every random choice of the scene.
        camera: the learner's :class:`.perception.Camera`.
        on_substep: optional callback ``f(scene)`` after every motion sub-step (e.g. to
            render a video of the primitives).
    """

    def __init__(self, seed: int = 0, camera: P.Camera | None = None,
                 on_substep: Callable[[OnionScene], None] | None = None):
        self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, 0])
        self.camera = camera or P.Camera()
        self.on_substep = on_substep
        #: Set to False to skip rendering (physics-only use): frames are then ``None``.
        self.rendering = True
        self.held: Onion | None = None
        self.client = p.connect(p.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="onion_textures_")
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ construction
    def _box(self, center, half, rgba, mass=0.0) -> int:
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba,
                                  physicsClientId=c)
        return p.createMultiBody(mass, col, vis, basePosition=center, physicsClientId=c)

    def _build(self) -> None:
        c = self.client
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / 240.0, physicsClientId=c)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        # Table (top at z = 0), belt, bin, a hidden floor for parked onions.
        self._box((0.30, 0.05, -0.025), (0.75, 0.80, 0.025), (0.62, 0.55, 0.45, 1))
        self._box((BELT_CENTER_X, 0.0, P.BELT_TOP / 2),
                  ((P.BELT_X[1] - P.BELT_X[0]) / 2, (P.BELT_Y[1] - P.BELT_Y[0]) / 2,
                   P.BELT_TOP / 2), (0.16, 0.17, 0.19, 1))
        (x0, x1), (y0, y1) = P.BIN_INNER
        t, hw = 0.01, P.BIN_WALL
        blue = (0.25, 0.38, 0.62, 1)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        self._box((cx, cy, 0.003), ((x1 - x0) / 2 + t, (y1 - y0) / 2 + t, 0.003), blue)
        self._box((x0 - t / 2, cy, hw / 2), (t / 2, (y1 - y0) / 2 + t, hw / 2), blue)
        self._box((x1 + t / 2, cy, hw / 2), (t / 2, (y1 - y0) / 2 + t, hw / 2), blue)
        self._box((cx, y0 - t / 2, hw / 2), ((x1 - x0) / 2, t / 2, hw / 2), blue)
        self._box((cx, y1 + t / 2, hw / 2), ((x1 - x0) / 2, t / 2, hw / 2), blue)
        self._box((0.3, 0.0, -1.0), (0.5, 0.6, 0.02), (0.3, 0.3, 0.3, 1))
        self.bin_box = P.Box((x0, y0, 0.0), (x1, y1, hw + ONION_RADIUS))
        # Robot.
        self.robot = p.loadURDF("franka_panda/panda.urdf", [0, 0, 0], useFixedBase=True,
                                physicsClientId=c)
        self._ll, self._ul = [], []
        for j in ARM_JOINTS:
            info = p.getJointInfo(self.robot, j, physicsClientId=c)
            self._ll.append(info[8])
            self._ul.append(info[9])
        self._q = np.array(REST_POSE)
        self._set_arm(self._q)
        self._set_fingers(FINGER_OPEN)
        # Textures: a small library per scene seed (6 good, 12 blemished skins).
        tex_rng = np.random.default_rng([self.seed, 1])
        self.textures: list[tuple[int, bool, np.ndarray | None]] = []
        for i in range(18):
            bad = i >= 6
            img, direction = onion_texture(tex_rng, bad)
            path = Path(self._tmp.name) / f"onion_{i:02d}.png"
            _write_png(path, img)
            tid = p.loadTexture(str(path), physicsClientId=c)
            self.textures.append((tid, bad, direction))
        # Onion bodies.
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=ONION_RADIUS, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=ONION_RADIUS, rgbaColor=[1, 1, 1, 1],
                                  physicsClientId=c)
        self.onions: list[Onion] = []
        for i in range(NUM_ONION_BODIES):
            b = p.createMultiBody(ONION_MASS, col, vis, basePosition=self._park_pos(i),
                                  physicsClientId=c)
            p.changeDynamics(b, -1, lateralFriction=0.8, rollingFriction=0.002,
                             spinningFriction=0.002, restitution=0.0, linearDamping=0.2,
                             angularDamping=0.5, physicsClientId=c)
            for link in range(-1, p.getNumJoints(self.robot, physicsClientId=c)):
                p.setCollisionFilterPair(self.robot, b, link, -1, 0, physicsClientId=c)
            self.onions.append(Onion(b))
        self.current: Onion | None = None
        self.held: Onion | None = None
        self._grasp_tf = None
        self.prediction = "unknown"
        self.hand_at = "home"
        self._pending: list[bool] | None = None
        self._ik_cache: dict = {}
        self._move_hand(P.HOME, steps=1)
        self.ee_offset = self._calibrate_ee_offset()

    def _park_pos(self, i: int) -> list[float]:
        return [PARK[0] + 0.08 * (i % 5), PARK[1] + 0.08 * (i // 5), PARK[2]]

    def close(self) -> None:
        if getattr(self, "client", None) is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None
        if getattr(self, "_tmp", None) is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> OnionScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ arm
    def _set_arm(self, q: np.ndarray) -> None:
        for j, v in zip(ARM_JOINTS, q):
            p.resetJointState(self.robot, j, float(v), physicsClientId=self.client)
        self._q = np.asarray(q, float).copy()
        if self.held is not None:
            self._carry()

    def _set_fingers(self, width: float) -> None:
        for j in FINGER_JOINTS:
            p.resetJointState(self.robot, j, width, physicsClientId=self.client)

    def _hold_motors(self) -> None:
        """Position control at the current pose, so that physics steps keep the arm put."""
        c = self.client
        p.setJointMotorControlArray(self.robot, list(ARM_JOINTS), p.POSITION_CONTROL,
                                    targetPositions=list(self._q), forces=[500.0] * 7,
                                    physicsClientId=c)
        w = p.getJointState(self.robot, FINGER_JOINTS[0], physicsClientId=c)[0]
        p.setJointMotorControlArray(self.robot, list(FINGER_JOINTS), p.POSITION_CONTROL,
                                    targetPositions=[w, w], forces=[50.0, 50.0],
                                    physicsClientId=c)

    def grasp_point(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and orientation (quaternion) of the point between the fingers."""
        s = p.getLinkState(self.robot, GRASP_LINK, computeForwardKinematics=True,
                           physicsClientId=self.client)
        return np.asarray(s[4]), np.asarray(s[5])

    def _ik(self, pos, yaw: float = 0.0) -> np.ndarray:
        key = (tuple(np.round(pos, 4)), round(yaw, 4))
        if key not in self._ik_cache:
            c = self.client
            saved = self._q.copy()
            held, self.held = self.held, None
            for j, v in zip(ARM_JOINTS, REST_POSE):  # deterministic seed for the solver
                p.resetJointState(self.robot, j, v, physicsClientId=c)
            orn = p.getQuaternionFromEuler([math.pi, 0.0, yaw])
            q = p.calculateInverseKinematics(
                self.robot, GRASP_LINK, list(pos), orn, lowerLimits=self._ll,
                upperLimits=self._ul, jointRanges=list(np.subtract(self._ul, self._ll)),
                restPoses=list(REST_POSE), maxNumIterations=200, residualThreshold=1e-5,
                physicsClientId=c)
            self._ik_cache[key] = np.clip(np.asarray(q[:7]), self._ll, self._ul)
            self._set_arm(saved)
            self.held = held
        return self._ik_cache[key]

    def _move_joints(self, q_target: np.ndarray, steps: int = SUBSTEPS) -> None:
        q0 = self._q.copy()
        for k in range(1, steps + 1):
            self._set_arm(q0 + (q_target - q0) * k / steps)
            if self.on_substep is not None:
                self.on_substep(self)

    def _move_hand(self, pos, yaw: float = 0.0, steps: int = SUBSTEPS) -> None:
        self._move_joints(self._ik(pos, yaw), steps)

    def _jitter(self, pos, scale: float = POSE_JITTER) -> np.ndarray:
        return np.asarray(pos, float) + self.rng.normal(0.0, scale, 3)

    def _region_pose(self, region: str) -> np.ndarray:
        """A (jittered) pose of the grasp point in a hand region."""
        if region == "home":
            return self._jitter(P.HOME)
        if region == "eye":
            return self._jitter(P.EYE)
        if region == "bin":
            return self._jitter(P.BIN_DROP, 0.01)
        if region == "conveyor":
            return np.array([BELT_CENTER_X, P.PLACE_Y, ONION_Z + 0.04])
        raise ValueError(region)

    def _calibrate_ee_offset(self) -> np.ndarray:
        """Mean offset from the hand's visible point (noise-free) to the grasp point."""
        offsets = []
        for region in ("home", "eye", "bin", "conveyor"):
            self._move_hand({"home": P.HOME, "eye": P.EYE, "bin": P.BIN_DROP,
                             "conveyor": (BELT_CENTER_X, P.PLACE_Y, ONION_Z + 0.04)}[region],
                            steps=1)
            fr = self.render()
            mask = (fr.body == self.robot) & np.isin(fr.link, P.HAND_LINKS)
            rows, cols = np.nonzero(mask)
            x = self.camera.unproject(np.asarray(cols.mean()), np.asarray(rows.mean()),
                                      np.asarray(float(np.median(fr.depth[mask]))))
            offsets.append(self.grasp_point()[0] - x)
        self._move_hand(P.HOME, steps=1)
        return np.mean(offsets, 0)

    # ------------------------------------------------------------ onions
    def _carry(self) -> None:
        pos, orn = self.grasp_point()
        rel_pos, rel_orn = self._grasp_tf
        wp, wo = p.multiplyTransforms(pos.tolist(), orn.tolist(), rel_pos, rel_orn)
        p.resetBasePositionAndOrientation(self.held.body, wp, wo, physicsClientId=self.client)

    def _attach(self, onion: Onion) -> None:
        pos, orn = self.grasp_point()
        opos, oorn = p.getBasePositionAndOrientation(onion.body, physicsClientId=self.client)
        inv = p.invertTransform(pos.tolist(), orn.tolist())
        self._grasp_tf = p.multiplyTransforms(inv[0], inv[1], opos, oorn)
        self.held = onion
        onion.where = "held"
        self._set_fingers(FINGER_CLOSED)

    def _release(self, settle: int) -> None:
        onion, self.held = self.held, None
        self._set_fingers(FINGER_OPEN)
        if onion is None:
            return
        onion.where = "loose"
        p.resetBaseVelocity(onion.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self._hold_motors()
        for _ in range(settle):
            p.stepSimulation(physicsClientId=self.client)
        pos = self.onion_position(onion)
        if self.bin_box.contains(pos):
            onion.where = "bin"
        elif P.BELT_X[0] <= pos[0] <= P.BELT_X[1] and pos[2] < ONION_Z + 0.02:
            onion.where = "belt"

    def onion_position(self, onion: Onion) -> np.ndarray:
        return np.asarray(p.getBasePositionAndOrientation(
            onion.body, physicsClientId=self.client)[0])

    def _orientation(self, onion: Onion, visible: bool | None) -> list[float]:
        """A random orientation; for a blemished onion on the belt, ``visible`` puts the
        blemish facing the camera (True) or away from it (False)."""
        to_cam = np.asarray(self.camera.position) - np.array([BELT_CENTER_X, P.PICK_Y,
                                                              ONION_Z])
        to_cam /= np.linalg.norm(to_cam)
        for _ in range(200):
            q = self.rng.normal(size=4)
            q /= np.linalg.norm(q)
            if onion.direction is None or visible is None:
                break
            rot = np.asarray(p.getMatrixFromQuaternion(q.tolist())).reshape(3, 3)
            cosang = float(to_cam @ (rot @ onion.direction))
            if (visible and cosang > 0.8) or (not visible and cosang < -0.3):
                break
        return q.tolist()

    def _spawn(self, onion: Onion, pos, blemished: bool, visible: bool | None = False) -> None:
        """Put a fresh onion (new skin from the library) at ``pos`` on the belt."""
        choices = [i for i, (_, bad, _) in enumerate(self.textures) if bad == blemished]
        k = int(self.rng.choice(choices))
        tid, _, direction = self.textures[k]
        onion.blemished, onion.texture, onion.direction = blemished, k, direction
        p.changeVisualShape(onion.body, -1, textureUniqueId=tid, physicsClientId=self.client)
        p.resetBasePositionAndOrientation(onion.body, list(pos), self._orientation(
            onion, visible), physicsClientId=self.client)
        p.resetBaseVelocity(onion.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        onion.where = "belt"

    def _park(self, onion: Onion) -> None:
        i = self.onions.index(onion)
        p.resetBasePositionAndOrientation(onion.body, self._park_pos(i), [0, 0, 0, 1],
                                          physicsClientId=self.client)
        p.resetBaseVelocity(onion.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        onion.where = "parked"

    def _free_onion(self) -> Onion:
        for o in self.onions:
            if o.where == "parked":
                return o
        # Recycle the oldest sorted onion (bin first) if none is parked.
        for o in self.onions:
            if o.where in ("bin", "loose") and o is not self.current:
                self._park(o)
                return o
        raise RuntimeError("no free onion body")

    def belt_onions(self) -> list[Onion]:
        return [o for o in self.onions if o.where == "belt"]

    def _queue(self) -> list[Onion]:
        """Onions waiting upstream of the pick point, nearest first."""
        q = [o for o in self.belt_onions() if self.onion_position(o)[1] < P.PICK_Y - 0.05]
        return sorted(q, key=lambda o: -self.onion_position(o)[1])

    def _advance_belt(self, dy: float, steps: int = SUBSTEPS) -> None:
        moving = [(o, self.onion_position(o)) for o in self.belt_onions()]
        orns = {o.body: p.getBasePositionAndOrientation(o.body, physicsClientId=self.client)[1]
                for o, _ in moving}
        for k in range(1, steps + 1):
            for o, pos in moving:
                q = pos + np.array([0.0, dy * k / steps, 0.0])
                p.resetBasePositionAndOrientation(o.body, q.tolist(), orns[o.body],
                                                  physicsClientId=self.client)
            if self.on_substep is not None:
                self.on_substep(self)
        for o, _ in moving:
            if self.onion_position(o)[1] > P.BELT_Y[1] - ONION_RADIUS:
                self._park(o)  # ran off the end of the belt

    # ------------------------------------------------------------ state
    def render(self) -> P.Frame | None:
        """The camera's frame (``None`` while :attr:`rendering` is off)."""
        return self.camera.render(self.client) if self.rendering else None

    def onion_location(self, onion: Onion | None = None) -> str:
        """The MDP's onion-location value for ``onion`` (default: the attended one)."""
        o = onion or self.current
        if o is self.held:
            return self.hand_at
        pos = self.onion_position(o)
        if self.bin_box.contains(pos):
            return "bin"
        if P.BELT_X[0] <= pos[0] <= P.BELT_X[1] and o.where == "belt":
            return "placed" if pos[1] > P.PLACED_FROM_Y else "conveyor"
        return "loose"  # fell somewhere else: not an MDP state (the check will say so)

    def state(self) -> tuple[str, str, str]:
        """The scene's (onion, prediction, ee) values, as in the MDP's state tuples."""
        return (self.onion_location(), self.prediction, self.hand_at)

    # ------------------------------------------------------------ setup
    def clear(self) -> None:
        """Park every onion, open the hand, move it home."""
        self.held = None
        self._set_fingers(FINGER_OPEN)
        for o in self.onions:
            self._park(o)
        self.current = None
        self._pending = None
        self.prediction = "unknown"
        self._move_hand(P.HOME, steps=1)
        self.hand_at = "home"

    def _fill_queue(self, qualities: Sequence[bool] | None = None) -> None:
        """Onions waiting upstream at -0.12, -0.24, -0.36 (random quality unless given);
        blemishes face away from the camera (not immediately visible)."""
        qualities = list(qualities) if qualities is not None else None
        for k in range(1, QUEUE_SLOTS + 1):
            y = P.PICK_Y - k * QUEUE_SPACING
            if qualities is not None:
                if not qualities:
                    break
                bad = qualities.pop(0)
            else:
                bad = bool(self.rng.random() < 0.5)
            self._spawn(self._free_onion(), (BELT_CENTER_X, y, ONION_Z), bad, visible=False)

    def setup(self, state: tuple[str, str, str]) -> list[str]:
        """Arrange the scene for an MDP start state; return the forced prefix of actions
        that leads there from an onion waiting on the conveyor (run it with
        ``execute(a, force_success=True)``)."""
        onion, pred, ee = state
        self.clear()
        self._fill_queue()
        if onion == "conveyor":
            blemished = {"bad": True, "good": False}.get(pred, bool(self.rng.random() < 0.5))
            start_pred = pred
        elif onion in ("home", "eye"):
            blemished = {"bad": True, "good": False}.get(pred, bool(self.rng.random() < 0.5))
            start_pred = pred if onion == "home" else "unknown"
        else:  # bin, placed: any quality
            blemished = bool(self.rng.random() < 0.5)
            start_pred = "unknown"
        visible = start_pred == "bad"
        cur = self._free_onion()
        self._spawn(cur, (BELT_CENTER_X, P.PICK_Y, ONION_Z), blemished, visible=visible)
        self.current = cur
        self.prediction = start_pred
        prefix = {"conveyor": [], "home": ["Pick"], "eye": ["Pick", "Inspect"],
                  "bin": ["Pick", "Inspect", "PlaceInBin"],
                  "placed": ["Pick", "Inspect", "PlaceOnConveyor"]}[onion]
        if onion == "conveyor":
            self._move_hand(self._region_pose(ee), steps=1)
            self.hand_at = ee
        return prefix

    def start_collection(self, blemished: Sequence[bool]) -> None:
        """Sorting evaluation: a collection of onions on the belt, the first at the pick
        point (attended), the rest queued; the hand at home."""
        self.clear()
        qs = list(blemished)
        first = self._free_onion()
        self._spawn(first, (BELT_CENTER_X, P.PICK_Y, ONION_Z), qs[0], visible=None)
        self.current = first
        self._pending = qs[1:]
        self._refill_from_pending()

    def _refill_from_pending(self) -> None:
        pending = self._pending
        if pending is None:
            return
        ys = [self.onion_position(o)[1] for o in self._queue()]
        while pending and len(ys) < QUEUE_SLOTS:
            y = (min(ys) if ys else P.PICK_Y) - QUEUE_SPACING
            self._spawn(self._free_onion(), (BELT_CENTER_X, y, ONION_Z), pending.pop(0),
                        visible=None)
            ys.append(y)

    # ------------------------------------------------------------ primitives
    def _fails(self, force_success: bool) -> bool:
        return (not force_success) and bool(self.rng.random() >= SUCCESS)

    def _hesitate(self, target) -> tuple:
        """A failed primitive: part of the way towards ``target``, a key frame, and back."""
        q0 = self._q.copy()
        q1 = self._ik(target)
        self._move_joints(q0 + 0.35 * (q1 - q0), steps=2)
        key = (self.render(),)
        self._move_joints(q0, steps=2)
        return key

    def execute(self, action: str, force_success: bool = False,
                evaluation: bool = False) -> Outcome:
        """Run the primitive of an MDP action; returns its :class:`Outcome`.

        ``force_success`` (setup prefixes) removes failures.  With ``evaluation`` the
        robot acts on its own perception, so an action may not fit the true state: it is
        then a no-op if it cannot be done (e.g. Place with an empty hand), and Claim with
        an onion in hand first puts it back on the belt.
        """
        if action not in ACTIONS:
            raise ValueError(f"unknown action {action!r}")
        fn = {"ClaimNewOnion": self._claim, "Pick": self._pick, "Inspect": self._inspect,
              "PlaceInBin": self._place_in_bin, "PlaceOnConveyor": self._place_on_conveyor}
        held = self.held is not None
        possible = {
            "ClaimNewOnion": True,
            "Pick": (not held and self.current is not None and self.current.where == "belt"
                     and self.onion_location() == "conveyor"),
            "Inspect": held, "PlaceInBin": held, "PlaceOnConveyor": held,
        }[action]
        if not possible:
            if not evaluation:
                raise RuntimeError(f"{action} is not possible in state {self.state()}")
            return Outcome(action, False, (), self.render())
        if action == "ClaimNewOnion" and held:
            self._place_on_conveyor(force_success=True)
        return fn[action](force_success=force_success)

    def _claim(self, force_success: bool = False) -> Outcome:
        if self._fails(force_success):  # the belt jams: nothing moves
            return Outcome("ClaimNewOnion", False, (), self.render())
        self._advance_belt(QUEUE_SPACING)
        nxt = [o for o in self.belt_onions()
               if abs(self.onion_position(o)[1] - P.PICK_Y) < 0.03]
        if self._pending is None:
            if not self._queue() or len(self._queue()) < QUEUE_SLOTS:
                y = min([self.onion_position(o)[1] for o in self._queue()] + [P.PICK_Y])
                self._spawn(self._free_onion(), (BELT_CENTER_X, y - QUEUE_SPACING, ONION_Z),
                            bool(self.rng.random() < 0.5), visible=False)
        else:
            self._refill_from_pending()
        self.current = nxt[0] if nxt else None
        self.prediction = "unknown"
        return Outcome("ClaimNewOnion", True, (), self.render())

    def _pick(self, force_success: bool = False) -> Outcome:
        start_region, start_q = self.hand_at, self._q.copy()
        target = self.onion_position(self.current)
        err = np.zeros(3)
        if not force_success:
            err[:2] = self.rng.normal(0.0, GRASP_SIGMA, 2)
        self._move_hand(target + np.array([0, 0, 0.10]), steps=SUBSTEPS)
        self._move_hand(target + err, steps=3)
        key = (self.render(),)
        gp = self.grasp_point()[0]
        if np.linalg.norm((gp - self.onion_position(self.current))[:2]) <= GRASP_TOLERANCE:
            self._attach(self.current)
            self._move_hand(target + np.array([0, 0, 0.10]), steps=3)
            self._move_hand(self._region_pose("home"), steps=SUBSTEPS)
            self.hand_at = "home"
            return Outcome("Pick", True, key, self.render())
        # The grasp slipped: the fingers close on air, the hand goes back where it was.
        self._set_fingers(FINGER_CLOSED)
        self._move_hand(target + np.array([0, 0, 0.10]), steps=3)
        self._set_fingers(FINGER_OPEN)
        self._move_joints(start_q, steps=SUBSTEPS)
        self.hand_at = start_region
        return Outcome("Pick", False, key, self.render())

    def _roll_held(self, angle: float, steps: int = 3) -> None:
        """Turn the held onion between the fingers about the finger axis by ``angle``."""
        c = self.client
        f1 = np.asarray(p.getLinkState(self.robot, FINGER_JOINTS[0], physicsClientId=c)[4])
        f2 = np.asarray(p.getLinkState(self.robot, FINGER_JOINTS[1], physicsClientId=c)[4])
        axis = (f2 - f1) / np.linalg.norm(f2 - f1)
        for _ in range(steps):
            gp = self.grasp_point()[0]
            opos, oorn = p.getBasePositionAndOrientation(self.held.body, physicsClientId=c)
            rot = p.getQuaternionFromAxisAngle(axis.tolist(), angle / steps)
            r = np.asarray(p.getMatrixFromQuaternion(rot)).reshape(3, 3)
            new_pos = gp + r @ (np.asarray(opos) - gp)
            new_orn = p.multiplyTransforms([0, 0, 0], rot, [0, 0, 0], oorn)[1]
            p.resetBasePositionAndOrientation(self.held.body, new_pos.tolist(), new_orn,
                                              physicsClientId=c)
            self._attach(self.held)
            if self.on_substep is not None:
                self.on_substep(self)

    def _roll_angle(self) -> float:
        """Roll that turns the onion's underside towards the camera (sign by geometry)."""
        c = self.client
        f1 = np.asarray(p.getLinkState(self.robot, FINGER_JOINTS[0], physicsClientId=c)[4])
        f2 = np.asarray(p.getLinkState(self.robot, FINGER_JOINTS[1], physicsClientId=c)[4])
        axis = (f2 - f1) / np.linalg.norm(f2 - f1)
        to_cam = np.asarray(self.camera.position) - self.grasp_point()[0]
        best, best_dot = INSPECT_ROLL, -np.inf
        for ang in (INSPECT_ROLL, -INSPECT_ROLL):
            r = np.asarray(p.getMatrixFromQuaternion(
                p.getQuaternionFromAxisAngle(axis.tolist(), ang))).reshape(3, 3)
            d = float((r @ np.array([0.0, 0.0, -1.0])) @ to_cam)
            if d > best_dot:
                best, best_dot = ang, d
        return best

    def _inspect(self, force_success: bool = False) -> Outcome:
        if self._fails(force_success):
            return Outcome("Inspect", False, self._hesitate(P.EYE), self.render())
        pose = self._region_pose("eye")
        self._move_hand(pose, steps=SUBSTEPS)
        keys = [self.render()]                    # front
        roll = self._roll_angle()
        self._roll_held(roll)
        keys.append(self.render())                # underside turned to the camera
        self._roll_held(-roll)
        q = self._q.copy()
        q[6] = np.clip(q[6] - math.pi, self._ll[6], self._ul[6])
        self._move_joints(q, steps=4)
        after = self.render()                     # back (wrist turned half a turn)
        self.hand_at = "eye"
        self.prediction = "bad" if self.held.blemished else "good"
        return Outcome("Inspect", True, tuple(keys), after)

    def _place_in_bin(self, force_success: bool = False) -> Outcome:
        if self._fails(force_success):
            return Outcome("PlaceInBin", False, self._hesitate(P.BIN_DROP), self.render())
        self._move_hand(self._region_pose("bin"), steps=SUBSTEPS)
        key = (self.render(),)
        self._release(SETTLE_STEPS_BIN)
        self.hand_at = "bin"
        self.prediction = "unknown"
        return Outcome("PlaceInBin", True, key, self.render())

    def _place_on_conveyor(self, force_success: bool = False) -> Outcome:
        above = np.array([BELT_CENTER_X, P.PLACE_Y, ONION_Z + 0.10])
        if self._fails(force_success):
            return Outcome("PlaceOnConveyor", False, self._hesitate(above), self.render())
        self._move_hand(above, steps=SUBSTEPS)
        self._move_hand(above - np.array([0, 0, 0.095]), steps=3)
        key = (self.render(),)
        self._release(SETTLE_STEPS_BELT)
        self._move_hand(above - np.array([0, 0, 0.06]), steps=2)
        self.hand_at = "conveyor"
        self.prediction = "unknown"
        return Outcome("PlaceOnConveyor", True, key, self.render())


# ---------------------------------------------------------------------- perception glue
def _perceiver(scene: OnionScene, seed: int, **kwargs) -> P.Perceiver:
    fm = factored()
    return P.Perceiver(scene.camera, fm.mdp, fm.states, [o.body for o in scene.onions],
                       scene.robot, np.random.default_rng([int(seed), 7]),
                       ee_offset=scene.ee_offset, **kwargs)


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
                raise RuntimeError(f"setup reached {scene.state()}, wanted {fm.states[s0]}")
            steps = []
            s = s0
            for _t in range(length):
                a = _sample_action(pol, s, rng)
                res = scene.execute(ACTIONS[a])
                step = perceiver.observe_step(res.key_frames, res.after)
                nxt = scene.state()
                if nxt not in fm.index or T[s, a, fm.index[nxt]] <= 0:
                    raise RuntimeError(f"simulation left the MDP: {fm.states[s]} --"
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


# ---------------------------------------------------------------------- calibration data
def render_blemish_examples(num_examples: int, seed: int = 0
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Rendered labelled onions for the blemish classifier: ``(features [n, F], labels [n])``.

    Half the onions are blemished; each is shown in a random orientation in one of three
    ways, as the perception meets them: waiting on the belt (one view), held at home (one
    view) or inspected at the eye (three wrist angles); features are pooled over views
    as in :class:`.perception.Perceiver`.  Deterministic under ``seed``.
    """
    xs, ys = [], []
    with OnionScene(seed) as scene:
        rng = np.random.default_rng([int(seed), 9])
        perceiver = _perceiver(scene, seed, classifier=_DUMMY_CLASSIFIER)
        for i in range(num_examples):
            bad = bool(i % 2)
            mode = ("belt", "home", "eye")[int(rng.integers(3))]
            scene.clear()
            onion = scene._free_onion()
            scene._spawn(onion, (BELT_CENTER_X, P.PICK_Y, ONION_Z), bad, visible=None)
            scene.current = onion
            frames = []
            if mode == "belt":
                scene._move_hand(scene._region_pose("home"), steps=1)
                frames.append(scene.render())
            else:
                scene._move_hand(scene.onion_position(onion), steps=1)
                scene._attach(onion)
                scene.hand_at = "home"
                scene._move_hand(scene._region_pose("home"), steps=1)
                if mode == "home":
                    frames.append(scene.render())
                else:
                    res = scene._inspect(force_success=True)
                    frames.extend(res.key_frames + (res.after,))
            perceiver.start(frames[0], onion.body)
            perceiver.prime(frames[1:])
            feats = perceiver._pooled
            if feats is None:
                feats = np.zeros(len(P.BLEMISH_FEATURES))
            xs.append(feats)
            ys.append(float(bad))
    return np.asarray(xs), np.asarray(ys)


_DUMMY_CLASSIFIER = P.BlemishClassifier((0.0,) * 3, (1.0,) * 3, (0.0,) * 3, 0.0)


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
    x, y = render_blemish_examples(blemish_examples, seed=seed + 1)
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
