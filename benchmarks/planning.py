"""Planning benchmark: soft_policy + occupancy on random sparse MDPs.

Prints one JSON object per line.  For each S in (100, 1000, 10000), A = 4 actions and 4
random next states per (s, a), the transitions are a sparse COO tensor (never densified:
``max_rss_mb`` shows it), and we time, as the median of a few repeats after one warm-up:

* finite horizon H = 50 (gamma = 1): :func:`rimeo_ppl.soft_bellman` then
  :func:`rimeo_ppl.occupancy`;
* infinite horizon (gamma = 0.95): the same (soft policy iteration, sparse linear solves).

If the optional ``imitation`` package is importable, its
``mce_partition_fh`` + ``mce_occupancy_measures`` are timed on the same finite-horizon MDP
(state-only reward, dense transitions as that API requires) and the ratio is printed, with
the largest policy difference as a cross-check.

    .venv/bin/python benchmarks/planning.py            # full run
    .venv/bin/python benchmarks/planning.py --quick    # S in (100, 1000), 2 repeats
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import sys
import time
import types

import numpy as np
import torch

from rimeo_ppl.mdp import DTYPE, TabularMDP
from rimeo_ppl.planning import occupancy, soft_bellman

TARGET_S = 10_000
TARGET_SECONDS = 2.0


def random_sparse_mdp(S: int, A: int = 4, branching: int = 4, K: int = 8,
                      horizon: int | None = 50, discount: float = 1.0, seed: int = 0):
    """A random MDP with ``branching`` next states per (s, a) (sparse COO transitions) and
    state-only reward features ``phi[s, a] = psi[s]``.  Returns ``(mdp, psi)``."""
    g = torch.Generator().manual_seed(seed)
    rows = torch.arange(S).repeat_interleave(A * branching)
    acts = torch.arange(A).repeat_interleave(branching).repeat(S)
    nxt = torch.randint(0, S, (S * A * branching,), generator=g)
    p = torch.rand(S * A, branching, generator=g, dtype=DTYPE) + 0.05
    p = (p / p.sum(1, keepdim=True)).reshape(-1)
    T = torch.sparse_coo_tensor(torch.stack([rows, acts, nxt]), p, (S, A, S),
                                check_invariants=False).coalesce()
    psi = torch.rand(S, K, generator=g, dtype=DTYPE)
    phi = psi[:, None, :].expand(S, A, K).contiguous()
    p0 = torch.full((S,), 1.0 / S, dtype=DTYPE)
    return TabularMDP(T, phi, p0, discount, horizon), psi


def _time(fn, repeats: int):
    fn()  # warm-up (imports, allocator)
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_rimeo(mdp: TabularMDP, theta: torch.Tensor, repeats: int) -> dict:
    t_soft, all_soft, sol = _time(lambda: soft_bellman(mdp, theta), repeats)
    t_occ, all_occ, rho = _time(lambda: occupancy(mdp, sol.policy), repeats)
    g, H = mdp.discount, mdp.horizon
    mass = (H if g == 1 else (1 - g ** H) / (1 - g)) if H is not None else 1 / (1 - g)
    return {
        "soft_policy_s": t_soft,
        "occupancy_s": t_occ,
        "total_s": t_soft + t_occ,
        "soft_policy_all_s": [round(x, 5) for x in all_soft],
        "occupancy_all_s": [round(x, 5) for x in all_occ],
        "policy_iterations": sol.iterations,
        "occupancy_mass_error": abs(float(rho.sum()) - mass),
        "_policy": sol.policy,
        "_rho": rho,
    }


def bench_imitation(mce, mdp: TabularMDP, psi: torch.Tensor, theta: torch.Tensor,
                    repeats: int, ours: dict) -> dict:
    """Time imitation's finite-horizon MCE planner + occupancy on the same MDP."""
    S, A = mdp.num_states, mdp.num_actions
    T = mdp.dense_transitions().numpy()  # imitation needs a dense [S, A, S] array
    reward = (psi @ theta).numpy()
    env = types.SimpleNamespace(  # the attributes these two functions read
        horizon=mdp.horizon, n_states=S, state_dim=S, n_actions=A, action_dim=A,
        transition_matrix=T, reward_matrix=reward,
        initial_state_dist=mdp.initial.numpy())

    def plan():
        return mce.mce_partition_fh(env, reward=reward, discount=mdp.discount)

    t_plan, _, (_, _, pi) = _time(plan, repeats)
    t_occ, _, (D, _) = _time(lambda: mce.mce_occupancy_measures(
        env, reward=reward, pi=pi, discount=mdp.discount), repeats)
    visits = ours["_rho"].sum(-1).numpy()
    g = mdp.discount
    ref_visits = sum(g ** t * D[t] for t in range(mdp.horizon))
    total = t_plan + t_occ
    return {
        "imitation_partition_s": t_plan,
        "imitation_occupancy_s": t_occ,
        "imitation_total_s": total,
        "ratio_imitation_over_rimeo": total / ours["total_s"],
        "max_abs_policy_diff": float(np.abs(pi - ours["_policy"].numpy()).max()),
        "max_abs_state_visit_diff": float(np.abs(ref_visits - visits).max()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="S in (100, 1000), 2 repeats")
    ap.add_argument("--sizes", type=int, nargs="*", default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--discount-infinite", type=float, default=0.95)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--imitation-max-gb", type=float, default=4.0,
                    help="skip imitation when its dense [S, A, S] array exceeds this")
    args = ap.parse_args(argv)
    sizes = args.sizes or ([100, 1000] if args.quick else [100, 1000, 10_000])
    repeats = args.repeats or (2 if args.quick else 5)
    torch.set_num_threads(args.threads)
    try:
        from imitation.algorithms import mce_irl as mce
    except Exception as exc:  # optional extra: `pip install -e .[peers]`
        mce = None
        print(json.dumps({"bench": "imitation", "available": False,
                          "reason": f"{type(exc).__name__}: {exc}"}), flush=True)
    print(json.dumps({"bench": "env", "python": platform.python_version(),
                      "torch": torch.__version__, "threads": torch.get_num_threads(),
                      "repeats": repeats, "quick": args.quick}), flush=True)
    A, branching, K = 4, 4, 8
    theta = torch.as_tensor(np.random.default_rng(1).normal(size=K), dtype=DTYPE)
    for S in sizes:
        for horizon, gamma in ((args.horizon, 1.0), (None, args.discount_infinite)):
            t0 = time.perf_counter()
            mdp, psi = random_sparse_mdp(S, A, branching, K, horizon, gamma, seed=S)
            build = time.perf_counter() - t0
            res = bench_rimeo(mdp, theta, repeats)
            row = {"bench": "soft_policy+occupancy", "S": S, "A": A, "branching": branching,
                   "horizon": horizon, "discount": gamma, "sparse": mdp.is_sparse,
                   "build_s": build}
            row.update({k: v for k, v in res.items() if not k.startswith("_")})
            if S == TARGET_S:
                row["target_s"] = TARGET_SECONDS
                row["meets_target"] = res["total_s"] < TARGET_SECONDS
            row["max_rss_mb"] = _max_rss_mb()
            if mce is not None and horizon is not None:
                gb = S * A * S * 8 / 2 ** 30
                if gb > args.imitation_max_gb:
                    row["imitation"] = f"skipped: dense transitions need {gb:.1f} GiB"
                else:
                    try:
                        row.update(bench_imitation(mce, mdp, psi, theta, repeats, res))
                    except Exception as exc:  # report, keep benchmarking
                        row["imitation"] = f"failed: {type(exc).__name__}: {exc}"
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
