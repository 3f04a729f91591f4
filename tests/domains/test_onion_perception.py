"""Camera perception of the onion-sorting scene: geometry against PyBullet's own matrices,
3-D localization from depth + segmentation, the blemish classifier, the valid-pair rule,
the paper's confusion mechanisms, and per-factor accuracy / calibration (printed)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from rimeo_ppl.domains.onion_sorting import perception as P
from rimeo_ppl.domains.onion_sorting import sim, training
from rimeo_ppl.domains.onion_sorting.mdp import (
    ACTIONS,
    EE_LOCATIONS,
    ONION_LOCATIONS,
    factored,
    mdp,
)


@pytest.fixture(scope="module")
def scene():
    with sim.OnionScene(seed=21) as sc:
        yield sc


def _quiet_perceiver(scene, seed=0, **kw):
    kw = {"pixel_noise": 0.0, "depth_noise": 0.0, "rgb_noise": 0.0, **kw}
    return sim._perceiver(scene, seed, **kw)


def test_camera_projection_matches_pybullet_matrices():
    cam = P.Camera()
    V = np.asarray(cam.view).reshape(4, 4).T  # pybullet matrices are column-major
    Pm = np.asarray(cam.projection).reshape(4, 4).T
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = np.array([rng.uniform(0.1, 0.7), rng.uniform(-0.4, 0.4), rng.uniform(0, 0.5)])
        clip = Pm @ V @ np.append(x, 1.0)
        ndc = clip[:3] / clip[3]
        col, row, z = cam.project(x)
        # PyBullet's matrices are single precision: agreement to ~1e-5 pixels / metres.
        assert col == pytest.approx((ndc[0] + 1) * cam.width / 2 - 0.5, abs=1e-4)
        assert row == pytest.approx((1 - ndc[1]) * cam.height / 2 - 0.5, abs=1e-4)
        assert z == pytest.approx(-(V @ np.append(x, 1.0))[2], abs=1e-5)
        np.testing.assert_allclose(cam.unproject(np.asarray(col), np.asarray(row),
                                                 np.asarray(z)), x, atol=1e-9)


def test_rendered_depth_and_segmentation_locate_the_onion(scene):
    per = _quiet_perceiver(scene)
    fm = factored()
    for st in [("conveyor", "unknown", "home"), ("home", "unknown", "home"),
               ("eye", "bad", "eye"), ("bin", "unknown", "bin"),
               ("placed", "unknown", "conveyor")]:
        for a in scene.setup(st):
            scene.execute(a, force_success=True)
        fr = scene.render()
        assert fr.rgb.shape == (scene.camera.height, scene.camera.width, 3)
        per.tracked = scene.current.body
        est = per.frame_estimate(fr)
        true = scene.onion_position(scene.current)
        assert np.linalg.norm(est.onion_xyz - true) < 0.02, (st, est.onion_xyz, true)
        assert np.linalg.norm(est.ee_xyz - scene.grasp_point()[0]) < 0.05, st
        assert ONION_LOCATIONS[int(est.q_onion.argmax())] == st[0]
        assert EE_LOCATIONS[int(est.q_ee.argmax())] == st[2]
        assert fm.index[st] is not None


def test_region_posterior_rule():
    regions = P.ONION_REGIONS
    q = P.region_posterior(None, regions, 0.03)
    np.testing.assert_allclose(q, 1 / len(regions))
    for name, box in regions.items():
        q = P.region_posterior(box.center, regions, 0.03)
        assert q.sum() == pytest.approx(1.0)
        assert list(regions)[int(q.argmax())] == name
    # Between home and eye the posterior is split (the hover / eye ambiguity).
    mid = (np.asarray(P.HOME) + np.asarray(P.EYE)) / 2
    q = P.region_posterior(mid, regions, 0.03)
    names = list(regions)
    assert q[names.index("home")] > 0.2 and q[names.index("eye")] > 0.2


def test_fit_logistic_matches_scipy():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, 3)) * [1.0, 2.0, 0.5] + [0.0, 1.0, -1.0]
    logit = 1.5 * x[:, 0] - 0.7 * x[:, 1] + 0.3
    y = (rng.random(200) < 1 / (1 + np.exp(-logit))).astype(float)
    clf = training.fit_logistic(x, y, l2=1e-2)
    mean, scale = x.mean(0), x.std(0)
    z = np.concatenate([(x - mean) / scale, np.ones((200, 1))], 1)

    def loss(w):
        f = z @ w
        return np.sum(np.logaddexp(0, f) - y * f) + 0.5 * 1e-2 * 200 * np.sum(w[:-1] ** 2)

    ref = minimize(loss, np.zeros(4), method="BFGS", options={"gtol": 1e-10}).x
    np.testing.assert_allclose(clf.weights, ref[:-1], atol=1e-5)
    assert clf.bias == pytest.approx(ref[-1], abs=1e-5)
    np.testing.assert_allclose(clf.prob(x), 1 / (1 + np.exp(-(z @ ref))), atol=1e-6)


def test_packaged_classifier_is_current_and_round_trips(tmp_path):
    """The shipped asset matches PERCEPTION_VERSION (else: regenerate it with
    ``python -m rimeo_ppl.domains.onion_sorting.training``); write + load is exact; a
    stale, corrupt or missing file is refused with the command to regenerate it."""
    clf = P.blemish_classifier()
    assert json.loads(P.CLASSIFIER_ASSET.read_text())["version"] == P.PERCEPTION_VERSION
    path = training.write_blemish_classifier(clf, tmp_path / "clf.json")
    loaded = P.load_blemish_classifier(path)
    x = np.array([[0.0, 0.05, 0.3], [0.2, 0.25, 0.9]])
    np.testing.assert_allclose(loaded.prob(x), clf.prob(x), rtol=1e-12)
    d = clf.to_dict()
    d["version"] = -1
    path.write_text(json.dumps(d))
    with pytest.raises(P.ClassifierAssetError, match="version -1.*onion_sorting.training"):
        P.load_blemish_classifier(path)
    path.write_text("{not json")
    with pytest.raises(P.ClassifierAssetError, match="unreadable"):
        P.load_blemish_classifier(path)
    with pytest.raises(P.ClassifierAssetError, match="missing"):
        P.load_blemish_classifier(tmp_path / "nope.json")


def test_choose_pair_is_the_best_valid_pair_by_enumeration():
    fm = factored()
    m = mdp()
    rng = np.random.default_rng(5)
    for trial in range(30):
        qo, qp, qe, qa = (rng.dirichlet(np.ones(n) * 0.5) for n in (5, 3, 4, 5))
        if trial == 0:  # per-factor arg-maxes form an invalid state: onion in bin, bad
            qo, qp = np.array([.05, .05, .8, .05, .05]), np.array([.8, .1, .1])
        s, a, c = P.choose_pair(m, fm.states, qo, qp, qe, qa)
        assert bool(m.allowed[s, a])
        scores = {}
        for si, (o, pr, e) in enumerate(fm.states):
            for ai in range(len(ACTIONS)):
                if m.allowed[si, ai]:
                    scores[si, ai] = (qo[ONION_LOCATIONS.index(o)] * qp[P.PREDICTIONS.index(pr)]
                                      * qe[EE_LOCATIONS.index(e)] * qa[ai])
        best = max(scores, key=scores.get)
        assert (s, a) == best
        assert c == pytest.approx(scores[best] / sum(scores.values()), rel=1e-12)
        assert 0 < c <= 1


def test_hover_is_sometimes_seen_as_eye(scene):
    """Fig. 1(b) bottom: an onion held in the hover region perceived at the eye."""
    for a in scene.setup(("home", "unknown", "home")):
        scene.execute(a, force_success=True)
    fr = scene.render()
    per = sim._perceiver(scene, 3)
    per.tracked = scene.current.body
    eye = ONION_LOCATIONS.index("eye")
    seen = [int(per.frame_estimate(fr).q_onion.argmax()) == eye for _ in range(300)]
    rate = float(np.mean(seen))
    print(f"hover perceived as eye: {rate:.3f}")
    assert 0.01 < rate < 0.4


def test_blemish_visible_only_from_some_sides(scene):
    """Fig. 1(b) top: a blemish facing away from the camera is not seen; rotating the
    onion during the inspection shows it."""
    clf = P.blemish_classifier()
    probs = {True: [], False: []}
    inspected = []
    for _ in range(6):
        for visible in (True, False):
            scene.clear()
            onion = scene.free_onion()
            scene.spawn(onion, (sim.BELT_CENTER_X, P.PICK_Y, sim.ONION_Z), True,
                         visible=visible)
            scene.current = onion
            per = _quiet_perceiver(scene)
            per.start(scene.render(), onion.body)
            probs[visible].append(float(clf.prob(per.pooled_features)))
            if not visible:
                res = scene.execute("Pick", force_success=True)
                per.observe_step(res.key_frames, res.after)
                res = scene.execute("Inspect", force_success=True)
                per.observe_step(res.key_frames, res.after)
                inspected.append(float(clf.prob(per.pooled_features)))
    print("P(blemished) facing the camera:", np.round(probs[True], 2),
          "facing away:", np.round(probs[False], 2), "after inspection:",
          np.round(inspected, 2))
    assert np.mean(probs[True]) > 0.7
    assert np.mean(probs[False]) < 0.5
    assert np.mean(inspected) > np.mean(probs[False]) + 0.2


def test_blemish_classifier_on_a_fresh_rendered_set():
    x, y = sim.render_blemish_examples(60, seed=2024)
    prob = P.blemish_classifier().prob(x)
    pred = prob > 0.5
    conf = np.where(pred, prob, 1 - prob)
    ok = pred == (y > 0.5)
    ece = P.expected_calibration_error(conf, ok)
    print(f"blemish classifier: accuracy {ok.mean():.3f}, confidence on correct "
          f"{conf[ok].mean():.3f}, on wrong {conf[~ok].mean():.3f}, ECE {ece:.3f}")
    assert 0.65 < ok.mean() < 1.0  # well above chance, but real noise
    assert conf[ok].mean() > conf[~ok].mean()
    assert ece < 0.2


def test_per_factor_accuracy_and_calibration():
    rep = sim.perception_report(num_trajectories=16, length=3, seed=77, blemish_examples=0)
    print("perception report:", json.dumps(rep, indent=1))
    chance = {"onion": 1 / 5, "prediction": 1 / 3, "ee": 1 / 4, "action": 1 / 5}
    for f, c in chance.items():
        assert rep[f]["accuracy"] > c + 0.3, f
        assert 0 < rep[f]["mean_confidence"] <= 1
    pair = rep["pair"]
    assert 0.5 < pair["accuracy"] < 1.0  # real noise
    assert pair["confidence_correct"] > pair["confidence_wrong"]
    assert rep["steps"] == 48


def test_perceived_pairs_are_valid_with_scores_in_range():
    m = mdp()
    steps = sim.demonstration_steps(3, 3, seed=9)
    for tr in steps:
        for r in tr:
            st = r.perceived
            assert bool(m.allowed[st.state, st.action])
            assert 0 < st.confidence <= 1
            np.testing.assert_allclose(st.q_action.sum(), 1.0)
            for q in (st.before.q_onion, st.before.q_prediction, st.before.q_ee):
                assert q.min() >= 0 and q.sum() == pytest.approx(1.0)
    assert torch.is_tensor(m.valid_pairs)
