"""Fitting the blemish classifier (apart from its use in :mod:`.perception`).

The perception loads the fitted classifier from the package data
``assets/blemish_classifier.json``; this module renders labelled onions in the scene,
fits the logistic regression and writes that file.  Regenerate it after changing the
scene's appearance or the features (and bump ``perception.PERCEPTION_VERSION``)::

    python -m rimeo_ppl.domains.onion_sorting.training        # about 15 s
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from rimeo_ppl.data import atomic_write

from . import primitives
from .geometry import BELT_CENTER_X, ONION_Z, PICK_Y
from .perception import BLEMISH_FEATURES, CLASSIFIER_ASSET, BlemishClassifier
from .scene import OnionScene, make_perceiver

__all__ = [
    "fit_blemish_classifier",
    "fit_logistic",
    "render_blemish_examples",
    "write_blemish_classifier",
]


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-2,
                 info: Mapping | None = None) -> BlemishClassifier:
    """Fit a logistic regression (Newton's method, L2 penalty on the weights)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    mean = x.mean(0)
    scale = np.where(x.std(0) > 1e-9, x.std(0), 1.0)
    z = np.concatenate([(x - mean) / scale, np.ones((len(x), 1))], 1)
    w = np.zeros(z.shape[1])
    reg = np.full(z.shape[1], l2 * len(x))
    reg[-1] = 0.0
    for _ in range(100):
        pr = 1 / (1 + np.exp(-(z @ w)))
        grad = z.T @ (pr - y) + reg * w
        hess = (z * (pr * (1 - pr))[:, None]).T @ z + np.diag(reg) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return BlemishClassifier(tuple(float(v) for v in mean), tuple(float(v) for v in scale),
                             tuple(float(v) for v in w[:-1]), float(w[-1]), dict(info or {}))


#: A classifier that is never used to decide (examples need only the pooled features).
_DUMMY_CLASSIFIER = BlemishClassifier((0.0,) * 3, (1.0,) * 3, (0.0,) * 3, 0.0)


def render_blemish_examples(num_examples: int, seed: int = 0
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Rendered labelled onions for the blemish classifier: ``(features [n, F], labels [n])``.

    Half the onions are blemished; each is shown in a random orientation in one of three
    ways, as the perception meets them: waiting on the belt (one view), held at home (one
    view) or inspected at the eye (three wrist angles); features are pooled over views
    as in :class:`.perception.Perceiver`.  Deterministic under ``seed``.
    """
    xs, ys = [], []
    with OnionScene(seed) as scene:
        rng = np.random.default_rng([int(seed), 9])
        perceiver = make_perceiver(scene, seed, classifier=_DUMMY_CLASSIFIER)
        for i in range(num_examples):
            bad = bool(i % 2)
            mode = ("belt", "home", "eye")[int(rng.integers(3))]
            scene.clear()
            onion = scene.free_onion()
            scene.spawn(onion, (BELT_CENTER_X, PICK_Y, ONION_Z), bad, visible=None)
            scene.current = onion
            frames = []
            if mode == "belt":
                scene.arm.move_hand(scene.region_pose("home"), steps=1)
                frames.append(scene.render())
            else:
                scene.arm.move_hand(scene.onion_position(onion), steps=1)
                scene.grasp(onion)
                scene.hand_at = "home"
                scene.arm.move_hand(scene.region_pose("home"), steps=1)
                if mode == "home":
                    frames.append(scene.render())
                else:
                    res = primitives.inspect(scene, force_success=True)
                    frames.extend(res.key_frames + (res.after,))
            perceiver.start(frames[0], onion.body)
            perceiver.prime(frames[1:])
            feats = perceiver.pooled_features
            if feats is None:
                feats = np.zeros(len(BLEMISH_FEATURES))
            xs.append(feats)
            ys.append(float(bad))
    return np.asarray(xs), np.asarray(ys)


def fit_blemish_classifier(num_examples: int = 320, seed: int = 12345) -> BlemishClassifier:
    """Fit the classifier on :func:`render_blemish_examples` (the packaged one's sizes)."""
    x, y = render_blemish_examples(num_examples, seed=seed)
    clf = fit_logistic(x, y)
    acc = float(np.mean((clf.prob(x) > 0.5) == (y > 0.5)))
    return BlemishClassifier(clf.mean, clf.scale, clf.weights, clf.bias,
                             {"num_examples": int(num_examples), "seed": int(seed),
                              "train_accuracy": acc})


def write_blemish_classifier(clf: BlemishClassifier,
                             path: str | os.PathLike = CLASSIFIER_ASSET) -> Path:
    """Write ``clf`` (JSON, atomically) where :func:`.perception.load_blemish_classifier`
    reads it; the default is the package's asset."""
    text = json.dumps(clf.to_dict(), indent=1) + "\n"
    atomic_write(Path(path), lambda fh: fh.write(text.encode()))
    return Path(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rimeo_ppl.domains.onion_sorting.training",
        description="Fit the blemish classifier on rendered onions and write it.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--examples", type=int, default=320, help="rendered onions")
    parser.add_argument("--seed", type=int, default=12345, help="scene seed")
    parser.add_argument("--out", default=str(CLASSIFIER_ASSET), help="output JSON file")
    args = parser.parse_args(argv)
    clf = fit_blemish_classifier(args.examples, args.seed)
    print(f"wrote {write_blemish_classifier(clf, args.out)} "
          f"(train accuracy {clf.info['train_accuracy']:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
