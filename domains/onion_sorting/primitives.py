"""Motion primitives: one per MDP action, acted out in an :class:`.scene.OnionScene`.

* ``ClaimNewOnion``: the belt advances one slot; the next onion arrives at the pick point.
  The hand does not move (the MDP keeps the end effector where it was).
* ``Pick``: over the onion, down, close the fingers, up to home.  The hand lands with a
  Gaussian placement error; the grasp holds only if the grasp point is within
  ``GRASP_TOLERANCE`` of the onion's centre, which happens with probability ``SUCCESS``
  (the MDP's number) by the choice of the error's scale.  A slipped grasp leaves the onion
  on the belt and the hand returns to where it started (state unchanged).
* ``Inspect``: to the eye region; three views (front, underside rolled towards the camera,
  back with the wrist turned half a turn).
* ``PlaceInBin`` / ``PlaceOnConveyor``: over the bin or down to the belt's placed point,
  then release (physics settles the onion).

Failures that physics does not produce (Inspect, placements, Claim) are drawn with the
MDP's success probability from the scene's generator: the primitive hesitates (part of
the way and back; for Claim the belt jams) and the state is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rimeo_ppl.errors import MDPValidationError, SimulationError

from .._pybullet import p
from .arm import FINGER_CLOSED, FINGER_OPEN, SUBSTEPS
from .geometry import (
    BELT_CENTER_X,
    BIN_DROP,
    EYE,
    ONION_Z,
    PICK_Y,
    PLACE_Y,
    QUEUE_SLOTS,
    QUEUE_SPACING,
)
from .mdp import ACTIONS, SUCCESS

if TYPE_CHECKING:  # the scene calls into this module; no import at run time
    from .perception import Frame
    from .scene import OnionScene

__all__ = ["GRASP_SIGMA", "GRASP_TOLERANCE", "INSPECT_ROLL", "Outcome", "execute"]

#: Grasp holds if the grasp point is this close (horizontally) to the onion's centre.
GRASP_TOLERANCE = 0.015
#: Std of the hand's placement error per axis, so that P(grasp holds) = SUCCESS:
#: for a 2-D isotropic Gaussian error, P(|e| < r) = 1 - exp(-r^2 / (2 sigma^2)).
GRASP_SIGMA = GRASP_TOLERANCE / math.sqrt(-2.0 * math.log(1.0 - SUCCESS))
INSPECT_ROLL = math.radians(120.0)  # turn of the onion between the fingers at the eye
SETTLE_STEPS_BIN = 90    # physics steps after a release over the bin (1/240 s each)
SETTLE_STEPS_BELT = 30


@dataclass(frozen=True)
class Outcome:
    """What one primitive did: success flag, key frames for the camera, the frame after."""

    action: str
    success: bool
    key_frames: tuple
    after: Frame


def execute(scene: OnionScene, action: str, force_success: bool = False,
            evaluation: bool = False) -> Outcome:
    """Run the primitive of an MDP action; returns its :class:`Outcome`.

    ``force_success`` (setup prefixes) removes failures.  With ``evaluation`` the robot
    acts on its own perception, so an action may not fit the true state: it is then a
    no-op if it cannot be done (e.g. Place with an empty hand), and Claim with an onion in
    hand first puts it back on the belt.
    """
    if action not in ACTIONS:
        raise MDPValidationError("action", "unknown action", value=action)
    held = scene.held is not None
    possible = {
        "ClaimNewOnion": True,
        "Pick": (not held and scene.current is not None and scene.current.where == "belt"
                 and scene.onion_location() == "conveyor"),
        "Inspect": held, "PlaceInBin": held, "PlaceOnConveyor": held,
    }[action]
    if not possible:
        if not evaluation:
            raise SimulationError(f"{action} is not possible in state {scene.state()}")
        return Outcome(action, False, (), scene.render())
    if action == "ClaimNewOnion" and held:
        place_on_conveyor(scene, force_success=True)
    return PRIMITIVES[action](scene, force_success=force_success)


def _fails(scene: OnionScene, force_success: bool) -> bool:
    return (not force_success) and bool(scene.rng.random() >= SUCCESS)


def _hesitate(scene: OnionScene, target) -> tuple:
    """A failed primitive: part of the way towards ``target``, a key frame, and back."""
    arm = scene.arm
    q0 = arm.q.copy()
    q1 = arm.ik(target)
    arm.move_joints(q0 + 0.35 * (q1 - q0), steps=2)
    key = (scene.render(),)
    arm.move_joints(q0, steps=2)
    return key


def claim(scene: OnionScene, force_success: bool = False) -> Outcome:
    if _fails(scene, force_success):  # the belt jams: nothing moves
        return Outcome("ClaimNewOnion", False, (), scene.render())
    bodies = scene.bodies
    bodies.advance_belt(QUEUE_SPACING, SUBSTEPS, scene._tick)
    nxt = [o for o in bodies.on_belt() if abs(bodies.position(o)[1] - PICK_Y) < 0.03]
    if not scene.collection_pending:
        if not bodies.queue() or len(bodies.queue()) < QUEUE_SLOTS:
            y = min([bodies.position(o)[1] for o in bodies.queue()] + [PICK_Y])
            scene.spawn(scene.free_onion(), (BELT_CENTER_X, y - QUEUE_SPACING, ONION_Z),
                        bool(scene.rng.random() < 0.5), visible=False)
    else:
        scene.refill_from_pending()
    scene.current = nxt[0] if nxt else None
    scene.prediction = "unknown"
    return Outcome("ClaimNewOnion", True, (), scene.render())


def pick(scene: OnionScene, force_success: bool = False) -> Outcome:
    arm = scene.arm
    start_region, start_q = scene.hand_at, arm.q.copy()
    target = scene.onion_position(scene.current)
    err = np.zeros(3)
    if not force_success:
        err[:2] = scene.rng.normal(0.0, GRASP_SIGMA, 2)
    arm.move_hand(target + np.array([0, 0, 0.10]), steps=SUBSTEPS)
    arm.move_hand(target + err, steps=3)
    key = (scene.render(),)
    gp = arm.grasp_point()[0]
    if np.linalg.norm((gp - scene.onion_position(scene.current))[:2]) <= GRASP_TOLERANCE:
        scene.grasp(scene.current)
        arm.move_hand(target + np.array([0, 0, 0.10]), steps=3)
        arm.move_hand(scene.region_pose("home"), steps=SUBSTEPS)
        scene.hand_at = "home"
        return Outcome("Pick", True, key, scene.render())
    # The grasp slipped: the fingers close on air, the hand goes back where it was.
    arm.set_fingers(FINGER_CLOSED)
    arm.move_hand(target + np.array([0, 0, 0.10]), steps=3)
    arm.set_fingers(FINGER_OPEN)
    arm.move_joints(start_q, steps=SUBSTEPS)
    scene.hand_at = start_region
    return Outcome("Pick", False, key, scene.render())


def _roll_angle(scene: OnionScene) -> float:
    """Roll that turns the onion's underside towards the camera (sign by geometry)."""
    axis = scene.arm.finger_axis()
    to_cam = np.asarray(scene.camera.position) - scene.arm.grasp_point()[0]
    best, best_dot = INSPECT_ROLL, -np.inf
    for ang in (INSPECT_ROLL, -INSPECT_ROLL):
        r = np.asarray(p.getMatrixFromQuaternion(
            p.getQuaternionFromAxisAngle(axis.tolist(), ang))).reshape(3, 3)
        d = float((r @ np.array([0.0, 0.0, -1.0])) @ to_cam)
        if d > best_dot:
            best, best_dot = ang, d
    return best


def inspect(scene: OnionScene, force_success: bool = False) -> Outcome:
    if _fails(scene, force_success):
        return Outcome("Inspect", False, _hesitate(scene, EYE), scene.render())
    arm = scene.arm
    arm.move_hand(scene.region_pose("eye"), steps=SUBSTEPS)
    keys = [scene.render()]                    # front
    roll = _roll_angle(scene)
    arm.roll_held(roll)
    keys.append(scene.render())                # underside turned to the camera
    arm.roll_held(-roll)
    q = arm.q.copy()
    q[6] = np.clip(q[6] - math.pi, arm.lower[6], arm.upper[6])
    arm.move_joints(q, steps=4)
    after = scene.render()                     # back (wrist turned half a turn)
    scene.hand_at = "eye"
    scene.prediction = "bad" if scene.held.blemished else "good"
    return Outcome("Inspect", True, tuple(keys), after)


def place_in_bin(scene: OnionScene, force_success: bool = False) -> Outcome:
    if _fails(scene, force_success):
        return Outcome("PlaceInBin", False, _hesitate(scene, BIN_DROP), scene.render())
    scene.arm.move_hand(scene.region_pose("bin"), steps=SUBSTEPS)
    key = (scene.render(),)
    scene.release(SETTLE_STEPS_BIN)
    scene.hand_at = "bin"
    scene.prediction = "unknown"
    return Outcome("PlaceInBin", True, key, scene.render())


def place_on_conveyor(scene: OnionScene, force_success: bool = False) -> Outcome:
    above = np.array([BELT_CENTER_X, PLACE_Y, ONION_Z + 0.10])
    if _fails(scene, force_success):
        return Outcome("PlaceOnConveyor", False, _hesitate(scene, above), scene.render())
    arm = scene.arm
    arm.move_hand(above, steps=SUBSTEPS)
    arm.move_hand(above - np.array([0, 0, 0.095]), steps=3)
    key = (scene.render(),)
    scene.release(SETTLE_STEPS_BELT)
    arm.move_hand(above - np.array([0, 0, 0.06]), steps=2)
    scene.hand_at = "conveyor"
    scene.prediction = "unknown"
    return Outcome("PlaceOnConveyor", True, key, scene.render())


#: MDP action name -> primitive.
PRIMITIVES = {"ClaimNewOnion": claim, "Pick": pick, "Inspect": inspect,
              "PlaceInBin": place_in_bin, "PlaceOnConveyor": place_on_conveyor}
