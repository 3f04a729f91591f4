"""How randomness is passed: one ``seed`` argument, never the global generators.

Every function of the library that draws random numbers takes ``seed``, which is

* an ``int``: a fresh local generator seeded with it (reproducible);
* a ``torch.Generator``: used as is (its state advances; successive calls differ);
* ``None``: a fresh local generator seeded from the operating system's entropy.

The caller's global torch, numpy, Pyro and ``random`` streams are never read or reset.
Learners take an ``int`` seed only, because a resumed learner must replay exactly.
"""

from __future__ import annotations

import secrets
import threading
from contextlib import contextmanager

import torch

from .validate import check_seed

__all__ = ["Seed", "as_generator", "draw_seed", "inverse_cdf", "pyro_random_state"]

Seed = int | torch.Generator | None


def as_generator(seed: Seed = None) -> torch.Generator:
    """A ``torch.Generator`` for ``seed`` (module docs)."""
    check_seed(seed)
    if isinstance(seed, torch.Generator):
        return seed
    value = secrets.randbits(63) if seed is None else int(seed)
    return torch.Generator().manual_seed(value)


def draw_seed(seed: Seed = None) -> int:
    """An ``int`` seed derived from ``seed`` (for libraries with their own generators)."""
    check_seed(seed)
    if seed is None:
        return secrets.randbits(63)
    if isinstance(seed, torch.Generator):
        return int(torch.randint(0, 2**62, (1,), generator=seed))
    return int(seed)


_PYRO_LOCK = threading.RLock()


@contextmanager
def pyro_random_state(seed: Seed = None):
    """Run Pyro inference reproducibly without touching the caller's generators.

    Pyro draws from torch's global generator and keeps its handler stack in a global list,
    so the library's Pyro runs hold one process-wide lock (two threads run them one after
    the other), run inside ``torch.random.fork_rng`` seeded from ``seed`` (the caller's
    generator state is restored on exit), and leave no handler on Pyro's stack even when
    they fail.  Other code using the global torch generator *concurrently* from another
    thread shares that fork while it lasts.
    """
    from pyro.poutine.runtime import _PYRO_STACK

    with _PYRO_LOCK, torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(draw_seed(seed))  # the CPU one only
        depth = len(_PYRO_STACK)
        try:
            yield
        finally:
            del _PYRO_STACK[depth:]


def inverse_cdf(weights: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Inverse-CDF draws: per row of non-negative ``weights`` ``[n, P]`` (some positive),
    the index of each uniform of ``u`` ``[n, D]``, ``[n, D]``; never a zero-weight entry."""
    cdf = weights.cumsum(-1)
    total = cdf[:, -1:].contiguous()
    idx = torch.searchsorted(cdf, u * total, right=True)
    return torch.minimum(idx, torch.searchsorted(cdf, total, right=False))
