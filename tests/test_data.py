"""Tests of rimeo_ppl.data: trajectories, validation, padding and file round trips."""

from __future__ import annotations

import json
import math
import pickle

import numpy as np
import pytest
import torch

from rimeo_ppl.data import (
    DataValidationError,
    NoisyTrajectory,
    Trajectory,
    as_index_batch,
    load_trajectories,
    save_trajectories,
    validate_trajectories,
)
from rimeo_ppl.mdp import DTYPE, MDPValidationError, TabularMDP


def _check(exc_info, field, index=None, value=None, substr=None):
    e = exc_info.value
    assert isinstance(e, DataValidationError) and isinstance(e, MDPValidationError)
    assert e.field == field and str(e).startswith(field)
    if index is not None:
        assert e.index == index
    if value is not None:
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(e.value)
        else:
            assert e.value == value
    if substr is not None:
        assert substr in str(e)


@pytest.fixture
def mdp():
    T = np.zeros((3, 2, 3))
    T[:, 0, 0] = 1.0
    T[:, 1, 1] = 1.0
    allowed = np.array([[True, True], [True, False], [True, True]])
    phi = np.arange(12, dtype=float).reshape(3, 2, 2)
    return TabularMDP(T, phi, np.ones(3) / 3, 0.5, None, allowed=allowed,
                      state_names=["x", "y", "z"], action_names=["l", "r"])


# ---------------------------------------------------------------------- construction
def test_trajectory_basics(mdp):
    t = Trajectory([0, 2, 1], np.array([1, 0, 0]))
    assert t.states.dtype == torch.long and t.actions.dtype == torch.long
    assert len(t) == 3 and t.pairs() == [(0, 1), (2, 0), (1, 0)]
    assert t.to_dict() == {"states": [0, 2, 1], "actions": [1, 0, 0]}
    assert t == Trajectory(torch.tensor([0, 2, 1]), [1.0, 0.0, 0.0])  # integral floats ok
    assert t != Trajectory([0, 2, 1], [1, 0, 1])
    phi = mdp.reward_features
    expected = phi[0, 1] + 0.5 * phi[2, 0] + 0.25 * phi[1, 0]
    torch.testing.assert_close(t.feature_counts(mdp), expected, rtol=0, atol=1e-15)
    n = NoisyTrajectory([0, 1], [0, 0], [0.5, 1.0])
    assert n.confidence.dtype == DTYPE and n.to_dict()["confidence"] == [0.5, 1.0]
    assert n != Trajectory([0, 1], [0, 0]) and Trajectory([0, 1], [0, 0]) != n
    assert n == NoisyTrajectory([0, 1], [0, 0], torch.tensor([0.5, 1.0]))
    assert n != NoisyTrajectory([0, 1], [0, 0], [0.5, 0.9])


def test_trajectory_errors():
    with pytest.raises(DataValidationError) as e:
        Trajectory([[0, 1]], [[0, 1]])
    _check(e, "states", value=(1, 2), substr="1-D")
    with pytest.raises(DataValidationError) as e:
        Trajectory([0, 1], [0.5, 1])
    _check(e, "actions", substr="integer indices")
    with pytest.raises(DataValidationError) as e:
        Trajectory([0, float("nan")], [0, 1])
    _check(e, "states", substr="integer indices")
    with pytest.raises(DataValidationError) as e:
        Trajectory([0, 1], [True, False])
    _check(e, "actions", substr="booleans")
    with pytest.raises(DataValidationError) as e:
        Trajectory([0, 1, 2], [0, 1])
    _check(e, "actions", value=(3, 2), substr="same length")
    with pytest.raises(DataValidationError) as e:
        Trajectory([], [])
    _check(e, "states", substr="at least one step")
    with pytest.raises(DataValidationError) as e:
        Trajectory(["a", "b"], [0, 1])
    _check(e, "states", substr="numeric")
    with pytest.raises(DataValidationError) as e:
        Trajectory([0, 1], [{"a": 1}, 2])
    _check(e, "actions", substr="numeric")


@pytest.mark.parametrize("conf,t,val", [([0.5, float("nan")], 1, float("nan")),
                                         ([0.0, 0.5], 0, 0.0), ([0.5, 1.5], 1, 1.5),
                                         ([-0.1, 0.5], 0, -0.1),
                                         ([0.5, float("inf")], 1, float("inf"))])
def test_noisy_confidence_errors(conf, t, val):
    with pytest.raises(DataValidationError) as e:
        NoisyTrajectory([0, 1], [0, 0], conf)
    _check(e, "confidence", index=t, value=val, substr=f"confidence, step {t}: must be finite")


def test_noisy_confidence_shape_errors():
    with pytest.raises(DataValidationError) as e:
        NoisyTrajectory([0, 1], [0, 0])
    _check(e, "confidence", substr="required")
    with pytest.raises(DataValidationError) as e:
        NoisyTrajectory([0, 1], [0, 0], [1.0])
    _check(e, "confidence", value=(1,), substr="expected 2 scores")
    with pytest.raises(DataValidationError) as e:
        NoisyTrajectory([0, 1], [0, 0], [[1.0, 1.0]])
    _check(e, "confidence", value=(1, 2))
    with pytest.raises(DataValidationError) as e:
        NoisyTrajectory([0, 1], [0, 0], ["high", "low"])
    _check(e, "confidence", substr="numeric")


# ---------------------------------------------------------------------- validation
def test_validate_trajectories(mdp):
    ok = [Trajectory([0, 2], [1, 1]), NoisyTrajectory([1], [0], [0.3])]
    validate_trajectories(mdp, ok)
    with pytest.raises(DataValidationError) as e:
        validate_trajectories(mdp, [Trajectory([0, 1, 3], [0, 0, 0])])
    _check(e, "trajectories[0].states", index=2, value=3, substr="out of range [0, 3)")
    with pytest.raises(DataValidationError) as e:
        validate_trajectories(mdp, ok + [Trajectory([0, -1], [0, 0])])
    _check(e, "trajectories[2].states", index=1, value=-1)
    with pytest.raises(DataValidationError) as e:
        validate_trajectories(mdp, [Trajectory([0, 1], [2, 0])], field="demos")
    _check(e, "demos[0].actions", index=0, value=2, substr="out of range [0, 2)")
    with pytest.raises(DataValidationError) as e:
        validate_trajectories(mdp, [Trajectory([0, 0, 1], [0, 1, 1])])
    _check(e, "trajectories[0]", index=2, value=("y", "r"), substr="not allowed")
    assert str(e.value).startswith("trajectories[0], step 2: action not allowed")
    validate_trajectories(mdp, [NoisyTrajectory([1], [1], [0.5])], allow_disallowed=True)
    with pytest.raises(DataValidationError) as e:
        validate_trajectories(mdp, Trajectory([0], [0]))
    _check(e, "trajectories", substr="got one trajectory")
    with pytest.raises(DataValidationError) as e:
        validate_trajectories(mdp, [])
    _check(e, "trajectories", substr="empty")
    with pytest.raises(DataValidationError) as e:
        validate_trajectories(mdp, [Trajectory([0], [0]), ([0], [0])])
    _check(e, "trajectories[1]", value="tuple", substr="expected a Trajectory")
    assert e.value.index is None and "step" not in str(e.value)  # a trajectory, not a step


def test_as_index_batch():
    trajs = [Trajectory([0, 1, 2], [1, 0, 1]), NoisyTrajectory([2], [1], [0.25]),
             Trajectory([1, 1], [0, 0])]
    b = as_index_batch(trajs)
    assert b.states.tolist() == [[0, 1, 2], [2, 0, 0], [1, 1, 0]]
    assert b.actions.tolist() == [[1, 0, 1], [1, 0, 0], [0, 0, 0]]
    assert b.mask.tolist() == [[True] * 3, [True, False, False], [True, True, False]]
    assert b.lengths.tolist() == [3, 1, 2]
    assert b.confidence.dtype == DTYPE
    assert b.confidence.tolist() == [[1.0] * 3, [0.25, 1.0, 1.0], [1.0] * 3]
    with pytest.raises(DataValidationError) as e:
        as_index_batch([])
    _check(e, "trajectories", substr="empty")


# ---------------------------------------------------------------------- I/O
def _plain():
    return [Trajectory([0, 1, 2, 0], [1, 0, 1, 1]), Trajectory([2], [0]),
            Trajectory(list(range(3)) * 5, [0] * 15)]


def _noisy():
    return [NoisyTrajectory([0, 1], [1, 0], [0.1, 1.0]),
            NoisyTrajectory([2, 2, 2], [0, 1, 0], [1 / 3, 2 / 3, 0.123456789012345678]),
            NoisyTrajectory([1], [1], [1e-300])]


@pytest.mark.parametrize("suffix", [".jsonl", ".npz"])
@pytest.mark.parametrize("make", [_plain, _noisy])
def test_round_trip(tmp_path, suffix, make):
    trajs = make()
    path = tmp_path / "sub" / f"demo{suffix}"
    save_trajectories(path, trajs)
    back = load_trajectories(path)
    assert back == trajs  # exact, confidences bit for bit
    assert [type(t) for t in back] == [type(t) for t in trajs]
    assert [len(t) for t in back] == [len(t) for t in trajs]
    # str paths and generators work; no temporary files are left behind
    save_trajectories(str(path), iter(trajs))
    assert load_trajectories(str(path)) == trajs
    assert sorted(p.name for p in path.parent.iterdir()) == [f"demo{suffix}"]


@pytest.mark.parametrize("suffix", [".jsonl", ".npz"])
def test_round_trip_empty(tmp_path, suffix):
    save_trajectories(tmp_path / f"e{suffix}", [])
    assert load_trajectories(tmp_path / f"e{suffix}") == []


def test_save_errors(tmp_path):
    with pytest.raises(DataValidationError) as e:
        save_trajectories(tmp_path / "x.jsonl", _plain()[:1] + _noisy()[:1])
    _check(e, "trajectories", substr="cannot mix")
    with pytest.raises(DataValidationError) as e:
        save_trajectories(tmp_path / "x.csv", _plain())
    _check(e, "path", value=str(tmp_path / "x.csv"), substr="expected a .jsonl or .npz")
    with pytest.raises(DataValidationError) as e:
        save_trajectories(tmp_path / "x.npz", [_plain()[0], {"states": [0]}])
    _check(e, "trajectories[1]", value="dict")
    assert e.value.index is None
    assert list(tmp_path.iterdir()) == []


def test_load_path_errors(tmp_path):
    with pytest.raises(DataValidationError) as e:
        load_trajectories(tmp_path / "missing.jsonl")
    _check(e, "path", substr="file not found")
    (tmp_path / "x.txt").write_text("{}")
    with pytest.raises(DataValidationError) as e:
        load_trajectories(tmp_path / "x.txt")
    _check(e, "path", value=str(tmp_path / "x.txt"), substr="expected a .jsonl or .npz")


@pytest.mark.parametrize("lines,lineno,substr", [
    (['{"states": [0], "actions": [0]}', "{not json"], 2, "malformed trajectory"),
    (["[1, 2]"], 1, "'states' and 'actions'"),
    (['{"states": [0, 1]}'], 1, "'states' and 'actions'"),
    (['{"states": [0, 1], "actions": [0]}'], 1, "same length"),
    (['', '{"states": [0], "actions": [0], "confidence": [2.0]}'], 2, "(0, 1]"),
    (['{"states": ["a"], "actions": [0]}'], 1, "numeric"),
    (['{"states": [0.5], "actions": [0]}'], 1, "integer indices"),
])
def test_load_malformed_jsonl(tmp_path, lines, lineno, substr):
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataValidationError) as e:  # strict: no footer
        load_trajectories(path)
    _check(e, "bad.jsonl", substr="no footer")
    with pytest.raises(DataValidationError) as e:
        load_trajectories(path, strict=False)
    _check(e, f"bad.jsonl line {lineno}", substr=substr)


def test_load_non_utf8_jsonl(tmp_path):
    path = tmp_path / "bin.jsonl"
    path.write_bytes(b"\xff\xfe\x00garbage\n")
    with pytest.raises(DataValidationError) as e:
        load_trajectories(path, strict=False)
    _check(e, "bin.jsonl line 1", substr="malformed")


def _npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


GOOD = {"format_version": np.array(1), "lengths": np.array([2, 1]),
        "states": np.array([0, 1, 2]), "actions": np.array([1, 0, 0])}


@pytest.mark.parametrize("change,field,substr", [
    ({"format_version": np.array(99)}, "bad.npz", "unsupported format_version 99"),
    ({"format_version": np.array("1")}, "bad.npz", "integer scalar"),
    ({"format_version": np.array(2)}, "bad.npz", "no 'count'"),
    ({"format_version": None}, "bad.npz", "format_version"),
    ({"format_version": np.array([1, 1])}, "bad.npz", "malformed"),
    ({"states": None}, "bad.npz", "states"),
    ({"lengths": np.array([2, 2])}, "bad.npz", "do not match"),
    ({"actions": np.array([1, 0])}, "bad.npz", "do not match"),
    ({"confidence": np.array([1.0, 1.0])}, "bad.npz", "do not match"),
    ({"lengths": np.array([4, -1])}, "bad.npz lengths", "positive integers"),
    ({"lengths": np.array([2.0, 1.0])}, "bad.npz lengths", "positive integers"),
    ({"states": np.array([[0, 1, 2]])}, "bad.npz states", "1-D"),
    ({"confidence": np.array([1.0, 0.0, 1.0])}, "bad.npz trajectory 0", "(0, 1]"),
    ({"states": np.array([0.5, 1, 2])}, "bad.npz trajectory 0", "integer indices"),
])
def test_load_malformed_npz(tmp_path, change, field, substr):
    arrays = {k: v for k, v in {**GOOD, **change}.items() if v is not None}
    path = tmp_path / "bad.npz"
    _npz(path, **arrays)
    with pytest.raises(DataValidationError) as e:
        load_trajectories(path)
    _check(e, field, substr=substr)


def test_load_corrupt_npz(tmp_path):
    path = tmp_path / "bad.npz"
    path.write_bytes(b"this is not a zip file at all")
    with pytest.raises(DataValidationError) as e:
        load_trajectories(path)
    _check(e, "bad.npz", substr="malformed trajectory file")
    good = tmp_path / "good.npz"
    _npz(good, **GOOD)
    assert load_trajectories(good) == [Trajectory([0, 1], [1, 0]), Trajectory([2], [0])]
    path.write_bytes(good.read_bytes()[:60])  # truncated archive
    with pytest.raises(DataValidationError) as e:
        load_trajectories(path)
    _check(e, "bad.npz", substr="malformed trajectory file")
    _npz(path, **GOOD, extra=np.array([object()], dtype=object))  # pickled member
    assert len(load_trajectories(path)) == 2  # unused members are not unpickled


def test_jsonl_is_human_readable(tmp_path):
    path = tmp_path / "d.jsonl"
    save_trajectories(path, _noisy()[:1])
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert lines[0] == {"states": [0, 1], "actions": [1, 0], "confidence": [0.1, 1.0]}
    footer = lines[1]["rimeo_ppl_trajectories"]
    assert footer["count"] == 1 and footer["kind"] == "noisy" and footer["format_version"] == 2
    assert len(lines) == 2 and len(footer["sha256"]) == 64


def test_failed_save_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "d.jsonl"
    save_trajectories(path, _plain())
    before = path.read_bytes()
    calls = {"n": 0}
    real_dumps = json.dumps

    def flaky(obj):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("disk on fire")
        return real_dumps(obj)

    monkeypatch.setattr("rimeo_ppl.data.json.dumps", flaky)
    with pytest.raises(RuntimeError, match="disk on fire"):
        save_trajectories(path, _noisy())
    assert path.read_bytes() == before  # the old file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["d.jsonl"]  # no temporary left over


def test_data_error_pickles_and_rebuilds_from_message():
    e = DataValidationError("trajectories[3]", "action not allowed", 2, ("y", "r"))
    assert str(e) == "trajectories[3], step 2: action not allowed (got ('y', 'r'))"
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is DataValidationError and str(back) == str(e)
    assert (back.field, back.index, back.value) == ("trajectories[3]", 2, ("y", "r"))
    again = type(e)(f"{e}\nshapes")
    assert isinstance(again, DataValidationError) and str(again) == f"{e}\nshapes"
    assert again.field is None
