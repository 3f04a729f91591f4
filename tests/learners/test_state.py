"""Typed learner state (learners/state.py, learners/saving.py): exact resume for every
registered learner, files of format 2 (tests/learners/data, written by main before the
typed state) resume identically, and each statistic refuses values it cannot hold."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from rimeo_ppl.errors import LearnerStateError
from rimeo_ppl.inference.counts import BetaReliability, FeatureFrequencyStats
from rimeo_ppl.inference.em import EMStatistics
from rimeo_ppl.inference.ohat import ConfidenceStats, ConstraintTable
from rimeo_ppl.learners import METHODS, IncrementalLearner, make_learner
from rimeo_ppl.learners.saving import STATE_VERSION
from rimeo_ppl.models.observation import FeatureNoise, KnownObservation

D = torch.float64
DATA = Path(__file__).parent / "data"
_spec = importlib.util.spec_from_file_location("make_fixtures", DATA / "make_fixtures.py")
fixtures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixtures)


@pytest.fixture(scope="module")
def mdp():
    return fixtures.tiny_mdp()


@pytest.fixture(scope="module")
def data(mdp):
    return fixtures.sessions(mdp)


def _options(method: str) -> dict:
    return {"reliability": [0.8, 0.7, 0.9]} if method.endswith("oracle") else {}


def _same(a, b) -> bool:
    a, b = a.to_arrays(), b.to_arrays()
    return a.keys() == b.keys() and all(
        a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a)


FAMILIES = [("rimeo-ml", {"obs_model": name, "confidence_model": conf})
            for name in ("asymmetric", "confusion") for conf in ("none", "calibrated")]


@pytest.mark.parametrize("method,options", [(m, _options(m)) for m in sorted(METHODS)]
                         + FAMILIES)
def test_save_load_mid_run_continues_bit_for_bit(tmp_path, mdp, data, method, options):
    full = make_learner(method, mdp, seed=9, **options)
    ref = [full.session(s) for s in data + data[:1]]
    part = make_learner(method, mdp, seed=9, **options)
    for s in data[:2]:
        part.session(s)
    part.save(tmp_path / "s.npz")
    back = IncrementalLearner.load(tmp_path / "s.npz", mdp)
    assert type(back.state) is type(part.state) and _same(back.state, part.state)
    for s, want in zip(data[2:] + data[:1], ref[2:]):
        got = back.session(s)
        assert torch.equal(got.theta, want.theta) and torch.equal(got.policy, want.policy)
        assert got.log_likelihood == want.log_likelihood
    assert _same(back.state, full.state)


@pytest.mark.parametrize("kind", sorted(fixtures.KINDS))
def test_format_2_files_load_and_resume_identically(mdp, data, kind):
    method, options = fixtures.KINDS[kind]
    learner = IncrementalLearner.load(DATA / f"{kind}.npz", mdp)
    assert learner.method == method and learner.num_sessions == 2
    res = learner.session(data[2])
    # the old code's third session, exactly; rimeo-bayes's E-step now sums per-trajectory
    # means times N (em.e_step), a round-off difference
    tol = {"rtol": 1e-12, "atol": 1e-15} if kind == "rimeo-bayes" else {"rtol": 0, "atol": 0}
    with np.load(DATA / f"{kind}.next.npz") as ref:
        np.testing.assert_allclose(res.theta.numpy(), ref["theta"], **tol)
        np.testing.assert_allclose(res.policy.numpy(), ref["policy"], **tol)
        names = getattr(learner.state, "V2_NAMES", {})
        old = {names.get(k[6:], k[6:]): v for k, v in ref.items() if k.startswith("state/")}
    now = learner.state.to_arrays()
    assert now.keys() == old.keys()
    for k in now:
        np.testing.assert_allclose(now[k].numpy(), old[k], **tol, err_msg=k)
    # and as if it had run here from the start
    twin = make_learner(method, mdp, seed=4, **options)
    if kind in fixtures.LABELLED:
        twin.calibrate(data[1], data[0])
    for s in data:
        twin.session(s)
    mine = twin.state.to_arrays()
    if kind == "rimeo-bayes":  # sessions 1-2 here: the MAP moved within its L-BFGS tolerance
        tol = {"rtol": 1e-8, "atol": 1e-10}
    for k, v in learner.state.to_arrays().items():
        np.testing.assert_allclose(v.numpy(), mine[k].numpy(), **tol, err_msg=k)


def _rewrite(src: Path, out: Path, change) -> Path:
    with np.load(src) as z:
        arrays = dict(z)
    header = json.loads(bytes(arrays.pop("header")).decode())
    change(arrays)
    header.pop("state_sha256")
    header["format_version"] = 1  # no checksum: the state checks must catch it
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(out, **arrays)
    return out


@pytest.mark.parametrize("kind,name,value,match", [
    ("rimeo-ml", "state/counts", -1.0, "em_counts: values must be non-negative"),
    ("rimeo-bayes", "state/beta_alpha", 0.0, "state/beta: alpha"),
    ("rifom", "state/freq_steps", -2.0, "freq_steps: values must be non-negative"),
    ("mlirl", "state/counts", np.nan, "counts: values must be finite"),
    ("rimeo", "state/constraint_keys", 10**6, "strictly increasing keys"),
])
def test_bad_old_files_are_refused_naming_the_version(tmp_path, mdp, kind, name, value,
                                                      match):
    def change(arrays):
        arrays[name] = arrays[name].copy()
        arrays[name].reshape(-1)[0] = value

    bad = _rewrite(DATA / f"{kind}.npz", tmp_path / "bad.npz", change)
    with pytest.raises(LearnerStateError, match=match) as e:
        IncrementalLearner.load(bad, mdp)
    assert "format_version 1" in str(e.value) and e.value.path == str(bad)
    assert STATE_VERSION == 3


def test_each_statistic_checks_itself(mdp):
    M, P = mdp.num_obs_features, mdp.num_pairs
    z, one = torch.zeros((), dtype=D), torch.ones(M, dtype=D)
    em = EMStatistics(torch.zeros(2, 4, 3, dtype=D), one, one, torch.zeros(2 * M, 2 * M, dtype=D),
                      torch.zeros(2 * M, dtype=D), z, z, z)
    table = ConstraintTable(torch.tensor([3, 5]), torch.ones(2, dtype=D),
                            torch.ones(2, dtype=D), P)
    good = [em, table, ConfidenceStats.empty(P), BetaReliability.prior(M, 2.0, 1.0),
            FeatureFrequencyStats.empty(M)]
    for stat in good:
        stat.check(mdp, "x_")
    bad = [(replace(em, agree=-one), "x_agree"),
           (replace(em, conf_linear=one), "x_conf_linear: shape"),
           (replace(table, keys=torch.tensor([5, 3])), "strictly increasing"),
           (replace(table, keys=torch.tensor([3, P * P])), "strictly increasing"),
           (replace(table, counts=torch.ones(3, dtype=D)), "x_counts: shape"),
           (ConfidenceStats(-torch.ones(P, dtype=D),
                            torch.zeros(P, dtype=D)), "x_sums"),
           (FeatureFrequencyStats(torch.zeros(M + 1, dtype=D), z),
            "x_activations: shape")]
    for stat, match in bad:
        with pytest.raises(LearnerStateError, match=match):
            stat.check(mdp, "x_")


@pytest.mark.parametrize("method", sorted(METHODS))
def test_state_arrays_round_trip_and_a_fresh_state_is_valid(mdp, data, method):
    learner = make_learner(method, mdp, **_options(method))
    learner.check_state(learner.state)
    learner.session(data[0])
    state = learner.state
    again = learner.initial_state().from_arrays(state.to_arrays())
    assert type(again) is type(state) and _same(again, state)
    learner.check_state(again)
    with pytest.raises(LearnerStateError, match="missing"):
        state.from_arrays({k: v for k, v in state.to_arrays().items() if k != "theta"})


class _NoDenseNoise(FeatureNoise):
    """A feature-noise model that refuses to be turned into a [P, P] matrix."""

    def log_matrix(self, mdp):
        raise AssertionError("the oracle densified its observation model")


@pytest.mark.parametrize("method", ["robust-oracle", "rimeo-ml-oracle"])
def test_oracles_use_the_model_instance_and_load_takes_it_back(tmp_path, mdp, data, method):
    model = _NoDenseNoise(mdp.obs_features, torch.tensor([0.8, 0.7, 0.9], dtype=D))
    learner = make_learner(method, mdp, seed=2, obs_model=model)
    assert learner.options["obs_model"]["class"] == "_NoDenseNoise"
    assert learner.options["obs_matrix"] is None
    learner.session(data[0])
    learner.save(tmp_path / "o.npz")
    with pytest.raises(LearnerStateError, match="pass the same obs_model"):
        IncrementalLearner.load(tmp_path / "o.npz", mdp)
    other = KnownObservation(torch.eye(mdp.num_pairs, dtype=D))
    with pytest.raises(LearnerStateError, match="obs_model"):
        IncrementalLearner.load(tmp_path / "o.npz", mdp, obs_model=other)
    back = IncrementalLearner.load(tmp_path / "o.npz", mdp, obs_model=model)
    assert torch.equal(back.session(data[1]).theta, learner.session(data[1]).theta)
