"""pybullet for the simulators, or an error naming the ``sim`` extra (pybullet is optional:
the tabular domains and experiments never import it)."""

from rimeo_ppl.extras import require

__all__ = ["p", "pybullet_data"]

p = require("pybullet", "sim", "The PyBullet simulators (rimeo_ppl.domains.*.sim)")
pybullet_data = require("pybullet_data", "sim",
                        "The PyBullet simulators (rimeo_ppl.domains.*.sim)")
