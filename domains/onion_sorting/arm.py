"""The Franka Panda of the onion-sorting scene, driven kinematically.

Inverse kinematics (``p.calculateInverseKinematics`` for the grasp point, gripper
pointing down), then the joints are teleported along a linear joint-space path (a few
sub-steps per segment).  A held onion is rigidly attached to the hand (a fixed grasp
transform, fingers closed) and follows every joint update.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .._pybullet import p

__all__ = [
    "ARM_JOINTS",
    "FINGER_CLOSED",
    "FINGER_JOINTS",
    "FINGER_OPEN",
    "GRASP_LINK",
    "REST_POSE",
    "SUBSTEPS",
    "PandaArm",
]

SUBSTEPS = 5             # joint-space interpolation sub-steps per motion segment
REST_POSE = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785)
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
GRASP_LINK = 11
FINGER_OPEN, FINGER_CLOSED = 0.04, 0.034


class PandaArm:
    """Joints, inverse kinematics, hand motion and grasping of the Panda.

    Args:
        client: the PyBullet client id.
        tick: called after every motion sub-step (the scene's ``on_substep`` hook).
    """

    def __init__(self, client: int, tick: Callable[[], None] | None = None):
        self.client = client
        self.tick = tick
        self.robot = p.loadURDF("franka_panda/panda.urdf", [0, 0, 0], useFixedBase=True,
                                physicsClientId=client)
        self.lower, self.upper = [], []
        for j in ARM_JOINTS:
            info = p.getJointInfo(self.robot, j, physicsClientId=client)
            self.lower.append(info[8])
            self.upper.append(info[9])
        #: The held onion's body id (``None`` with an empty hand) and its grasp transform.
        self.held = None
        self._grasp_tf = None
        self._ik_cache: dict = {}
        self.q = np.array(REST_POSE)
        self.set_arm(self.q)
        self.set_fingers(FINGER_OPEN)

    @property
    def num_links(self) -> int:
        return p.getNumJoints(self.robot, physicsClientId=self.client)

    # ------------------------------------------------------------ joints
    def set_arm(self, q: np.ndarray) -> None:
        for j, v in zip(ARM_JOINTS, q):
            p.resetJointState(self.robot, j, float(v), physicsClientId=self.client)
        self.q = np.asarray(q, float).copy()
        if self.held is not None:
            self._carry()

    def set_fingers(self, width: float) -> None:
        for j in FINGER_JOINTS:
            p.resetJointState(self.robot, j, width, physicsClientId=self.client)

    def hold_motors(self) -> None:
        """Position control at the current pose, so that physics steps keep the arm put."""
        c = self.client
        p.setJointMotorControlArray(self.robot, list(ARM_JOINTS), p.POSITION_CONTROL,
                                    targetPositions=list(self.q), forces=[500.0] * 7,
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

    def finger_axis(self) -> np.ndarray:
        """Unit vector from the left to the right finger (the roll axis of a held onion)."""
        c = self.client
        f1 = np.asarray(p.getLinkState(self.robot, FINGER_JOINTS[0], physicsClientId=c)[4])
        f2 = np.asarray(p.getLinkState(self.robot, FINGER_JOINTS[1], physicsClientId=c)[4])
        return (f2 - f1) / np.linalg.norm(f2 - f1)

    # ------------------------------------------------------------ motion
    def ik(self, pos, yaw: float = 0.0) -> np.ndarray:
        """Joint angles putting the grasp point at ``pos``, gripper down (cached)."""
        key = (tuple(np.round(pos, 4)), round(yaw, 4))
        if key not in self._ik_cache:
            c = self.client
            saved = self.q.copy()
            held, self.held = self.held, None
            for j, v in zip(ARM_JOINTS, REST_POSE):  # deterministic seed for the solver
                p.resetJointState(self.robot, j, v, physicsClientId=c)
            orn = p.getQuaternionFromEuler([math.pi, 0.0, yaw])
            q = p.calculateInverseKinematics(
                self.robot, GRASP_LINK, list(pos), orn, lowerLimits=self.lower,
                upperLimits=self.upper, jointRanges=list(np.subtract(self.upper, self.lower)),
                restPoses=list(REST_POSE), maxNumIterations=200, residualThreshold=1e-5,
                physicsClientId=c)
            self._ik_cache[key] = np.clip(np.asarray(q[:7]), self.lower, self.upper)
            self.set_arm(saved)
            self.held = held
        return self._ik_cache[key]

    def move_joints(self, q_target: np.ndarray, steps: int = SUBSTEPS) -> None:
        q0 = self.q.copy()
        for k in range(1, steps + 1):
            self.set_arm(q0 + (q_target - q0) * k / steps)
            if self.tick is not None:
                self.tick()

    def move_hand(self, pos, yaw: float = 0.0, steps: int = SUBSTEPS) -> None:
        self.move_joints(self.ik(pos, yaw), steps)

    # ------------------------------------------------------------ grasping
    def _carry(self) -> None:
        pos, orn = self.grasp_point()
        rel_pos, rel_orn = self._grasp_tf
        wp, wo = p.multiplyTransforms(pos.tolist(), orn.tolist(), rel_pos, rel_orn)
        p.resetBasePositionAndOrientation(self.held, wp, wo, physicsClientId=self.client)

    def attach(self, body: int) -> None:
        """Hold ``body`` at its current pose relative to the hand; close the fingers."""
        pos, orn = self.grasp_point()
        opos, oorn = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        inv = p.invertTransform(pos.tolist(), orn.tolist())
        self._grasp_tf = p.multiplyTransforms(inv[0], inv[1], opos, oorn)
        self.held = body
        self.set_fingers(FINGER_CLOSED)

    def release(self) -> int | None:
        """Open the fingers; return the body that was held (``None`` if none)."""
        body, self.held = self.held, None
        self.set_fingers(FINGER_OPEN)
        return body

    def roll_held(self, angle: float, steps: int = 3) -> None:
        """Turn the held onion between the fingers about the finger axis by ``angle``."""
        c = self.client
        axis = self.finger_axis()
        for _ in range(steps):
            gp = self.grasp_point()[0]
            opos, oorn = p.getBasePositionAndOrientation(self.held, physicsClientId=c)
            rot = p.getQuaternionFromAxisAngle(axis.tolist(), angle / steps)
            r = np.asarray(p.getMatrixFromQuaternion(rot)).reshape(3, 3)
            new_pos = gp + r @ (np.asarray(opos) - gp)
            new_orn = p.multiplyTransforms([0, 0, 0], rot, [0, 0, 0], oorn)[1]
            p.resetBasePositionAndOrientation(self.held, new_pos.tolist(), new_orn,
                                              physicsClientId=c)
            self.attach(self.held)
            if self.tick is not None:
                self.tick()
