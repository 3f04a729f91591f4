"""NoisyTrajectory without confidence scores (TEAM convention: NaN / None = no score)."""

import math

import pytest
import torch

from rimeo_ppl.data import (
    DataValidationError,
    NoisyTrajectory,
    load_trajectories,
    save_trajectories,
)


def test_none_means_no_score_at_every_step():
    t = NoisyTrajectory([0, 1, 2], [1, 0, 1])
    assert t.confidence.dtype == torch.float64 and t.confidence.isnan().all()
    assert not t.has_confidence and t.scored.tolist() == [False] * 3
    assert t.to_dict()["confidence"] == [None, None, None]


def test_partial_scores_nan_or_json_null():
    a = NoisyTrajectory([0, 1], [0, 0], [0.5, float("nan")])
    b = NoisyTrajectory([0, 1], [0, 0], [0.5, None])
    assert a == b and a.scored.tolist() == [True, False] and a.has_confidence
    assert a != NoisyTrajectory([0, 1], [0, 0], [0.5, 0.5])
    assert a.to_dict()["confidence"] == [0.5, None]


@pytest.mark.parametrize("bad,t", [([math.inf, 0.5], 0), ([0.5, 0.0], 1), ([-1.0, None], 0)])
def test_scores_that_are_present_are_still_checked(bad, t):
    with pytest.raises(DataValidationError, match=f"confidence, step {t}"):
        NoisyTrajectory([0, 1], [0, 0], bad)


@pytest.mark.parametrize("suffix", [".jsonl", ".npz"])
def test_missing_scores_round_trip(tmp_path, suffix):
    trajs = [NoisyTrajectory([0, 1], [1, 1]), NoisyTrajectory([2], [0], [0.25]),
             NoisyTrajectory([1, 2, 0], [0, 1, 0], [None, 0.5, None])]
    path = tmp_path / f"t{suffix}"
    save_trajectories(path, trajs)
    back = load_trajectories(path)
    assert all(isinstance(t, NoisyTrajectory) for t in back)
    assert back == trajs
    if suffix == ".jsonl":  # standard JSON: null, never NaN
        assert "NaN" not in path.read_text() and "null" in path.read_text()
