"""Shared test fixtures: seeded random tabular MDPs (dense or sparse) and reward weights.

Use the factories through the session-scoped fixtures (safe with hypothesis ``@given``)::

    def test_something(make_mdp, make_theta):
        mdp = make_mdp(S=4, A=3, K=2, horizon=None, discount=0.9, seed=1)
        theta = make_theta(mdp.num_reward_features, seed=2)

Every factory is a pure function of its arguments (numpy ``default_rng(seed)``), so a
failing case is reproduced from its printed arguments alone.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rimeo_ppl.mdp import DTYPE, TabularMDP


def random_mdp_arrays(S: int = 4, A: int = 3, K: int = 3, *, seed: int = 0,
                      deterministic: bool = False, branching: int | None = None,
                      disallow: float = 0.25, M: int = 0) -> dict:
    """Random MDP arrays (numpy): ``transitions [S, A, S]``, ``reward_features [S, A, K]``,
    ``initial [S]``, ``allowed [S, A]`` and, if ``M > 0``, binary ``obs_features``.

    Args:
        deterministic: one next state per (s, a).
        branching: number of distinct next states per (s, a) (default: all ``S``, with
            Dirichlet weights); ignored when ``deterministic``.
        disallow: probability that an action is disallowed (each state keeps at least one
            allowed action); rows of disallowed actions are left all zero.
        M: number of binary observation features.
    """
    rng = np.random.default_rng(seed)
    allowed = rng.random((S, A)) >= disallow
    allowed[np.arange(S), rng.integers(A, size=S)] = True
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            if not allowed[s, a]:
                continue
            if deterministic:
                T[s, a, rng.integers(S)] = 1.0
            else:
                b = S if branching is None else min(branching, S)
                nxt = rng.choice(S, size=b, replace=False)
                T[s, a, nxt] = rng.dirichlet(np.ones(b))
    out = {
        "transitions": T,
        "reward_features": rng.normal(size=(S, A, K)),
        "initial": rng.dirichlet(np.ones(S)),
        "allowed": allowed,
    }
    if M > 0:
        out["obs_features"] = (rng.random((S, A, M)) < 0.5).astype(float)
    return out


def to_sparse_coo(T: np.ndarray) -> torch.Tensor:
    """A dense ``[S, A, S]`` array as a coalesced sparse COO float64 tensor."""
    return torch.as_tensor(T, dtype=DTYPE).to_sparse().coalesce()


def make_random_mdp(S: int = 4, A: int = 3, K: int = 3, horizon: int | None = 4,
                    discount: float = 0.9, seed: int = 0, *, deterministic: bool = False,
                    branching: int | None = None, disallow: float = 0.25, M: int = 0,
                    sparse: bool = False) -> TabularMDP:
    """A seeded random :class:`TabularMDP` (see :func:`random_mdp_arrays`)."""
    arr = random_mdp_arrays(S, A, K, seed=seed, deterministic=deterministic,
                            branching=branching, disallow=disallow, M=M)
    T = to_sparse_coo(arr["transitions"]) if sparse else arr["transitions"]
    return TabularMDP(T, arr["reward_features"], arr["initial"], discount, horizon,
                      obs_features=arr.get("obs_features"), allowed=arr["allowed"])


def random_theta(K: int, seed: int = 0, scale: float = 1.0, batch: int | None = None
                 ) -> torch.Tensor:
    """Seeded Gaussian reward weights ``[K]`` (or ``[batch, K]``), float64."""
    rng = np.random.default_rng(10_000 + seed)
    shape = (K,) if batch is None else (batch, K)
    return torch.as_tensor(scale * rng.normal(size=shape), dtype=DTYPE)


@pytest.fixture(scope="session")
def make_mdp():
    """Factory fixture: :func:`make_random_mdp`."""
    return make_random_mdp


@pytest.fixture(scope="session")
def make_mdp_arrays():
    """Factory fixture: :func:`random_mdp_arrays`."""
    return random_mdp_arrays


@pytest.fixture(scope="session")
def make_theta():
    """Factory fixture: :func:`random_theta`."""
    return random_theta


@pytest.fixture(scope="session")
def sparse_coo():
    """Helper fixture: :func:`to_sparse_coo`."""
    return to_sparse_coo


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded numpy generator (fresh per test)."""
    return np.random.default_rng(12345)


@pytest.fixture
def torch_gen() -> torch.Generator:
    """A seeded torch generator (fresh per test)."""
    return torch.Generator().manual_seed(12345)
