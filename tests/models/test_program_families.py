"""The Pyro program with every observation family (``obs_model=``) against brute-force
enumeration over the ground-truth sequences of a tiny MDP: the marginal log-likelihood of
the enumerated program (TraceEnum_ELBO), of the DiscreteHMM program, and the MAP ground
truth of ``infer_discrete`` (temperature 0)."""

from __future__ import annotations

import itertools

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch
from conftest import make_random_mdp
from pyro import poutine
from pyro.infer import TraceEnum_ELBO, infer_discrete

from rimeo_ppl.data import NoisyTrajectory, observed_batch
from rimeo_ppl.mdp import MDPValidationError
from rimeo_ppl.models.families import (
    AsymmetricFeatureNoise,
    CalibratedConfidence,
    Eq6,
    PairConfusion,
)
from rimeo_ppl.models.observation import pair_obs_features
from rimeo_ppl.models.program import prior_predictive, rimeo_marginal_model, rimeo_model
from rimeo_ppl.planning import soft_policy

D = torch.float64
THETA = torch.tensor([0.7, -0.4], dtype=D)


@pytest.fixture(scope="module")
def tiny():
    mdp = make_random_mdp(3, 2, 2, horizon=None, seed=3, M=2, disallow=0.0)
    P = mdp.num_pairs
    rng = np.random.default_rng(1)
    pairs = [rng.integers(0, P, L) for L in (3, 2, 3)]
    vp = mdp.valid_pairs
    obs = [NoisyTrajectory(vp[torch.as_tensor(p), 0], vp[torch.as_tensor(p), 1],
                           torch.as_tensor(rng.uniform(0.05, 0.95, len(p)), dtype=D))
           for p in pairs]
    return mdp, observed_batch(mdp, obs)


def _families(mdp, batch):
    psi = pair_obs_features(mdp)
    rel = torch.tensor([0.8, 0.65], dtype=D)
    asym = AsymmetricFeatureNoise(psi, [0.85, 0.7], [0.1, 0.3])
    confusion = PairConfusion(asym)  # with learned corrections
    P = mdp.num_pairs
    w = torch.full((*batch.pairs.shape, P), 1.0 / P, dtype=D) * batch.mask[..., None]
    confusion = confusion.m_step(mdp, confusion.statistics(mdp, w, batch),
                                 torch.tensor(1.0, dtype=D))
    return {"eq6": Eq6(psi, rel), "eq6-raw": Eq6(psi, rel, normalized=False),
            "asymmetric": asym, "confusion": confusion,
            "calibrated": CalibratedConfidence(asym, (3.0, 1.2), (1.1, 2.0))}


def _enumerate(mdp, policy, model, batch):
    """``log P(xi_o)`` per trajectory and the MAP ground truth, over all sequences."""
    T, p0, pol = mdp.transitions.numpy(), mdp.initial.numpy(), policy.numpy()
    vp = mdp.valid_pairs.tolist()
    E = model.log_prob(mdp, batch.pairs, batch.confidence).detach().numpy()  # [N, T, P]
    out, best = [], []
    for n in range(batch.num_trajectories):
        L = int(batch.lengths[n])
        logs, seqs = [], []
        for seq in itertools.product(range(len(vp)), repeat=L):
            s, a = vp[seq[0]]
            lp = np.log(p0[s] * pol[s, a]) + E[n, 0, seq[0]]
            for t in range(1, L):
                s2, a2 = vp[seq[t]]
                lp += np.log(T[s, a, s2] * pol[s2, a2]) + E[n, t, seq[t]]
                s, a = s2, a2
            logs.append(lp)
            seqs.append(seq)
        logs = np.array(logs)
        out.append(np.logaddexp.reduce(logs))
        best.append(seqs[int(logs.argmax())])
    return np.array(out), best


def _empty_guide(*args, **kwargs):
    pass


@pytest.mark.parametrize("name", ["eq6", "eq6-raw", "asymmetric", "confusion", "calibrated"])
def test_every_family_conditions_the_program(tiny, name):
    mdp, batch = tiny
    model = _families(mdp, batch)[name]
    policy = soft_policy(mdp, THETA)
    want, best = _enumerate(mdp, policy, model, batch)
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    got = -elbo.loss(rimeo_model, _empty_guide, mdp, batch, theta=THETA, obs_model=model)
    assert got == pytest.approx(want.sum(), abs=1e-10)
    tr = poutine.trace(rimeo_marginal_model).get_trace(mdp, batch, theta=THETA,
                                                       obs_model=model)
    assert float(tr.log_prob_sum()) == pytest.approx(want.sum(), abs=1e-10)
    # infer_discrete at temperature 0: the jointly most probable ground truth
    with pyro.poutine.block():
        viterbi = poutine.trace(infer_discrete(rimeo_model, first_available_dim=-2,
                                               temperature=0)).get_trace(
            mdp, batch, theta=THETA, obs_model=model)
    g = torch.stack([viterbi.nodes[f"g_{t}"]["value"] for t in range(batch.max_length)], -1)
    for n, seq in enumerate(best):
        assert tuple(g[n, :len(seq)].tolist()) == seq


def test_a_family_prior_is_a_site_and_forward_runs_draw_from_the_family(tiny):
    mdp, batch = tiny
    fams = _families(mdp, batch)
    asym = fams["asymmetric"]
    prior = dist.Beta(torch.full((4,), 2.0, dtype=D), torch.full((4,), 2.0, dtype=D)
                      ).to_event(1)
    tr = poutine.trace(rimeo_marginal_model).get_trace(mdp, batch, theta=THETA,
                                                       obs_model=asym, reliability=prior)
    v = tr.nodes["reliability"]["value"]
    want, _ = _enumerate(mdp, soft_policy(mdp, THETA), asym.with_parameter_vector(v), batch)
    assert float(tr.log_prob_sum() - prior.log_prob(v)) == pytest.approx(want.sum(),
                                                                       abs=1e-10)
    pp = prior_predictive(mdp.with_horizon(2), 3000, 2, theta=THETA,
                          obs_model=fams["confusion"], seed=0)
    g, o = pp.ground_truth_pairs[:, 0], pp.observed_pairs[:, 0]
    O = fams["confusion"].log_matrix(mdp).exp()
    freq = torch.zeros_like(O).index_put((g, o), torch.ones(len(g), dtype=D), accumulate=True)
    n_g = freq.sum(1, keepdim=True)
    seen = n_g[:, 0] > 200
    se = (O * (1 - O) / n_g.clamp_min(1)).sqrt()
    assert bool(((freq / n_g.clamp_min(1) - O).abs() <= 5 * se + 1e-9)[seen].all())
    with pytest.raises(MDPValidationError):
        rimeo_model(mdp, batch, theta=THETA, obs_model=asym, normalized=False)
    with pytest.raises(MDPValidationError):
        rimeo_model(mdp, batch, theta=THETA, obs_model=asym,
                    reliability=torch.full((3,), 0.5, dtype=D))
    with pytest.raises(MDPValidationError):
        rimeo_model(mdp, batch, theta=THETA, obs_model="asymmetric")
