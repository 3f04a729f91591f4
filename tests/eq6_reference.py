"""Independent reference implementations shared by several test files (loops, no library
code): importable because pytest puts ``tests/`` (the conftest's folder) on ``sys.path``."""

import numpy as np


def brute_obs_matrix(mdp, rel, normalized=True):
    """Eq. 6 by loops: ``O[g, o]`` over valid pairs (rows g), normalized over the valid
    observations or the raw kernel."""
    vp = mdp.valid_pairs.tolist()
    psi = mdp.obs_features.numpy()
    p = np.asarray(rel, dtype=float)
    O = np.ones((len(vp), len(vp)))
    for i, (sg, ag) in enumerate(vp):
        for j, (so, ao) in enumerate(vp):
            for m in range(len(p)):
                O[i, j] *= p[m] if psi[sg, ag, m] == psi[so, ao, m] else 1 - p[m]
    return O / O.sum(1, keepdims=True) if normalized else O
