"""Tests of rimeo_ppl.data: trajectories, validation, padding and file round trips."""

from __future__ import annotations

import json
import math
import os
import pickle
import stat
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rimeo_ppl.data import (
    DataValidationError,
    NoisyTrajectory,
    Trajectory,
    load_trajectories,
    observed_batch,
    save_trajectories,
    validate_trajectories,
)
from rimeo_ppl.mdp import DTYPE, MDPValidationError, TabularMDP
from rimeo_ppl.planning import discounted_feature_counts, trajectory_feature_scale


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
    b = observed_batch(mdp, [t])
    got = discounted_feature_counts(mdp, b.pairs, b.mask)[0] / trajectory_feature_scale(mdp, [3])
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-14)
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


@pytest.mark.parametrize("conf,t,val", [([0.0, 0.5], 0, 0.0), ([0.5, 1.5], 1, 1.5),
                                         ([-0.1, 0.5], 0, -0.1),
                                         ([0.5, float("inf")], 1, float("inf"))])
def test_noisy_confidence_errors(conf, t, val):
    with pytest.raises(DataValidationError) as e:
        NoisyTrajectory([0, 1], [0, 0], conf)
    _check(e, "confidence", index=t, value=val, substr=f"confidence, step {t}: must be finite")


def test_noisy_confidence_shape_errors():
    # no scores at all is allowed (tests/test_noisy_confidence.py); a wrong count is not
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


def test_observed_batch(mdp):
    trajs = [Trajectory([0, 1, 2], [1, 0, 1]), NoisyTrajectory([2], [1], [0.25]),
             Trajectory([1, 2], [0, 0])]
    b = observed_batch(mdp, trajs)
    pi = mdp.pair_index
    assert b.pairs.tolist() == [[int(pi[0, 1]), int(pi[1, 0]), int(pi[2, 1])],
                                [int(pi[2, 1]), 0, 0], [int(pi[1, 0]), int(pi[2, 0]), 0]]
    assert b.mask.tolist() == [[True] * 3, [True, False, False], [True, True, False]]
    assert b.lengths.tolist() == [3, 1, 2]
    assert b.confidence.dtype == DTYPE
    assert float(b.confidence[1, 0]) == 0.25 and int(b.has_confidence.sum()) == 1
    assert torch.isnan(b.confidence[0]).all()  # no score: NaN
    part = b.select(slice(1, 3))
    assert part.offset == 1 and part.pairs.shape == (2, 3)
    assert [c for c in b.chunks(6, 2)] == [slice(0, 1), slice(1, 2), slice(2, 3)]
    with pytest.raises(DataValidationError) as e:
        observed_batch(mdp, [])
    _check(e, "trajectories", substr="empty")
    with pytest.raises(DataValidationError) as e:
        observed_batch(mdp, [trajs[0], Trajectory([0, 1], [0, 1])])  # (y, r) is disallowed
    _check(e, "trajectories[1]", index=1, substr="not a valid state-action pair")
    with pytest.raises(DataValidationError) as e:
        observed_batch(mdp, [trajs[0], Trajectory([0, 5], [0, 0])])
    _check(e, "trajectories[1].states", index=1, value=5, substr="out of range")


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


# ---------------------------------------------------------------------- issue 13
def test_index_overflow_is_reported_with_its_value():
    for bad in ([0, 1e19], np.array([0, 2**63 + 5], dtype=np.uint64), [0, 10**25],
                torch.tensor([0, 2**62 + 1])):
        with pytest.raises(DataValidationError) as e:
            Trajectory(bad, [0, 0])
        assert "int64 range" in str(e.value) and "-9223372036854775808" not in str(e.value)
    with pytest.raises(DataValidationError) as e:
        Trajectory([0, float("inf")], [0, 0])
    _check(e, "states", index=1, substr="integer indices")


def test_trajectory_copies_its_input():
    s = torch.tensor([0, 1, 2])
    t = Trajectory(s, np.array([1, 0, 1]))
    s[0] = 99
    assert t.states.tolist() == [0, 1, 2]
    c = torch.tensor([0.5, 0.5])
    n = NoisyTrajectory([0, 1], [0, 0], c)
    c[0] = 7.0
    assert n.confidence.tolist() == [0.5, 0.5]


@pytest.mark.parametrize("bad", [lambda: None, lambda: 5, lambda: "ab",
                                 lambda: {"states": [0]}, lambda: (x for x in [3])])
def test_validate_and_save_reject_non_lists(tmp_path, mdp, bad):
    with pytest.raises(DataValidationError) as e:
        validate_trajectories(mdp, bad())
    assert e.value.field.startswith("trajectories")
    with pytest.raises(DataValidationError):
        save_trajectories(tmp_path / "x.jsonl", bad())
    assert not list(tmp_path.iterdir())


def test_jsonl_truncated_at_a_line_boundary_is_detected(tmp_path):
    path = tmp_path / "d.jsonl"
    save_trajectories(path, _plain())
    lines = path.read_bytes().splitlines(keepends=True)
    for k in range(len(lines)):  # drop the footer, or the last lines with it
        path.write_bytes(b"".join(lines[:k]))
        with pytest.raises(DataValidationError, match="no footer") as e:
            load_trajectories(path)
        assert e.value.field == "d.jsonl"
    # a line removed before the footer: checksum (and count) mismatch
    path.write_bytes(b"".join(lines[1:]))
    with pytest.raises(DataValidationError, match="checksum"):
        load_trajectories(path)
    # the same count and checksum of a different body: count and kind are checked too
    path.write_bytes(b"".join(lines[:-1] + lines[:1] + lines[-1:]))
    with pytest.raises(DataValidationError, match="checksum"):
        load_trajectories(path)
    # strict=False reads footer-less files, and still checks a footer that is there
    path.write_bytes(b"".join(lines[:-1]))
    assert load_trajectories(path, strict=False) == _plain()
    path.write_bytes(b"".join(lines[1:]))
    with pytest.raises(DataValidationError, match="checksum"):
        load_trajectories(path, strict=False)


@pytest.mark.parametrize("text,substr", [
    ('{"states": [0], "actions": [0]}\n{"states": [1], "actions": [0], "confidence": [0.5]}',
     "mixes Trajectory and NoisyTrajectory"),
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ('{"states": [0], "actions": [0], "confidences": [0.5]}', "unknown keys"),
    ('{"states": [0, 1e19], "actions": [0, 0]}', "int64 range"),
    ('{"states": [0, 123456789012345678901234567890], "actions": [0, 0]}', "int64 range"),
    ('{"rimeo_ppl_trajectories": {}}\n{"states": [0], "actions": [0]}', "footer before"),
    ('{"states": [0], "actions": [0], "confidence": [1.5]}', "(0, 1]"),
    ('{"states": [0, 1], "actions": [0, 0], "confidence": [0.5, "high"]}', "numeric"),
])
def test_load_rejects_bad_jsonl(tmp_path, text, substr):
    path = tmp_path / "bad.jsonl"
    path.write_text(text + "\n")
    with pytest.raises(DataValidationError, match="no footer"):
        load_trajectories(path)
    with pytest.raises(DataValidationError) as e:
        load_trajectories(path, strict=False)
    assert substr in str(e.value)


def test_jsonl_footer_fields_are_checked(tmp_path):
    path = tmp_path / "d.jsonl"
    save_trajectories(path, _noisy())
    lines = path.read_text().splitlines()
    footer = json.loads(lines[-1])
    for change, substr in (({"format_version": "2"}, "format_version"),
                           ({"format_version": 3}, "format_version"),
                           ({"count": 2}, "footer says 2"), ({"count": "3"}, "footer says"),
                           ({"kind": "plain"}, "footer says 'plain'"),
                           ({"sha256": "0" * 64}, "checksum")):
        f = {"rimeo_ppl_trajectories": {**footer["rimeo_ppl_trajectories"], **change}}
        path.write_text("\n".join(lines[:-1] + [json.dumps(f)]) + "\n")
        with pytest.raises(DataValidationError, match=substr):
            load_trajectories(path)
    path.write_text("\n".join(lines[:-1] + ['{"rimeo_ppl_trajectories": 5}']) + "\n")
    with pytest.raises(DataValidationError, match="malformed footer"):
        load_trajectories(path)


def test_npz_checksum_and_version_1(tmp_path):
    path = tmp_path / "d.npz"
    save_trajectories(path, _noisy())
    with np.load(path) as z:
        arrays = dict(z)
    assert int(arrays["format_version"]) == 2 and int(arrays["count"]) == 3
    edited = {**arrays, "states": arrays["states"][::-1].copy()}
    _npz(tmp_path / "e.npz", **edited)
    with pytest.raises(DataValidationError, match="checksum"):
        load_trajectories(tmp_path / "e.npz")
    _npz(tmp_path / "c.npz", **{**arrays, "count": np.array(4)})
    with pytest.raises(DataValidationError, match="count"):
        load_trajectories(tmp_path / "c.npz")
    v1 = {k: v for k, v in arrays.items() if k not in ("count", "sha256")}
    _npz(tmp_path / "v1.npz", **{**v1, "format_version": np.array(1)})
    assert load_trajectories(tmp_path / "v1.npz") == _noisy()


def test_npz_header_claiming_a_huge_array_is_refused_without_allocating(tmp_path):
    path = tmp_path / "d.npz"
    save_trajectories(path, _plain())
    raw = bytearray(path.read_bytes())
    i = raw.find(b"'shape': (")
    assert i > 0
    j = raw.find(b")", i)
    huge = b"'shape': (999999999999,"
    raw[i:j] = huge.ljust(j - i, b" ")[: j - i]
    path.write_bytes(bytes(raw))
    with pytest.raises(DataValidationError, match="malformed trajectory file"):
        load_trajectories(path)


def _fuzz_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    files = {}
    for suffix in (".jsonl", ".npz"):
        p = d / f"good{suffix}"
        save_trajectories(p, _noisy())
        files[suffix] = p.read_bytes()
    return files


@pytest.fixture(scope="module")
def good_files(tmp_path_factory):
    return _fuzz_files(tmp_path_factory)


DATA_OUTCOMES: dict = {}


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_trajectory_file_bytes(tmp_path, good_files, data):
    """Byte flips, truncations and garbage: the same trajectories, or DataValidationError."""
    suffix = data.draw(st.sampled_from([".jsonl", ".npz"]))
    buf = bytearray(good_files[suffix])
    kind = data.draw(st.sampled_from(["bitflip", "truncate", "garbage"]))
    if kind == "bitflip":
        for _ in range(data.draw(st.integers(1, 3))):
            bit = data.draw(st.integers(0, 8 * len(buf) - 1))
            buf[bit // 8] ^= 1 << (bit % 8)
    elif kind == "truncate":
        buf = buf[:data.draw(st.integers(0, len(buf) - 1))]
    else:
        buf = bytearray(data.draw(st.binary(max_size=200)))
    path = tmp_path / f"f{suffix}"
    path.write_bytes(bytes(buf))
    try:
        out = load_trajectories(path)
    except DataValidationError:
        outcome = "error"
    else:
        assert out == _noisy(), "a corrupt file loaded different trajectories"
        outcome = "ok"
    DATA_OUTCOMES.setdefault((suffix, kind), {}).setdefault(outcome, 0)
    DATA_OUTCOMES[(suffix, kind)][outcome] += 1


def test_fuzz_trajectory_file_outcomes():
    if not DATA_OUTCOMES:
        pytest.skip("run with the fuzz test")
    assert any(v.get("error") for v in DATA_OUTCOMES.values())
    print("trajectory-file fuzz outcomes:", DATA_OUTCOMES)


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=5),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.sampled_from(["states", "actions", "confidence", "x"]), children,
                      max_size=4),
    max_leaves=20)


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_json, max_size=4), strict=st.booleans())
def test_fuzz_jsonl_contents(tmp_path, lines, strict):
    """Arbitrary JSON lines: a list of trajectories or DataValidationError."""
    path = tmp_path / "f.jsonl"
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    try:
        out = load_trajectories(path, strict=strict)
    except DataValidationError:
        return
    assert not strict or not lines
    assert all(isinstance(t, Trajectory) for t in out)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_npz_contents(tmp_path, data):
    """Arbitrary arrays under the expected names: trajectories or DataValidationError."""
    import hypothesis.extra.numpy as hnp

    names = data.draw(st.sets(st.sampled_from(["format_version", "lengths", "states",
                                               "actions", "confidence", "count", "sha256",
                                               "other"]), max_size=8))
    dtypes = st.sampled_from([np.int64, np.int8, np.uint64, np.float64, np.float16,
                              np.bool_, np.complex128, "U3"])
    arrays = {}
    for name in names:
        dt = data.draw(dtypes)
        shape = data.draw(hnp.array_shapes(min_dims=0, max_dims=2, max_side=5))
        arrays[name] = data.draw(hnp.arrays(dt, shape))
    if data.draw(st.booleans()):
        arrays["format_version"] = np.array(data.draw(st.sampled_from([1, 2])))
    path = tmp_path / "f.npz"
    _npz(path, **arrays)
    try:
        out = load_trajectories(path)
    except DataValidationError:
        return
    assert all(isinstance(t, Trajectory) for t in out)


def test_atomic_write_permissions_follow_the_umask(tmp_path):
    from rimeo_ppl.data import atomic_write

    old = os.umask(0o022)
    try:
        p = tmp_path / "a.bin"
        atomic_write(p, lambda fh: fh.write(b"x"))
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        os.chmod(p, 0o600)
        atomic_write(p, lambda fh: fh.write(b"y"))  # a replaced file too
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        os.umask(0o077)
        atomic_write(p, lambda fh: fh.write(b"z"))
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    finally:
        os.umask(old)
    with pytest.raises(DataValidationError, match="is a directory"):
        atomic_write(tmp_path, lambda fh: None)
    with pytest.raises(DataValidationError, match="file path"):
        atomic_write(None, lambda fh: None)


def test_atomic_write_fsyncs_the_directory(tmp_path, monkeypatch):
    from rimeo_ppl.data import atomic_write

    synced = []
    real = os.fsync

    def spy(fd):
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        return real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    atomic_write(tmp_path / "f", lambda fh: fh.write(b"x"))
    assert synced == [False, True]  # the file, then its directory after the rename


def test_stale_temporaries_are_removed_by_the_next_save(tmp_path):
    from rimeo_ppl.data import STALE_TEMPORARY_SECONDS, atomic_write

    target = tmp_path / "d.jsonl"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".d.jsonl.{dead.pid}.abc123.tmp"
    mine = tmp_path / f".d.jsonl.{os.getpid()}.xyz.tmp"  # a live writer's: kept
    legacy_old = tmp_path / ".d.jsonl.k2j3h4.tmp"
    legacy_new = tmp_path / ".d.jsonl.q9w8e7.tmp"
    other = tmp_path / f".e.jsonl.{dead.pid}.abc.tmp"  # another target's: kept
    for p in (stale, mine, legacy_old, legacy_new, other):
        p.write_bytes(b"partial")
    old_time = time.time() - 2 * STALE_TEMPORARY_SECONDS
    os.utime(legacy_old, (old_time, old_time))
    atomic_write(target, lambda fh: fh.write(b"x"))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [mine.name, legacy_new.name, other.name, "d.jsonl"])


def test_path_arguments_are_checked(tmp_path):
    for bad in (None, 3, ""):
        with pytest.raises(DataValidationError) as e:
            load_trajectories(bad)
        assert e.value.field == "path"
        with pytest.raises(DataValidationError):
            save_trajectories(bad, _plain())
    with pytest.raises(DataValidationError, match="not a regular file"):
        (tmp_path / "dir.jsonl").mkdir()
        load_trajectories(tmp_path / "dir.jsonl")
    save_trajectories(tmp_path / "UPPER.JSONL", _plain())  # suffixes in any case
    assert load_trajectories(tmp_path / "UPPER.JSONL") == _plain()


def test_unwritable_and_unreadable_paths_are_typed_errors(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(DataValidationError, match="cannot write there"):
        save_trajectories(f / "a.jsonl", _plain())
    (tmp_path / "d.npz").mkdir()
    with pytest.raises(DataValidationError, match="not a regular file"):
        load_trajectories(tmp_path / "d.npz")


@pytest.mark.parametrize("suffix", [".jsonl", ".npz"])
def test_missing_scores_round_trip_with_the_checksums(tmp_path, suffix):
    trajs = [NoisyTrajectory([0, 1], [0, 0], [0.5, float("nan")]),
             NoisyTrajectory([2], [0])]  # no score at all
    path = tmp_path / f"m{suffix}"
    save_trajectories(path, trajs)
    back = load_trajectories(path)
    assert back == trajs and math.isnan(float(back[1].confidence[0]))
