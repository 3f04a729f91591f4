"""The PyBullet onion-sorting work cell: static bodies, the onions on the belt, the arm.

:class:`OnionScene` composes the jobs of the simulation: the world (table, conveyor, bin;
numbers in :mod:`.geometry`), the onion bodies and the belt (:class:`OnionBodies`: skins,
spawning, parking, the queue, belt motion), the Panda (:class:`.arm.PandaArm`), the state
read back as the MDP's factors, episode set-up, and the motion primitives
(:mod:`.primitives`, through :meth:`OnionScene.execute`).  Every random choice derives
from the scene's seed.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rimeo_ppl.errors import MDPValidationError, SimulationError

from .._pybullet import p, pybullet_data
from . import primitives
from .arm import FINGER_OPEN, PandaArm
from .geometry import (
    BELT_CENTER_X,
    BELT_TOP,
    BELT_X,
    BELT_Y,
    BIN_DROP,
    BIN_INNER,
    BIN_WALL,
    EYE,
    HAND_LINKS,
    HOME,
    ONION_RADIUS,
    ONION_Z,
    PARK,
    PICK_Y,
    PLACE_Y,
    PLACED_FROM_Y,
    QUEUE_SLOTS,
    QUEUE_SPACING,
    Box,
)
from .mdp import factored
from .perception import Camera, Frame, Perceiver
from .primitives import Outcome
from .textures import onion_texture, write_png

__all__ = ["NUM_ONION_BODIES", "Onion", "OnionBodies", "OnionScene", "Outcome", "make_perceiver"]

ONION_MASS = 0.12
NUM_ONION_BODIES = 10
NUM_SKINS = 18            # per scene: 6 good, 12 blemished
POSE_JITTER = 0.015      # visit-to-visit variation of the hand's home / eye poses


@dataclass
class Onion:
    """Book-keeping for one onion body."""

    body: int
    blemished: bool = False
    texture: int = -1
    direction: np.ndarray | None = None  # blemish direction, body frame
    where: str = "parked"  # parked | belt | held | bin | loose


class OnionBodies:
    """The onion bodies, their skins and the conveyor belt that carries them.

    Args:
        client: the PyBullet client id.
        seed: the scene's seed (skins from ``[seed, 1]``).
        rng: the scene's generator (skin choice, orientations, qualities).
        camera_position: where the camera is (to turn a blemish towards or away from it).
        texture_dir: a folder for the skins' PNG files.
        robot: the arm's body id (onions do not collide with it).
        num_robot_links: its number of links.
    """

    def __init__(self, client: int, seed: int, rng: np.random.Generator,
                 camera_position: Sequence[float], texture_dir: str, robot: int,
                 num_robot_links: int):
        self.client, self.rng = client, rng
        self.camera_position = np.asarray(camera_position, float)
        tex_rng = np.random.default_rng([seed, 1])
        self.textures: list[tuple[int, bool, np.ndarray | None]] = []
        for i in range(NUM_SKINS):
            bad = i >= 6
            img, direction = onion_texture(tex_rng, bad)
            path = Path(texture_dir) / f"onion_{i:02d}.png"
            write_png(path, img)
            tid = p.loadTexture(str(path), physicsClientId=client)
            self.textures.append((tid, bad, direction))
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=ONION_RADIUS,
                                     physicsClientId=client)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=ONION_RADIUS, rgbaColor=[1, 1, 1, 1],
                                  physicsClientId=client)
        self.onions: list[Onion] = []
        for i in range(NUM_ONION_BODIES):
            b = p.createMultiBody(ONION_MASS, col, vis, basePosition=self.park_position(i),
                                  physicsClientId=client)
            p.changeDynamics(b, -1, lateralFriction=0.8, rollingFriction=0.002,
                             spinningFriction=0.002, restitution=0.0, linearDamping=0.2,
                             angularDamping=0.5, physicsClientId=client)
            for link in range(-1, num_robot_links):
                p.setCollisionFilterPair(robot, b, link, -1, 0, physicsClientId=client)
            self.onions.append(Onion(b))
        self.by_body = {o.body: o for o in self.onions}

    @staticmethod
    def park_position(i: int) -> list[float]:
        return [PARK[0] + 0.08 * (i % 5), PARK[1] + 0.08 * (i // 5), PARK[2]]

    def position(self, onion: Onion) -> np.ndarray:
        return np.asarray(p.getBasePositionAndOrientation(
            onion.body, physicsClientId=self.client)[0])

    def _orientation(self, onion: Onion, visible: bool | None) -> list[float]:
        """A random orientation; for a blemished onion on the belt, ``visible`` puts the
        blemish facing the camera (True) or away from it (False)."""
        to_cam = self.camera_position - np.array([BELT_CENTER_X, PICK_Y, ONION_Z])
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

    def spawn(self, onion: Onion, pos, blemished: bool, visible: bool | None = False) -> None:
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

    def park(self, onion: Onion) -> None:
        i = self.onions.index(onion)
        p.resetBasePositionAndOrientation(onion.body, self.park_position(i), [0, 0, 0, 1],
                                          physicsClientId=self.client)
        p.resetBaseVelocity(onion.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        onion.where = "parked"

    def free(self, current: Onion | None) -> Onion:
        """A parked body, else the oldest sorted one (bin first) other than ``current``."""
        for o in self.onions:
            if o.where == "parked":
                return o
        for o in self.onions:
            if o.where in ("bin", "loose") and o is not current:
                self.park(o)
                return o
        raise SimulationError("no free onion body")

    def on_belt(self) -> list[Onion]:
        return [o for o in self.onions if o.where == "belt"]

    def queue(self) -> list[Onion]:
        """Onions waiting upstream of the pick point, nearest first."""
        q = [o for o in self.on_belt() if self.position(o)[1] < PICK_Y - 0.05]
        return sorted(q, key=lambda o: -self.position(o)[1])

    def advance_belt(self, dy: float, steps: int, tick: Callable[[], None] | None) -> None:
        """Slide every onion on the belt by ``dy`` along +y; park those that run off."""
        moving = [(o, self.position(o)) for o in self.on_belt()]
        orns = {o.body: p.getBasePositionAndOrientation(o.body, physicsClientId=self.client)[1]
                for o, _ in moving}
        for k in range(1, steps + 1):
            for o, pos in moving:
                q = pos + np.array([0.0, dy * k / steps, 0.0])
                p.resetBasePositionAndOrientation(o.body, q.tolist(), orns[o.body],
                                                  physicsClientId=self.client)
            if tick is not None:
                tick()
        for o, _ in moving:
            if self.position(o)[1] > BELT_Y[1] - ONION_RADIUS:
                self.park(o)  # ran off the end of the belt


class OnionScene:
    """The PyBullet work cell (headless).  Use as a context manager or call :meth:`close`.

    Args:
        seed: seeds the textures and every random choice of the scene.
        camera: the learner's :class:`.perception.Camera`.
        on_substep: optional callback ``f(scene)`` after every motion sub-step (e.g. to
            render a video of the primitives).
    """

    def __init__(self, seed: int = 0, camera: Camera | None = None,
                 on_substep: Callable[[OnionScene], None] | None = None):
        self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, 0])
        self.camera = camera or Camera()
        self.on_substep = on_substep
        #: Set to False to skip rendering (physics-only use): frames are then ``None``.
        self.rendering = True
        self.arm: PandaArm | None = None
        self.client = p.connect(p.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="onion_textures_")
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ construction
    def _tick(self) -> None:
        if self.on_substep is not None:
            self.on_substep(self)

    def _box(self, center, half, rgba, mass=0.0) -> int:
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba,
                                  physicsClientId=c)
        return p.createMultiBody(mass, col, vis, basePosition=center, physicsClientId=c)

    def _build_world(self) -> None:
        """Table (top at z = 0), belt, bin and a hidden floor for parked onions."""
        c = self.client
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / 240.0, physicsClientId=c)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        self._box((0.30, 0.05, -0.025), (0.75, 0.80, 0.025), (0.62, 0.55, 0.45, 1))
        self._box((BELT_CENTER_X, 0.0, BELT_TOP / 2),
                  ((BELT_X[1] - BELT_X[0]) / 2, (BELT_Y[1] - BELT_Y[0]) / 2,
                   BELT_TOP / 2), (0.16, 0.17, 0.19, 1))
        (x0, x1), (y0, y1) = BIN_INNER
        t, hw = 0.01, BIN_WALL
        blue = (0.25, 0.38, 0.62, 1)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        self._box((cx, cy, 0.003), ((x1 - x0) / 2 + t, (y1 - y0) / 2 + t, 0.003), blue)
        self._box((x0 - t / 2, cy, hw / 2), (t / 2, (y1 - y0) / 2 + t, hw / 2), blue)
        self._box((x1 + t / 2, cy, hw / 2), (t / 2, (y1 - y0) / 2 + t, hw / 2), blue)
        self._box((cx, y0 - t / 2, hw / 2), ((x1 - x0) / 2, t / 2, hw / 2), blue)
        self._box((cx, y1 + t / 2, hw / 2), ((x1 - x0) / 2, t / 2, hw / 2), blue)
        self._box((0.3, 0.0, -1.0), (0.5, 0.6, 0.02), (0.3, 0.3, 0.3, 1))
        self.bin_box = Box((x0, y0, 0.0), (x1, y1, hw + ONION_RADIUS))

    def _build(self) -> None:
        self._build_world()
        self.arm = PandaArm(self.client, self._tick)
        self.bodies = OnionBodies(self.client, self.seed, self.rng, self.camera.position,
                                  self._tmp.name, self.arm.robot, self.arm.num_links)
        self.current: Onion | None = None
        self.prediction = "unknown"
        self.hand_at = "home"
        self._pending: list[bool] | None = None
        self.arm.move_hand(HOME, steps=1)
        self.ee_offset = self._calibrate_ee_offset()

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

    # ------------------------------------------------------------ parts
    @property
    def robot(self) -> int:
        return self.arm.robot

    @property
    def onions(self) -> list[Onion]:
        return self.bodies.onions

    @property
    def held(self) -> Onion | None:
        """The onion in the hand (``None`` if the hand is empty)."""
        return None if self.arm.held is None else self.bodies.by_body[self.arm.held]

    def grasp_point(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arm.grasp_point()

    def onion_position(self, onion: Onion) -> np.ndarray:
        return self.bodies.position(onion)

    def belt_onions(self) -> list[Onion]:
        return self.bodies.on_belt()

    def free_onion(self) -> Onion:
        """A free onion body (parked, or a sorted one recycled)."""
        return self.bodies.free(self.current)

    def spawn(self, onion: Onion, pos, blemished: bool, visible: bool | None = False) -> None:
        """Put ``onion`` on the belt at ``pos`` with a new skin (see :class:`OnionBodies`)."""
        self.bodies.spawn(onion, pos, blemished, visible)

    # ------------------------------------------------------------ hand
    def region_pose(self, region: str) -> np.ndarray:
        """A (jittered) pose of the grasp point in a hand region."""
        if region == "home":
            return self._jitter(HOME)
        if region == "eye":
            return self._jitter(EYE)
        if region == "bin":
            return self._jitter(BIN_DROP, 0.01)
        if region == "conveyor":
            return np.array([BELT_CENTER_X, PLACE_Y, ONION_Z + 0.04])
        raise MDPValidationError("region", "unknown region", value=region)

    def _jitter(self, pos, scale: float = POSE_JITTER) -> np.ndarray:
        return np.asarray(pos, float) + self.rng.normal(0.0, scale, 3)

    def grasp(self, onion: Onion) -> None:
        """Hold ``onion`` in the hand."""
        self.arm.attach(onion.body)
        onion.where = "held"

    def release(self, settle: int) -> None:
        """Open the hand; a released onion falls under physics for ``settle`` steps and is
        then in the bin, on the belt or loose."""
        body = self.arm.release()
        if body is None:
            return
        onion = self.bodies.by_body[body]
        onion.where = "loose"
        p.resetBaseVelocity(onion.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self.arm.hold_motors()
        for _ in range(settle):
            p.stepSimulation(physicsClientId=self.client)
        pos = self.onion_position(onion)
        if self.bin_box.contains(pos):
            onion.where = "bin"
        elif BELT_X[0] <= pos[0] <= BELT_X[1] and pos[2] < ONION_Z + 0.02:
            onion.where = "belt"

    def _calibrate_ee_offset(self) -> np.ndarray:
        """Mean offset from the hand's visible point (noise-free) to the grasp point."""
        offsets = []
        for region in ("home", "eye", "bin", "conveyor"):
            self.arm.move_hand({"home": HOME, "eye": EYE, "bin": BIN_DROP,
                                "conveyor": (BELT_CENTER_X, PLACE_Y, ONION_Z + 0.04)}[region],
                               steps=1)
            fr = self.render()
            mask = (fr.body == self.robot) & np.isin(fr.link, HAND_LINKS)
            rows, cols = np.nonzero(mask)
            x = self.camera.unproject(np.asarray(cols.mean()), np.asarray(rows.mean()),
                                      np.asarray(float(np.median(fr.depth[mask]))))
            offsets.append(self.grasp_point()[0] - x)
        self.arm.move_hand(HOME, steps=1)
        return np.mean(offsets, 0)

    # ------------------------------------------------------------ state
    def render(self) -> Frame | None:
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
        if BELT_X[0] <= pos[0] <= BELT_X[1] and o.where == "belt":
            return "placed" if pos[1] > PLACED_FROM_Y else "conveyor"
        return "loose"  # fell somewhere else: not an MDP state (the check will say so)

    def state(self) -> tuple[str, str, str]:
        """The scene's (onion, prediction, ee) values, as in the MDP's state tuples."""
        return (self.onion_location(), self.prediction, self.hand_at)

    # ------------------------------------------------------------ setup
    def clear(self) -> None:
        """Park every onion, open the hand, move it home."""
        self.arm.held = None
        self.arm.set_fingers(FINGER_OPEN)
        for o in self.onions:
            self.bodies.park(o)
        self.current = None
        self._pending = None
        self.prediction = "unknown"
        self.arm.move_hand(HOME, steps=1)
        self.hand_at = "home"

    def _fill_queue(self, qualities: Sequence[bool] | None = None) -> None:
        """Onions waiting upstream at -0.12, -0.24, -0.36 (random quality unless given);
        blemishes face away from the camera (not immediately visible)."""
        qualities = list(qualities) if qualities is not None else None
        for k in range(1, QUEUE_SLOTS + 1):
            y = PICK_Y - k * QUEUE_SPACING
            if qualities is not None:
                if not qualities:
                    break
                bad = qualities.pop(0)
            else:
                bad = bool(self.rng.random() < 0.5)
            self.spawn(self.free_onion(), (BELT_CENTER_X, y, ONION_Z), bad, visible=False)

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
        cur = self.free_onion()
        self.spawn(cur, (BELT_CENTER_X, PICK_Y, ONION_Z), blemished, visible=visible)
        self.current = cur
        self.prediction = start_pred
        prefix = {"conveyor": [], "home": ["Pick"], "eye": ["Pick", "Inspect"],
                  "bin": ["Pick", "Inspect", "PlaceInBin"],
                  "placed": ["Pick", "Inspect", "PlaceOnConveyor"]}[onion]
        if onion == "conveyor":
            self.arm.move_hand(self.region_pose(ee), steps=1)
            self.hand_at = ee
        return prefix

    def start_collection(self, blemished: Sequence[bool]) -> None:
        """Sorting evaluation: a collection of onions on the belt, the first at the pick
        point (attended), the rest queued; the hand at home."""
        self.clear()
        qs = list(blemished)
        first = self.free_onion()
        self.spawn(first, (BELT_CENTER_X, PICK_Y, ONION_Z), qs[0], visible=None)
        self.current = first
        self._pending = qs[1:]
        self.refill_from_pending()

    def refill_from_pending(self) -> None:
        """Queue the collection's next onions (sorting evaluation) up to the queue's size."""
        pending = self._pending
        if pending is None:
            return
        ys = [self.onion_position(o)[1] for o in self.bodies.queue()]
        while pending and len(ys) < QUEUE_SLOTS:
            y = (min(ys) if ys else PICK_Y) - QUEUE_SPACING
            self.spawn(self.free_onion(), (BELT_CENTER_X, y, ONION_Z), pending.pop(0),
                       visible=None)
            ys.append(y)

    @property
    def collection_pending(self) -> bool:
        """Whether a sorting collection is being fed (:meth:`start_collection`)."""
        return self._pending is not None

    # ------------------------------------------------------------ primitives
    def execute(self, action: str, force_success: bool = False,
                evaluation: bool = False) -> Outcome:
        """Run the primitive of an MDP action (:func:`.primitives.execute`)."""
        return primitives.execute(self, action, force_success=force_success,
                                  evaluation=evaluation)


def make_perceiver(scene: OnionScene, seed: int, **kwargs) -> Perceiver:
    """The learner's :class:`.perception.Perceiver` for ``scene`` (sensor noise seeded by
    ``[seed, 7]``; ``kwargs`` go to the perceiver)."""
    fm = factored()
    return Perceiver(scene.camera, fm.mdp, fm.states, [o.body for o in scene.onions],
                     scene.robot, np.random.default_rng([int(seed), 7]),
                     ee_offset=scene.ee_offset, **kwargs)
