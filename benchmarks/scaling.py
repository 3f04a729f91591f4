"""How a robust session's cost grows with the MDP and with the data (issue 9).

A family of N x N gridworlds: 4 actions with 10% slip to each other direction (walls keep
the agent in place), K = 4 reward features (goal cell, two random binary terrain features,
a per-step cost), ``--random-features`` (R, default 4) random binary observation features
plus a binary identity code of the pair index (M = R + ceil(log2 P)), true reliability 0.9
(random features) and 0.97 (code bits).  ``--obs-features M`` adds features up to M (true
reliability 0.9): ``--obs-kind random`` more random ones (every pair its own vector: no
exact normalizer is cheap beyond M ~ 26), ``structured`` the kinds real sensors give --
an action one-hot (4), wall flags (4), copies of the random features, then constant
features.  The expert is the soft-optimal policy for a fixed theta; each session is 10
noisy trajectories x 20 steps drawn with :class:`~rimeo_ppl.models.observation.FeatureNoise`.

Each (size, method) runs in a fresh process and prints one JSON line:
median seconds per session over ``--sessions`` sessions, of which ``normalizer_s`` in
:func:`~rimeo_ppl.models.observation.log_normalizer` (the cost the normalizer adds), and
the peak RSS of the process.  A session that stops (no exact normalizer within its limits)
reports its ``error``.  ``maxent_irl`` is timed on the ground-truth trajectories of the
same data, in the same process as RIMEO's run (the ratio is the target: RIMEO at most 5x
``maxent_irl``).

    python benchmarks/scaling.py                    # the size family, N = 5 .. 256
    python benchmarks/scaling.py --sizes 64,256 --methods maxent_irl,rimeo \
        --obs-features 30,40 --obs-kind structured  # many observation features
    python benchmarks/scaling.py --data             # data growth at P = 400
    python benchmarks/scaling.py --loaded           # the caller's threads vs the learners'
                                                    # default (1), next to one busy process
    python benchmarks/scaling.py --sizes 5,10 --methods rimeo   # a quick look
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import resource
import statistics
import sys
import time

SIZES = (5, 10, 16, 24, 32, 45, 64, 128, 256)
METHODS = ("rimeo", "rifom", "rimeo-bayes")
MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))  # N, E, S, W


def gridworld(n: int, seed: int = 0, random_features: int = 4, obs_features: int = 0,
              obs_kind: str = "random"):
    """The N x N gridworld MDP (sparse transitions), its expert policy and true P(psi)."""
    import warnings

    import numpy as np
    import torch

    from rimeo_ppl.mdp import TabularMDP

    rng = np.random.default_rng(seed)
    S, A = n * n, 4
    r, c = np.divmod(np.arange(S), n)
    idx, vals = [], []
    for a in range(A):
        for b in range(A):
            w = 0.9 if a == b else 0.1 / 3
            dr, dc = MOVES[b]
            rr, cc = np.clip(r + dr, 0, n - 1), np.clip(c + dc, 0, n - 1)
            idx.append(np.stack([np.arange(S), np.full(S, a), rr * n + cc]))
            vals.append(np.full(S, w))
    idx, vals = np.concatenate(idx, 1), np.concatenate(vals)
    with warnings.catch_warnings():  # (torch's note on sparse invariant checks)
        warnings.simplefilter("ignore", UserWarning)
        T = torch.sparse_coo_tensor(torch.as_tensor(idx), torch.as_tensor(vals), (S, A, S)
                                    ).coalesce()
    phi = np.zeros((S, A, 4))
    phi[S - 1, :, 0] = 1.0  # the goal corner
    terrain = rng.random((S, 2)) < 0.3
    phi[:, :, 1:3] = terrain[:, None, :]
    phi[:, :, 3] = 1.0
    P = S * A
    bits = max(1, math.ceil(math.log2(P)))
    code = (np.arange(P)[:, None] >> np.arange(bits)) & 1
    rnd = rng.random((P, random_features)) < 0.5
    extra = max(0, obs_features - random_features - bits)
    if obs_kind == "random":
        more = rng.random((P, extra)) < 0.5
    else:  # functions of a few features, copies, constants
        i = np.arange(P)
        a, rr, cc = i % A, i // A // n, i // A % n
        pool = [a == k for k in range(A)] + [rr == 0, rr == n - 1, cc == 0, cc == n - 1]
        pool += [rnd[:, k] for k in range(random_features)]
        pool += [np.zeros(P, bool)] * max(0, extra - len(pool))
        more = np.stack(pool[:extra], 1) if extra else np.zeros((P, 0), bool)
    psi = np.concatenate([rnd, code, more], 1).astype(float).reshape(S, A, -1)
    mdp = TabularMDP(T, phi, np.full(S, 1.0 / S), 0.95, obs_features=psi)
    theta = torch.tensor([5.0, -1.0, -0.5, -0.2], dtype=torch.float64)
    rel = torch.tensor([0.9] * random_features + [0.97] * bits + [0.9] * extra,
                       dtype=torch.float64)
    return mdp, theta, rel


def sessions(mdp, theta, rel, num_sessions, num_trajectories, length, seed=0):
    """Noisy sessions and their ground truth, from the expert's finite-horizon policy."""
    import torch

    from rimeo_ppl.data import NoisyTrajectory, observed_batch
    from rimeo_ppl.models.observation import FeatureNoise
    from rimeo_ppl.planning import soft_policy

    gen = torch.Generator().manual_seed(seed)
    policy = soft_policy(mdp.with_horizon(length), theta)
    model = FeatureNoise(None, rel)
    out = []
    for _ in range(num_sessions):
        truth = mdp.rollout(policy, num_trajectories, length, seed=gen)
        batch = observed_batch(mdp, truth)
        g = batch.pairs[batch.mask]
        o = model.sample(mdp, g, gen)
        psi = model.features(mdp)  # the kernel of each (o, g) step, O(n M) memory
        c = torch.where(psi[o] == psi[g], rel.log(), torch.log1p(-rel)).sum(-1).exp()
        vp = mdp.valid_pairs
        noisy = [NoisyTrajectory(vp[o[k * length:(k + 1) * length], 0],
                                 vp[o[k * length:(k + 1) * length], 1],
                                 c[k * length:(k + 1) * length])
                 for k in range(num_trajectories)]
        out.append((noisy, truth))
    return out


def _run(args) -> dict:
    """One (size, method) measurement, in this (fresh) process.  ``threads``: the learners'
    option (1, their default, or None: the process's torch setting, all cores here)."""
    n, method, num_sessions, num_traj, length, threads, obs = args
    import torch

    torch.set_num_threads((os.cpu_count() or 1) if threads is None else 1)
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])  # one-time import cost
    from rimeo_ppl.irl import maxent_irl
    from rimeo_ppl.learners import make_learner

    spent = _time_normalizer()
    mdp, theta, rel = gridworld(n, **obs)
    data = sessions(mdp, theta, rel, num_sessions, num_traj, length)
    out = {"bench": "scaling", "N": n, "S": mdp.num_states, "pairs": mdp.num_pairs,
           "M": mdp.num_obs_features, "obs_kind": obs["obs_kind"],
           "nnz_T": int(mdp._T_flat._nnz()), "method": method,
           "trajectories": num_traj, "length": length,
           "threads": "caller" if threads is None else threads,
           "torch_threads": torch.get_num_threads(), "load_average": os.getloadavg()[0]}
    if method == "maxent_irl":
        pmdp = mdp.with_horizon(length)
        secs = []
        for _, truth in data:
            t0 = time.perf_counter()
            res = maxent_irl(pmdp, truth, l2=0.05)
            secs.append(time.perf_counter() - t0)
        out["converged"] = bool(res.converged)
    else:
        from rimeo_ppl.errors import RimeoError
        from rimeo_ppl.models import observation

        if hasattr(observation, "normalizer_plan"):  # (absent in older trees: baselines)
            plan = observation.normalizer_plan(observation.pair_obs_features(mdp), rel)
            out["normalizer_plan"] = {"method": plan.method, "est_s": round(plan.seconds, 3),
                                      "est_mib": round(plan.bytes / 2**20, 1),
                                      "fits": plan.fits}
        learner = make_learner(method, mdp, seed=0, horizon=length, threads=threads)
        secs, norm = [], []
        for noisy, _ in data:
            spent[0] = 0.0
            t0 = time.perf_counter()
            try:
                secs.append(learner.session(noisy).seconds)
            except RimeoError as err:  # stopped with a message, before the work
                out["error"] = str(err)
                out["seconds_to_error"] = round(time.perf_counter() - t0, 3)
                break
            norm.append(spent[0])
        if not secs:
            out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            return out
        res = learner.history[-1]
        out["diagnostics"] = {k: v for k, v in res.diagnostics.items()
                              if isinstance(v, int | float | bool)}
        out["normalizer_s"] = statistics.median(norm)
        out["normalizer_sessions_s"] = [round(s, 4) for s in norm]
    out["s_per_session"] = statistics.median(secs)
    out["sessions_s"] = [round(s, 4) for s in secs]
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _time_normalizer() -> list[float]:
    """Seconds spent in ``log_normalizer`` (all callers), accumulated into the list."""
    from rimeo_ppl.inference import em
    from rimeo_ppl.models import observation

    spent = [0.0]
    inner = observation.log_normalizer

    def timed(*a, **k):
        t0 = time.perf_counter()
        try:
            return inner(*a, **k)
        finally:
            spent[0] += time.perf_counter() - t0

    observation.log_normalizer = em.log_normalizer = timed
    return spent


def _fresh(args) -> dict:
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(_run, (args,))


def _busy(stop):  # a competing process: one core of pure Python work
    x = 0
    while not stop.is_set():
        x = (x * 31 + 7) % 1_000_003


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)), help="grid sides N")
    ap.add_argument("--methods", default=",".join(("maxent_irl",) + METHODS))
    ap.add_argument("--sessions", type=int, default=3)
    ap.add_argument("--random-features", type=int, default=4)
    ap.add_argument("--obs-features", default="0",
                    help="total observation features M, comma-separated (0: R + code bits)")
    ap.add_argument("--obs-kind", choices=("random", "structured"), default="random")
    ap.add_argument("--data", action="store_true", help="data growth at N = 10 (P = 400)")
    ap.add_argument("--loaded", action="store_true",
                    help="default threads vs 1 thread next to one busy process")
    args = ap.parse_args(argv)
    obs = [{"random_features": args.random_features, "obs_features": int(m),
            "obs_kind": args.obs_kind} for m in args.obs_features.split(",")]
    if args.data:
        cases = [(10, m, args.sessions, nt, L, 1, obs[0]) for nt, L in
                 ((2, 20), (20, 20), (200, 20), (2000, 20), (10, 400)) for m in ("rimeo",)]
    elif args.loaded:
        cases = [(n, "rimeo", args.sessions, 10, 20, t, obs[0]) for n in (16, 64) for t in
                 (None, 1)]
    else:
        cases = [(int(n), m, args.sessions, 10, 20, 1, o) for n in args.sizes.split(",")
                 for o in obs for m in args.methods.split(",")]
    stop = None
    if args.loaded:
        stop = mp.get_context("spawn").Event()
        busy = mp.get_context("spawn").Process(target=_busy, args=(stop,), daemon=True)
        busy.start()
    rows = []
    try:
        for case in cases:
            row = _fresh(case)
            if args.loaded:
                row["loaded"] = True
            rows.append(row)
            print(json.dumps(row), flush=True)
    finally:
        if stop is not None:
            stop.set()
    by = {(r["pairs"], r["M"], r["method"]): r["s_per_session"] for r in rows
          if "s_per_session" in r}
    for (P, M, m), s in sorted(by.items()):
        if m != "maxent_irl" and (P, M, "maxent_irl") in by:
            print(json.dumps({"bench": "ratio_to_maxent_irl", "pairs": P, "M": M,
                              "method": m, "ratio": s / by[(P, M, "maxent_irl")]}))
    for m in METHODS:
        pts = sorted((P, s) for (P, M, mm), s in by.items() if mm == m and P >= 1024
                     and M == min(k[1] for k in by if k[0] == P))
        if len(pts) >= 2 and pts[0][0] < pts[-1][0]:
            (p0, s0), (p1, s1) = pts[0], pts[-1]
            print(json.dumps({"bench": "growth_exponent", "method": m, "from_pairs": p0,
                              "to_pairs": p1, "exponent": math.log(s1 / s0) / math.log(p1 / p0)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
