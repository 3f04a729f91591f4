"""Simulation benchmark: recording demonstrations in the PyBullet domains.

Prints one JSON object per line.

Onion sorting (:mod:`rimeo_ppl.domains.onion_sorting.sim`):

* ``onion_record``: wall time of ``record_demonstrations(40, 3)`` (the paper's setting of
  many short trajectories; target < 60 s on the project's 2-core CPU), including building
  the scene, and the demonstration steps per second it implies;
* ``onion_steps``: steps per second of a longer recording (10 trajectories of length 10),
  with the share of time spent rendering (TinyRenderer) and the mean number of rendered
  frames per step;
* ``onion_sorting``: wall time of ``evaluate_sorting`` on the expert policy (6 collections
  of 4 onions) and its counts.

Perimeter patrol: see the marked section at the bottom (to be added with its simulation).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/simulation.py           # everything
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/simulation.py --only onion_record
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import pybullet as p


def _machine() -> dict:
    return {"cpu": platform.processor() or platform.machine(),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "omp_threads": os.environ.get("OMP_NUM_THREADS")}


# ---------------------------------------------------------------------- onion sorting
def onion_record(seed: int = 0, trajectories: int = 40, length: int = 3) -> dict:
    from rimeo_ppl.domains.onion_sorting import sim

    t0 = time.perf_counter()
    noisy, truth = sim.record_demonstrations(trajectories, length, seed=seed)
    wall = time.perf_counter() - t0
    steps = trajectories * length
    agree = sum(int(((n.states == t.states) & (n.actions == t.actions)).sum())
                for n, t in zip(noisy, truth))
    return {"benchmark": "onion_record", "trajectories": trajectories, "length": length,
            "seconds": round(wall, 2), "target_seconds": 60, "meets_target": wall < 60,
            "steps_per_second": round(steps / wall, 2),
            "pair_accuracy": round(agree / steps, 3),
            "mean_confidence": round(float(sum(float(n.confidence.sum()) for n in noisy)
                                           / steps), 3), **_machine()}


def onion_steps(seed: int = 1, trajectories: int = 10, length: int = 10) -> dict:
    from rimeo_ppl.domains.onion_sorting import perception as P
    from rimeo_ppl.domains.onion_sorting import sim

    calls = {"n": 0, "t": 0.0}
    original = P.Camera.render

    def timed_render(self, client):
        t = time.perf_counter()
        out = original(self, client)
        calls["t"] += time.perf_counter() - t
        calls["n"] += 1
        return out

    P.Camera.render = timed_render
    try:
        with sim.OnionScene(seed) as scene:
            calls.update(n=0, t=0.0)
            t0 = time.perf_counter()
            sim.demonstration_steps(trajectories, length, seed=seed, scene=scene)
            wall = time.perf_counter() - t0
    finally:
        P.Camera.render = original
    steps = trajectories * length
    cam = P.Camera()
    return {"benchmark": "onion_steps", "steps": steps, "seconds": round(wall, 2),
            "steps_per_second": round(steps / wall, 2),
            "seconds_per_step": round(wall / steps, 3), "target_seconds_per_step": 0.5,
            "render_share": round(calls["t"] / wall, 3),
            "frames_per_step": round(calls["n"] / steps, 2),
            "ms_per_frame": round(1000 * calls["t"] / max(calls["n"], 1), 1),
            "resolution": [cam.width, cam.height], "pybullet": p.getAPIVersion(),
            **_machine()}


def onion_sorting(seed: int = 0) -> dict:
    from rimeo_ppl.domains.onion_sorting import sim
    from rimeo_ppl.domains.onion_sorting.mdp import expert_policy

    t0 = time.perf_counter()
    res = sim.evaluate_sorting(expert_policy(), collections=6, onions_per_collection=4,
                               blemished=2, seed=seed)
    wall = time.perf_counter() - t0
    return {"benchmark": "onion_sorting", "policy": "expert", "seconds": round(wall, 2),
            **{k: (round(v, 3) if isinstance(v, float) else v)
               for k, v in res.to_dict().items()}, **_machine()}


# ---------------------------------------------------------------------- perimeter patrol
# Perimeter patrol (rimeo_ppl.domains.perimeter_patrol.sim):
# * patrol_record: record_demonstrations(40, 20) with the expert: wall time (scene
#   included), simulated steps per second, observed (in-view) steps per second, the in-view
#   fraction, segments, pair / state / action accuracy and mean confidence;
# * patrol_breach: evaluate_breach(20 trials) with the expert's and a uniform policy as the
#   prediction: wall time and success rates.
def patrol_record(seed: int = 0, trajectories: int = 40, length: int = 20) -> dict:
    from rimeo_ppl.domains.perimeter_patrol import sim

    t0 = time.perf_counter()
    records = sim.demonstration_steps(trajectories, length, seed=seed)
    wall = time.perf_counter() - t0
    steps = trajectories * length
    obs = [r for tr in records for r in tr if r.in_view]
    n = max(len(obs), 1)
    segments = sum(len(sim.in_view_segments(tr)) for tr in records)
    return {"benchmark": "patrol_record", "trajectories": trajectories, "length": length,
            "seconds": round(wall, 3), "steps_per_second": round(steps / wall, 1),
            "observed_steps_per_second": round(len(obs) / wall, 1),
            "in_view_fraction": round(len(obs) / steps, 3), "segments": segments,
            "pair_accuracy": round(sum(r.perceived.state == r.true_state
                                       and r.perceived.action == r.true_action
                                       for r in obs) / n, 3),
            "state_accuracy": round(sum(r.perceived.state == r.true_state for r in obs) / n, 3),
            "action_accuracy": round(sum(r.perceived.action == r.true_action
                                         for r in obs) / n, 3),
            "mean_confidence": round(sum(r.perceived.confidence for r in obs) / n, 3),
            **_machine()}


def patrol_breach(seed: int = 0, trials: int = 20) -> dict:
    import torch

    from rimeo_ppl.domains.perimeter_patrol import sim
    from rimeo_ppl.domains.perimeter_patrol.mdp import expert_policy

    uniform = torch.full((124, 4), 0.25, dtype=torch.float64)
    out = {"benchmark": "patrol_breach", "trials": trials}
    t0 = time.perf_counter()
    for name, pol in (("expert", expert_policy()), ("uniform", uniform)):
        t = time.perf_counter()
        res = sim.evaluate_breach(pol, trials=trials, seed=seed)
        out[f"{name}_success_rate"] = res.success_rate
        out[f"{name}_detections"] = res.detections
        out[f"{name}_timeouts"] = res.timeouts
        out[f"{name}_seconds"] = round(time.perf_counter() - t, 3)
    out["seconds"] = round(time.perf_counter() - t0, 3)
    return {**out, **_machine()}


PATROL_BENCHMARKS: dict = {"patrol_record": patrol_record, "patrol_breach": patrol_breach}


ONION_BENCHMARKS = {"onion_record": onion_record, "onion_steps": onion_steps,
                    "onion_sorting": onion_sorting}


def main(argv=None) -> None:
    benches = {**ONION_BENCHMARKS, **PATROL_BENCHMARKS}
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", choices=list(benches), default=None)
    args = ap.parse_args(argv)
    for name in args.only or list(benches):
        print(json.dumps(benches[name]()), flush=True)


if __name__ == "__main__":
    main()
