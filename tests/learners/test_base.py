"""The session API's guarantees for every learner (learners/base.py, learners/options.py):
bad options rejected at construction, results that are copies, and loading that trusts
nothing in the file (fuzzed), with atomic saves that survive SIGKILL."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rimeo_ppl.domains.onion_sorting as onion
from rimeo_ppl import TabularMDP
from rimeo_ppl.errors import (
    DataValidationError,
    LearnerOptionError,
    LearnerStateError,
    MDPValidationError,
    RimeoError,
    UnknownMethodError,
    UnknownOptionError,
)
from rimeo_ppl.learners import (
    I2RL,
    METHODS,
    RIFOM,
    RIMEO,
    IncrementalLearner,
    RobustI2RL,
    make_learner,
)
from rimeo_ppl.learners.base import STATE_VERSION

NAN, INF = float("nan"), float("inf")


@pytest.fixture(scope="module")
def mdp():
    return onion.mdp()


@pytest.fixture(scope="module")
def stream():
    g = torch.Generator().manual_seed(5)
    return [onion.simulate(2, 3, 0.3, g)[0] for _ in range(3)]


def _kwargs(method, mdp):
    if method in ("robust-oracle", "rimeo-ml-oracle"):
        return {"reliability": onion.true_reliability(0.3)}
    return {}


def _same_state(a, b) -> bool:
    """Two states (or their named arrays) hold the same arrays, dtypes included."""
    a, b = (x if isinstance(x, dict) else x.to_arrays() for x in (a, b))
    return a.keys() == b.keys() and all(
        a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------------- options
def _bad_values(M: int, P: int) -> dict[str, list]:
    """Bad values of every option name used by the registered learners."""
    return {
        "threads": [0, -1, 2.5, True, "2"],
        "horizon": [0, -1, 2.5, True, "3", "MDP", 10**15],
        "irl_l2": [-1, NAN, INF, "0.05", True],
        "irl_tol": [0, -1e-3, NAN, INF, None],
        "irl_max_iter": [0, -1, 2.5, True, 10**15, None],
        "sampler": ["gibbs", "mcmc", None, 1],
        "nuts_concentration": [0, -1, NAN, INF, "5", None],
        "num_samples": [0, 2.5, True, -3, "10", 10**15],
        "init_reliability": [NAN, 0, 1, 1.5, -0.1, [0.5] * (M + 1), "0.9", None, [NAN] * M,
                             True],
        "normalized": [1, "yes", None],
        "normalizer": ["fast", None, 1],
        "confidence_scale": [0, -1, NAN, INF, "0.5"],
        "obs_objective": ["bogus", "penalty", None],
        "obs_options": [None, {"nope": 1}, {"max_iter": 0}, {"tol": -1.0}, "max_iter=3",
                        {"max_iter": 2.5}],
        "prior": [(0, 1), (1,), (1, 2, 3), "ab", (NAN, 1), (-1, 2), None, 3.0],
        "em_iterations": [0, 2.5, -1, True],
        "step_exponent": [0.4, 1.5, NAN, "1", None],
        "obs_step": ["eq8", None, 1],
        "prior_strength": [-1, NAN, INF, "10"],
        "learn_scale": [1, "yes", None],
        "min_scale": [0, -1, NAN, "0.1", None],
        "l2": [-1, NAN, INF, "1"],
        "tol": [0, -1, NAN],
        "max_iter": [0, 2.5, True],
        "rounds": [0, 1.5, True, -2],
        "disc_steps": [0, 1.5, True],
        "lr": [0, -1, INF, NAN],
        "lr_decay": [-1, NAN],
        "optimizer": ["rmsprop", None],
        "l2_h": [-1, NAN, "x"],
        "last_step": ["first", None],
        "reliability": [[0.5] * (M - 1), [1.5] * M, 0.5, "x", [NAN] * M],
        "obs_matrix": [[[1.0]], (-np.eye(P)).tolist(), (2 * np.eye(P)).tolist(), "x"],
        "obs_model": ["not a model", 3],
        "confidence_model": ["calibrate", 1, True],
    }


def test_every_option_has_a_check_and_bad_values(mdp):
    bad = _bad_values(mdp.num_obs_features, mdp.num_pairs)
    for cls in METHODS.values():
        checks = cls.option_checks()
        for name in cls._options:
            assert name in checks, f"{cls.__name__}: option {name!r} has no check " \
                "(add one to _option_checks, see learners/options.py)"
            assert name in bad, f"add bad values of option {name!r} to _bad_values"


@pytest.mark.parametrize("method", sorted(METHODS))
def test_bad_option_values_are_rejected_at_construction(mdp, method):
    cls = METHODS[method]
    bad = _bad_values(mdp.num_obs_features, mdp.num_pairs)
    base = _kwargs(method, mdp)
    for name in cls._options:
        for value in bad[name]:
            kwargs = {**base, name: value}
            if method in ("robust-oracle", "rimeo-ml-oracle") and name in ("obs_matrix",
                                                                          "obs_model"):
                kwargs.pop("reliability")
            with pytest.raises(LearnerOptionError) as e:
                cls(mdp, **kwargs)
            assert e.value.field.startswith(name), (name, value, e.value)
            assert name in str(e.value)
    # the defaults pass their own checks, and good values are normalized
    cls(mdp, **base)


def test_option_values_are_normalized_and_saved(tmp_path, mdp):
    r = RIMEO(mdp, init_reliability=torch.tensor(0.8, dtype=torch.float64),
              num_samples=np.int64(5),
              obs_options={"max_iter": 10})
    assert r.options["init_reliability"] == 0.8 and type(r.options["num_samples"]) is int
    r.save(tmp_path / "r.npz")
    back = RIMEO.load(tmp_path / "r.npz", mdp)
    assert back.options == r.options
    b = make_learner("rimeo-bayes", mdp, prior=[4, 1])
    assert b.options["prior"] == (4.0, 1.0)
    v = [0.9] * mdp.num_obs_features
    assert RIMEO(mdp, init_reliability=np.array(v)).options["init_reliability"] == v


def test_removed_rimeo_options_are_refused(mdp):
    for name, value in (("constraints", "session"), ("targets", "observation")):
        with pytest.raises(UnknownOptionError, match="removed") as e:
            RIMEO(mdp, **{name: value})
        assert e.value.field == name
    kept = RIMEO(mdp, constraints="cumulative", targets="estimate")  # files saved before
    assert "constraints" not in kept.options and "targets" not in kept.options


def test_unknown_options_methods_and_seeds(mdp):
    with pytest.raises(UnknownOptionError, match="unknown option") as e:
        RIMEO(mdp, no_such_option=1)
    assert isinstance(e.value, TypeError) and e.value.field == "no_such_option"
    with pytest.raises(UnknownMethodError, match="unknown method") as e:
        make_learner("bogus", mdp)
    assert isinstance(e.value, KeyError) and e.value.value == "bogus"
    assert str(e.value).startswith("method: unknown method")  # not KeyError's quoting
    with pytest.raises(UnknownMethodError):
        make_learner(None, mdp)
    for seed in (1.5, "3", None, -1, True, 2**63, torch.Generator()):
        with pytest.raises(LearnerOptionError) as e:
            I2RL(mdp, seed=seed)
        assert e.value.field == "seed"
    assert I2RL(mdp, seed=np.int64(2**62)).seed == 2**62
    I2RL(mdp, seed=2**63 - 1).session_generator(3)  # a valid generator seed
    for cls in (RIMEO, I2RL, RobustI2RL):
        with pytest.raises(MDPValidationError, match="mdp: expected a TabularMDP"):
            cls(None)
        with pytest.raises(MDPValidationError, match="mdp: expected a TabularMDP"):
            cls(mdp=object())


def test_bad_session_input_is_a_typed_error(mdp, stream):
    learner = RIMEO(mdp)
    for bad in (None, 5, "abc", {"states": [0]}, [None], [stream[0][0], 3],
                stream[0][0]):
        with pytest.raises(DataValidationError) as e:
            learner.session(bad)
        assert e.value.field.startswith("trajectories")
    with pytest.raises(DataValidationError):
        learner.fit(None)
    assert learner.num_sessions == 0 and learner.history == []
    with pytest.raises(MDPValidationError, match="mdp"):
        RIMEO.load("x.npz", None)


# ---------------------------------------------------------------------- copies
def _mutate(x):
    if torch.is_tensor(x):
        if x.is_floating_point():
            x.fill_(12345.0)
        else:
            x.fill_(7)
    elif isinstance(x, dict):
        for v in x.values():
            _mutate(v)
        x["added by the caller"] = 1
    elif isinstance(x, list):
        for v in x:
            _mutate(v)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_mutating_a_session_result_leaves_the_learner_unchanged(tmp_path, mdp, stream,
                                                                method):
    learner = make_learner(method, mdp, seed=2, **_kwargs(method, mdp))
    res = learner.session(stream[0])
    before = {k: v.clone() for k, v in learner.state.to_arrays().items()}
    hist = learner.history[-1]
    hist_theta, hist_policy = hist.theta.clone(), hist.policy.clone()
    for t in (res.theta, res.policy, res.reliability, learner.theta):
        _mutate(t)
    _mutate(res.diagnostics)
    assert _same_state(learner.state.to_arrays(), before)
    assert torch.equal(hist.theta, hist_theta) and torch.equal(hist.policy, hist_policy)
    assert "added by the caller" not in hist.diagnostics
    learner.save(tmp_path / "s.npz")  # what is saved is the learner's own state
    assert _same_state(IncrementalLearner.load(tmp_path / "s.npz", mdp).state.to_arrays(), before)
    # and the next session is the same as an untouched learner's
    twin = make_learner(method, mdp, seed=2, **_kwargs(method, mdp))
    twin.session(stream[0])
    assert torch.equal(learner.session(stream[1]).theta, twin.session(stream[1]).theta)


def test_mdp_copies_the_callers_arrays(mdp):
    T = mdp.dense_transitions().clone()
    phi = mdp.reward_features.clone()
    m = TabularMDP(T, phi, mdp.initial, mdp.discount, obs_features=mdp.obs_features,
                   allowed=mdp.allowed)
    learner = I2RL(m)
    fp = m.fingerprint()
    T.zero_()
    phi.fill_(float("nan"))
    assert m.fingerprint() == fp and torch.isfinite(m.reward_features).all()
    assert learner.mdp.fingerprint() == fp


# ---------------------------------------------------------------------- load
@pytest.fixture(scope="module")
def saved(tmp_path_factory, mdp, stream):
    """A RIMEO after two sessions, saved; (path, bytes, state)."""
    learner = RIMEO(mdp, seed=3)
    for s in stream[:2]:
        learner.session(s)
    path = tmp_path_factory.mktemp("saved") / "state.npz"
    learner.save(path)
    return path, path.read_bytes(), {k: v.clone() for k, v in learner.state.to_arrays().items()}


def _load_outcome(path, mdp, state):
    """'ok' (loaded exactly the saved state) or 'error' (LearnerStateError); anything
    else fails the test."""
    try:
        back = RIMEO.load(path, mdp)
    except LearnerStateError:
        return "error"
    assert _same_state(back.state.to_arrays(), state), "a corrupt file loaded a different state"
    return "ok"


OUTCOMES: dict[str, dict[str, int]] = {}


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_checkpoint_bytes(tmp_path, mdp, saved, data):
    path, raw, state = saved
    kind = data.draw(st.sampled_from(["bitflip", "truncate", "bytes", "garbage"]))
    buf = bytearray(raw)
    if kind == "bitflip":
        for _ in range(data.draw(st.integers(1, 3))):
            bit = data.draw(st.integers(0, 8 * len(buf) - 1))
            buf[bit // 8] ^= 1 << (bit % 8)
    elif kind == "truncate":
        buf = buf[:data.draw(st.integers(0, len(buf) - 1))]
    elif kind == "bytes":
        pos = data.draw(st.integers(0, len(buf) - 1))
        new = data.draw(st.binary(min_size=1, max_size=16))
        buf[pos:pos + len(new)] = new
    else:
        buf = bytearray(data.draw(st.binary(max_size=300)))
    bad = tmp_path / "fuzz.npz"
    bad.write_bytes(bytes(buf))
    outcome = _load_outcome(bad, mdp, state)
    OUTCOMES.setdefault(kind, {}).setdefault(outcome, 0)
    OUTCOMES[kind][outcome] += 1


def _rewrite(path, out, header_change=None, array_change=None, version=None):
    with np.load(path) as z:
        arrays = dict(z)
    header = json.loads(bytes(arrays.pop("header")).decode())
    if version is not None:
        header["format_version"] = version
        if version == 1:
            header.pop("state_sha256", None)
    if header_change:
        header_change(header)
    if array_change:
        array_change(arrays)
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(out, **arrays)
    return out


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


def _pop(key):
    return lambda d: d.pop(key)


@pytest.mark.parametrize("header_change,array_change,version,match", [
    (_pop("class"), None, None, "no 'class'"),
    (_pop("mdp"), None, None, "no 'mdp'"),
    (_set("options", None), None, None, "'options' must be a dict"),
    (_set("options", {"bogus": 1}), None, None, "saved options"),
    (_set("options", {"num_samples": 2.5}), None, None, "num_samples"),
    (_set("seed", 1.5), None, None, "'seed' must be a int"),
    (_set("seed", -1), None, None, "seed"),
    (_set("format_version", "1"), None, None, "format_version '1' is not supported"),
    (_set("format_version", 99), None, None, "format_version 99"),
    (_set("class", "Nope"), None, None, "unknown learner class"),
    (_set("method", "rifom"), None, None, "method 'rifom' does not match"),
    (lambda h: h["mdp"].pop("fingerprint"), None, None, "fingerprint"),
    (lambda h: h["mdp"].__setitem__("num_states", "19"), None, None, "num_states"),
    (None, _set("state/num_sessions", np.array(-5)), None, "checksum"),
    (None, _set("state/num_sessions", np.array(-5)), 1, "num_sessions: values must be"),
    (None, _set("state/extra", np.zeros(3)), 1, "unexpected \\['extra'\\]"),
    (None, _pop("state/theta"), 1, "missing \\['theta'\\]"),
    (None, _set("state/constraint_counts", np.zeros((3, 3))), 1, "shape \\(3, 3\\)"),
    (None, _set("state/theta", np.zeros(11, np.float32)), 1, "dtype torch.float32"),
    (None, _set("state/theta", np.full(11, np.nan)), 1, "finite"),
    (None, _set("state/reliability", np.full(11, 1.5)), 1, "in \\[0, 1\\]"),
    (None, _set("state/conf_counts", -np.ones(29)), 1, "non-negative"),
    (None, _set("state/num_trajectories", np.array(1)), 1, "less than num_sessions"),
    (None, _set("state/horizon", np.array(0)), 1, "state/horizon=0"),
    (None, _set("state/horizon", np.array(10**9)), 1, "state/horizon"),
    (None, _set("state/num_sessions", np.array(0)), 1, "num_sessions=0"),
    (None, _set("state/num_sessions", np.array(2.0)), 1, "dtype"),
    (None, _set("other", np.zeros(2)), 1, "unexpected arrays"),
    (None, _set("state/theta", np.array(["a"] * 11)), 1, "dtype"),
])
def test_inconsistent_files_are_refused(tmp_path, mdp, saved, header_change, array_change,
                                        version, match):
    path, _, _ = saved
    bad = _rewrite(path, tmp_path / "bad.npz", header_change, array_change, version)
    with pytest.raises(LearnerStateError, match=match) as e:
        RIMEO.load(bad, mdp)
    assert e.value.path == str(bad) and e.value.field


def test_version_1_files_still_load(tmp_path, mdp, saved):
    path, _, state = saved
    v1 = _rewrite(path, tmp_path / "v1.npz", version=1)
    assert _same_state(RIMEO.load(v1, mdp).state.to_arrays(), state)
    assert STATE_VERSION == 3


def test_load_path_errors(tmp_path, mdp, saved):
    with pytest.raises(LearnerStateError, match="not found"):
        RIMEO.load(tmp_path / "missing.npz", mdp)
    with pytest.raises(LearnerStateError, match="not a regular file"):
        RIMEO.load(tmp_path, mdp)
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(LearnerStateError, match="corrupt"):
        RIMEO.load(tmp_path / "empty.npz", mdp)
    np.savez(tmp_path / "obj.npz", header=np.array([{"a": 1}], dtype=object))
    with pytest.raises(LearnerStateError, match="object arrays"):
        RIMEO.load(tmp_path / "obj.npz", mdp)
    with pytest.raises(MDPValidationError, match="path"):
        RIMEO.load(None, mdp)


@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_state_arrays(tmp_path, mdp, saved, stream, data):
    """A version-1 file (no checksum) with one state array replaced by an arbitrary one:
    refused, or loaded and then usable (a session raises nothing but typed errors)."""
    import hypothesis.extra.numpy as hnp

    path, _, state = saved
    name = data.draw(st.sampled_from(sorted(state)))
    ref = state[name].numpy()
    dtype = data.draw(st.sampled_from([ref.dtype, np.float32, np.int64, np.bool_,
                                       np.float64]))
    shape = data.draw(st.sampled_from([ref.shape, (), (2,), ref.shape[:-1] or (1,)]))
    arr = data.draw(hnp.arrays(dtype, shape))
    bad = _rewrite(path, tmp_path / "a.npz", array_change=_set(f"state/{name}", arr),
                   version=1)
    try:
        learner = RIMEO.load(bad, mdp)
    except LearnerStateError:
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            learner.session(stream[2])
        except RimeoError:
            pass


def test_fuzz_outcomes_cover_both_cases():
    """Bit flips mostly fail, but some (zip timestamps, padding) load the same state."""
    if not OUTCOMES:
        pytest.skip("run with the fuzz test")
    assert sum(v.get("error", 0) for v in OUTCOMES.values()) > 0
    print("checkpoint fuzz outcomes:", OUTCOMES)


# ---------------------------------------------------------------------- SIGKILL
KILL_SCRIPT = textwrap.dedent("""
    import json, os, random, signal, sys, time
    import torch
    torch.set_num_threads(1)
    sys.path.insert(0, sys.argv[2])
    from rimeo_ppl.data import load_trajectories, save_trajectories
    from rimeo_ppl.learners import I2RL, IncrementalLearner
    import rimeo_ppl.domains.onion_sorting as onion
    d = sys.argv[1]
    kills = int(sys.argv[3])
    mdp = onion.mdp()
    g = torch.Generator().manual_seed(0)
    data = [onion.simulate(2, 3, 0.2, g)[0] for _ in range(2)]
    a = I2RL(mdp); a.session(data[0])
    b = I2RL(mdp); b.session(data[0]); b.session(data[1])
    ckpt, traj = os.path.join(d, "state.npz"), os.path.join(d, "demo.jsonl")
    a.save(ckpt); save_trajectories(traj, data[0])
    rng = random.Random(1)
    orphans = 0
    for k in range(kills):
        pid = os.fork()
        if pid == 0:
            i = 0
            while True:
                (a if i % 2 else b).save(ckpt)
                save_trajectories(traj, data[i % 2])
                i += 1
        time.sleep(rng.uniform(0.002, 0.06))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        orphans += sum(n.endswith(".tmp") for n in os.listdir(d))
        s = IncrementalLearner.load(ckpt, mdp).state.to_arrays()
        same = [all(torch.equal(s[x], ref.state.to_arrays()[x]) for x in s) for ref in (a, b)]
        assert any(same), "the checkpoint holds neither the old nor the new state"
        assert load_trajectories(traj) in (data[0], data[1])
        a.save(ckpt); save_trajectories(traj, data[0])  # the next save cleans up
        left = [n for n in os.listdir(d) if n.endswith(".tmp")]
        assert not left, left
    print(json.dumps({"kills": kills, "orphans_before_next_save": orphans}))
""")


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork and SIGKILL")
def test_sigkill_during_save_loses_nothing(tmp_path):
    root = Path(__file__).resolve().parents[2]
    script = tmp_path / "kill.py"
    script.write_text(KILL_SCRIPT)
    work = tmp_path / "work"
    work.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, str(script), str(work), str(root), "12"],
                         capture_output=True, text=True, timeout=300, env=env, cwd=root)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["kills"] == 12
    print("SIGKILL loop:", result)


# ---------------------------------------------------------------------- regressions
def test_rifom_discount_09999_mdp_horizon(mdp):
    """Issue 13: at discount 0.9999 with horizon='mdp' the soft policy iteration's
    residual sat at the round-off floor just above the acceptance threshold, and session
    2 raised ConvergenceError."""
    m = TabularMDP(mdp.transitions, mdp.reward_features, mdp.initial, 0.9999,
                   obs_features=mdp.obs_features, allowed=mdp.allowed)
    g = torch.Generator().manual_seed(1)
    stream = [onion.simulate(5, 3, 0.2, g)[0] for _ in range(3)]
    learner = RIFOM(m, horizon="mdp", seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the IRL solve may stop at its cap
        for s in stream:
            res = learner.session(s)
    assert learner.num_sessions == 3 and torch.isfinite(res.theta).all()
