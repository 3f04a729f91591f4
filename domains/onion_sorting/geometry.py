"""Scene geometry of the onion-sorting work cell (shared by the scene and the perception).

Metres, world frame: the Panda's base at the origin, +x towards the conveyor and the
camera, z up, table top at z = 0.  :mod:`.scene` builds the PyBullet bodies from these
numbers and :mod:`.perception` turns camera estimates into the regions below; nothing
here imports pybullet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "BELT_CENTER_X",
    "BIN_DROP",
    "BIN_INNER",
    "BIN_WALL",
    "BELT_TOP",
    "BELT_X",
    "BELT_Y",
    "Box",
    "EE_REGIONS",
    "EYE",
    "HAND_LINKS",
    "HOME",
    "ONION_RADIUS",
    "ONION_REGIONS",
    "ONION_Z",
    "PARK",
    "PICK_Y",
    "PICK_ZONE",
    "PLACED_FROM_Y",
    "PLACE_Y",
    "QUEUE_SLOTS",
    "QUEUE_SPACING",
]

ONION_RADIUS = 0.035  # metres


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``[lo, hi]`` in world coordinates (metres)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def distance(self, x: np.ndarray) -> np.ndarray:
        """Euclidean distance from points ``x`` ``[..., 3]`` to the box (0 inside)."""
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        d = np.maximum(np.maximum(lo - x, x - hi), 0.0)
        return np.sqrt((d ** 2).sum(-1))

    def contains(self, x) -> bool:
        x = np.asarray(x, dtype=float)
        return bool(np.all(x >= np.asarray(self.lo)) and np.all(x <= np.asarray(self.hi)))

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.lo) + np.asarray(self.hi)) / 2


def _around(c, half) -> Box:
    c, half = np.asarray(c, float), np.asarray(half, float)
    return Box(tuple(c - half), tuple(c + half))


# Scene layout (world frame: the Panda's base at the origin, +x towards the conveyor and
# the camera, z up, table top at z = 0).  scene.py builds the scene from these numbers.
BELT_X = (0.45, 0.63)
BELT_Y = (-0.42, 0.42)
BELT_TOP = 0.04
PICK_Y = 0.0          # the attended onion waits here
PLACE_Y = 0.18        # sorted good onions are put back here (downstream)
PLACED_FROM_Y = 0.09  # onions on the belt past this line count as "placed"
BIN_INNER = ((0.12, 0.34), (0.22, 0.44))  # x range, y range (floor at the table top)
BIN_WALL = 0.09
HOME = (0.45, 0.0, 0.23)   # hover region: grasp point just above the belt's back edge
EYE = (0.53, 0.0, 0.31)    # inspection region: raised, towards the camera
BIN_DROP = (0.23, 0.33, 0.24)

#: Onion location regions, in terms of the onion's centre.
ONION_REGIONS: dict[str, Box] = {
    "conveyor": Box((BELT_X[0], BELT_Y[0], BELT_TOP), (BELT_X[1], PLACED_FROM_Y, 0.13)),
    "eye": _around(EYE, (0.04, 0.08, 0.04)),
    "bin": Box((BIN_INNER[0][0], BIN_INNER[1][0], 0.0), (BIN_INNER[0][1], BIN_INNER[1][1],
                                                          BIN_WALL + 0.02)),
    "home": _around(HOME, (0.04, 0.08, 0.04)),
    "placed": Box((BELT_X[0], PLACED_FROM_Y, BELT_TOP), (BELT_X[1], BELT_Y[1], 0.13)),
}
#: End-effector location regions, in terms of the grasp point between the fingers.
EE_REGIONS: dict[str, Box] = {
    "conveyor": Box((BELT_X[0], BELT_Y[0], BELT_TOP), (BELT_X[1], BELT_Y[1], 0.16)),
    "eye": ONION_REGIONS["eye"],
    "bin": Box((BIN_INNER[0][0], BIN_INNER[1][0], 0.12), (BIN_INNER[0][1], BIN_INNER[1][1],
                                                           0.34)),
    "home": ONION_REGIONS["home"],
}
#: The pick zone: a belt onion inside it is the one the demonstrator attends to.
PICK_ZONE = Box((BELT_X[0], PICK_Y - 0.06, BELT_TOP), (BELT_X[1], PICK_Y + 0.06, 0.13))

# Robot links whose pixels make up "the hand" in the segmentation mask.
HAND_LINKS = (8, 9, 10)  # panda_hand, left finger, right finger

ONION_Z = BELT_TOP + ONION_RADIUS  # centre height of an onion on the belt
BELT_CENTER_X = sum(BELT_X) / 2
QUEUE_SPACING = 0.12
QUEUE_SLOTS = 3          # onions waiting upstream of the pick point
PARK = (0.30, -0.40, -0.965)  # parked onions rest on a hidden floor under the table
