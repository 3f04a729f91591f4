"""Tests for models/perception.py: the Eq. 6 observation sampler."""

import pytest
import torch
from eq6_reference import brute_obs_matrix

from rimeo_ppl import MDPValidationError, Trajectory
from rimeo_ppl.domains import onion_sorting
from rimeo_ppl.models.observation import FeatureNoise
from rimeo_ppl.models.perception import sample_observations


def test_sampler_reproduces_one_row_of_the_observation_model():
    m = onion_sorting.mdp()
    fm = onion_sorting.factored()
    s = fm.state_index(onion="eye", prediction="bad", ee="eye")
    a = onion_sorting.ACTIONS.index("PlaceInBin")
    g = int(m.pair_index[s, a])
    p = onion_sorting.true_reliability(0.3)
    row = FeatureNoise(reliability=p).log_matrix(m).exp()[g]
    n = 20000
    truth = [Trajectory(torch.full((n,), s), torch.full((n,), a))]
    obs = sample_observations(m, truth, p, torch.Generator().manual_seed(3))[0]
    o = m.pair_index[obs.states, obs.actions]
    freq = torch.bincount(o, minlength=m.num_pairs).double() / n
    sd = (row * (1 - row) / n).sqrt()
    assert ((freq - row).abs() <= 5 * sd + 1e-12).all()
    assert (freq[row == 0] == 0).all()
    assert (row > 0).sum() == 4  # itself, blemish flip, bin/conveyor swap, both
    # Confidence: the Eq. 6 kernel of the observed pair against the true one.
    k = torch.as_tensor(brute_obs_matrix(m, p, normalized=False))
    torch.testing.assert_close(obs.confidence, k[g, o])


def test_sampler_handles_ragged_lengths_and_is_deterministic():
    m = onion_sorting.mdp()
    truth = m.rollout(onion_sorting.expert_policy(), 3, 7, torch.Generator().manual_seed(1))
    truth[1] = Trajectory(truth[1].states[:2], truth[1].actions[:2])
    p = onion_sorting.true_reliability(0.4)
    a = sample_observations(m, truth, p, torch.Generator().manual_seed(5))
    b = sample_observations(m, truth, p, torch.Generator().manual_seed(5))
    assert [len(t) for t in a] == [7, 2, 7]
    assert a == b


def test_impossible_observation_rows_are_reported():
    # Flip every feature with certainty: the only candidate, the bitwise complement of
    # psi(g), is not a valid pair, so the row has no mass.
    m = onion_sorting.mdp()
    truth = m.rollout(onion_sorting.expert_policy(), 1, 2, torch.Generator().manual_seed(1))
    with pytest.raises(MDPValidationError, match="no valid observation"):
        sample_observations(m, truth, torch.zeros(m.num_obs_features, dtype=torch.float64))


def test_blocks_give_the_same_draws_and_scores(monkeypatch):
    """Drawing and scoring in blocks (bounded memory) changes nothing, bit for bit."""
    import rimeo_ppl.models.observation as observation
    import rimeo_ppl.models.perception as perception

    m = onion_sorting.mdp()
    truth = m.rollout(onion_sorting.expert_policy(), 40, 6, torch.Generator().manual_seed(2))
    p = onion_sorting.true_reliability(0.3)
    whole = sample_observations(m, truth, p, seed=7)
    monkeypatch.setattr(observation, "_DRAW_CELLS", 3 * m.num_pairs)
    monkeypatch.setattr(perception, "_CELLS", 5 * m.num_pairs)
    blocks = sample_observations(m, truth, p, seed=7)
    assert all(torch.equal(a.states, b.states) and torch.equal(a.actions, b.actions)
               and torch.equal(a.confidence, b.confidence) for a, b in zip(whole, blocks))
