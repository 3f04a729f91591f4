"""Benchmark: the exact ground-truth posterior vs Pyro's infer_discrete (one posterior draw).

For an onion-sized (~50 valid pairs) and a patrol-sized (~500 pairs) random sparse MDP with
a FeatureNoise observation model (Eq. 6; reliability 0.7 on some features, 1 on the
others, as in the paper's Figs. 3-4), 100 observed trajectories of length 20 are drawn,
then timed (minimum over ``--repeats``; medians printed too):

* ``exact_ms``: :func:`~rimeo_ppl.inference.posterior.posterior_from_hmm` (forward-backward,
  marginals) plus the exact Eq. 9 feature expectations;
* ``end_to_end_ms``: the same through :func:`ground_truth_posterior` from the raw
  trajectories (validation and the pair-HMM build included);
* ``filter_ms`` / ``ffbs_draw_ms``: the forward filter alone, one FFBS draw;
* ``infer_discrete_draw_ms``: one posterior draw of the same data by
  :func:`rimeo_ppl.inference.mcmc.draw_ground_truth` (Pyro's ``infer_discrete`` on the
  enumerated program, dense ``[T, P, P]`` chain).

``--extreme`` adds the extreme-evidence section (``"benchmark": "posterior-extreme"``):
confidence evidence (``ConfidenceEvidence``) with scale 0.05 and 0.01, reliabilities
clipped to [1e-4, 1 - 1e-4] and confidences uniform in [0.02, 1] (far from the kernel):
``exact_ms``, the fraction of trajectories the exactness bound sends to log-space
messages, and ``log_path_ratio``: the cost of a batch forced entirely through the log
path over the same batch in probability space (``common_ms``, scale 0.5, scores drawn as
noisy kernel readings).

Run: ``.venv/bin/python benchmarks/posterior.py [--threads 1] [--length 100] [--extreme]``
(JSON lines).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np
import pyro
import torch

import rimeo_ppl.inference.forward_backward as fb
from rimeo_ppl.data import NoisyTrajectory, Trajectory, observed_batch
from rimeo_ppl.inference.forward_backward import forward_filter
from rimeo_ppl.inference.mcmc import draw_ground_truth
from rimeo_ppl.inference.posterior import ground_truth_posterior, posterior_from_hmm
from rimeo_ppl.mdp import TabularMDP
from rimeo_ppl.models.observation import ConfidenceEvidence, FeatureNoise
from rimeo_ppl.models.pair_hmm import pair_hmm
from rimeo_ppl.planning import soft_policy

CASES = {
    # name: states, actions, allowed fraction, next states per (s, a), K, reliability
    "onion": dict(S=22, A=5, allowed=0.45, succ=2, K=11, rel=[0.7, 0.7, 0.7, 1, 1, 1, 1, 1]),
    "patrol": dict(S=124, A=4, allowed=1.0, succ=2, K=6, rel=[0.7, 0.7, 1, 1]),
}


def random_sparse_mdp(S, A, allowed, succ, K, M, seed):
    rng = np.random.default_rng(seed)
    allow = rng.random((S, A)) < allowed
    allow[np.arange(S), rng.integers(A, size=S)] = True
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            nxt = rng.choice(S, size=succ, replace=False)
            T[s, a, nxt[0]] = 0.95  # intended outcome, else a random slip
            T[s, a, nxt[1:]] = 0.05 / (succ - 1)
    phi = (rng.random((S, A, K)) < 0.3).astype(float)
    psi = (rng.random((S, A, M)) < 0.5).astype(float)
    return TabularMDP(T, phi, np.full(S, 1.0 / S), 0.95, obs_features=psi, allowed=allow)


def simulate(mdp, policy, obs, N, L, seed):
    g = torch.Generator().manual_seed(seed)
    truth = mdp.rollout(policy, N, L, seed=g)
    out = []
    for tr in truth:
        o = obs.sample(mdp, mdp.pair_index[tr.states, tr.actions], g)
        pr = mdp.valid_pairs[o]
        out.append(Trajectory(pr[:, 0], pr[:, 1]))
    return out


def timed(fn, repeats):
    """``(result, min ms, median ms)`` over ``repeats`` calls."""
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, 1e3 * min(times), 1e3 * statistics.median(times)


def run_case(name, cfg, N, L, repeats, id_repeats, seed):
    mdp = random_sparse_mdp(cfg["S"], cfg["A"], cfg["allowed"], cfg["succ"], cfg["K"],
                            len(cfg["rel"]), seed)
    theta = torch.randn(cfg["K"], generator=torch.Generator().manual_seed(seed),
                        dtype=torch.float64)
    policy = soft_policy(mdp, theta)
    obs = FeatureNoise(reliability=cfg["rel"])
    trajs = simulate(mdp, policy, obs, N, L, seed)
    hmm = pair_hmm(mdp, policy, obs)
    batch = observed_batch(mdp, trajs)
    S, A = mdp.num_states, mdp.num_actions

    def exact():
        post = posterior_from_hmm(hmm, batch)
        return post, post.feature_expectations()

    def end_to_end():
        post = ground_truth_posterior(mdp, policy, obs, trajs)
        return post, post.feature_expectations()

    exact()  # warm-up
    (post, fe), exact_ms, exact_med = timed(exact, repeats)
    _, e2e_ms, e2e_med = timed(end_to_end, repeats)
    _, filter_ms, _ = timed(lambda: forward_filter(hmm, batch), repeats)
    gen = torch.Generator().manual_seed(seed)
    _, ffbs_ms, _ = timed(lambda: post.sample(1, gen), repeats)
    rec = {
        "benchmark": "posterior", "case": name, "states": S, "actions": A,
        "pairs": mdp.num_pairs, "trajectories": N, "length": L,
        "nnz_T_over_pairs": hmm.transitions.nnz, "sparse_operator": hmm.transitions.sparse,
        "exact_ms": round(exact_ms, 3), "exact_median_ms": round(exact_med, 3),
        "end_to_end_ms": round(e2e_ms, 3), "end_to_end_median_ms": round(e2e_med, 3),
        "filter_ms": round(filter_ms, 3), "ffbs_draw_ms": round(ffbs_ms, 3),
    }
    # Pyro infer_discrete, one posterior draw of the same data (same pair-HMM tensors).
    draw_ground_truth(hmm, batch, seed=0)  # warm-up
    draw, id_ms, id_med = timed(lambda: draw_ground_truth(hmm, batch, seed=0).pairs[0],
                                id_repeats)
    # sanity: the draw is a possible ground truth under the exact posterior
    ok = bool(torch.all(post.pair_marginals.gather(2, draw.clamp_min(0).unsqueeze(-1))[
        batch.mask] > 0))
    rec.update({
        "infer_discrete_draw_ms": round(id_ms, 1),
        "infer_discrete_draw_median_ms": round(id_med, 1),
        "infer_discrete_draw_has_positive_posterior": ok,
        "speedup_vs_infer_discrete": round(id_ms / exact_ms, 1),
        "end_to_end_speedup_vs_infer_discrete": round(id_ms / e2e_ms, 1),
        "ffbs_speedup_vs_infer_discrete": round(id_ms / ffbs_ms, 1),
        "target_speedup": 20, "meets_speedup": id_ms / exact_ms >= 20,
        "feature_expectation_mean": [round(float(x), 6) for x in fe.mean],
        "threads": torch.get_num_threads(), "torch": torch.__version__,
        "pyro": pyro.__version__, "cpu": platform.processor() or platform.machine(),
        "load_average_1min": round(os.getloadavg()[0], 2),
    })
    if name == "patrol":
        rec["target_exact_ms"] = 50
        rec["meets_exact_ms"] = exact_ms < 50
        rec["end_to_end_meets_exact_ms"] = e2e_ms < 50
    return rec


def with_scores(mdp, trajs, rel, mode, seed):
    """Confidence scores: noisy readings of the observed pair's own kernel (``common``) or
    uniform in [0.02, 1] (``far``)."""
    rng = np.random.default_rng(seed)
    out = []
    for tr in trajs:
        L = len(tr)
        if mode == "far":
            c = rng.uniform(0.02, 1.0, L)
        else:
            c = np.exp(np.minimum(np.log(np.prod(rel)) + 0.5 * rng.normal(size=L), 0.0))
        out.append(NoisyTrajectory(tr.states, tr.actions, c))
    return out


def run_extreme(name, cfg, N, L, repeats, seed):
    mdp = random_sparse_mdp(cfg["S"], cfg["A"], cfg["allowed"], cfg["succ"], cfg["K"],
                            len(cfg["rel"]), seed)
    theta = torch.randn(cfg["K"], generator=torch.Generator().manual_seed(seed),
                        dtype=torch.float64)
    policy = soft_policy(mdp, theta)
    rel = np.clip(cfg["rel"], 1e-4, 1 - 1e-4)
    base = FeatureNoise(reliability=rel)
    trajs = simulate(mdp, policy, base, N, L, seed)

    def posterior(obs, data):
        hmm = pair_hmm(mdp, policy, obs)
        batch = observed_batch(mdp, data)
        fn = lambda: posterior_from_hmm(hmm, batch)  # noqa: E731
        fn()
        post, ms, _ = timed(fn, repeats)
        return post, ms

    common = with_scores(mdp, trajs, rel, "common", seed)
    post, common_ms = posterior(ConfidenceEvidence(base, 0.5), common)
    tol = fb.EXACT_TOL
    try:  # the same batch with every trajectory through the log-space path
        fb.EXACT_TOL = 0.0
        _, forced_ms = posterior(ConfidenceEvidence(base, 0.5), common)
    finally:
        fb.EXACT_TOL = tol
    base_rec = {"benchmark": "posterior-extreme", "case": name, "pairs": mdp.num_pairs,
                "trajectories": N, "length": L, "common_ms": round(common_ms, 3),
                "common_log_fraction": post.filtering.log_columns.numel() / N,
                "all_log_path_ms": round(forced_ms, 3),
                "log_path_ratio": round(forced_ms / common_ms, 2), "target_log_path_ratio": 5,
                "load_average_1min": round(os.getloadavg()[0], 2)}
    far = with_scores(mdp, trajs, rel, "far", seed)
    for scale in (0.05, 0.01):
        post, ms = posterior(ConfidenceEvidence(base, scale), far)
        in_log = torch.zeros(N, dtype=torch.bool)
        in_log[post.filtering.log_columns] = True
        yield {**base_rec, "scale": scale, "exact_ms": round(ms, 3),
               "log_fraction": round(float(in_log.double().mean()), 3),
               "finite": bool(torch.isfinite(post.log_likelihood).all()
                              and not torch.isnan(post.pair_marginals).any())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--trajectories", type=int, default=100)
    ap.add_argument("--length", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--infer-discrete-repeats", type=int, default=3)
    ap.add_argument("--cases", nargs="*", default=list(CASES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--extreme", action="store_true", help="the extreme-evidence section")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.extreme:
        for name in args.cases:
            for rec in run_extreme(name, CASES[name], args.trajectories, args.length,
                                   args.repeats, args.seed):
                print(json.dumps(rec), flush=True)
        return
    for name in args.cases:
        rec = run_case(name, CASES[name], args.trajectories, args.length, args.repeats,
                       args.infer_discrete_repeats, args.seed)
        print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()
