"""First-call cost: what the first learner call in a fresh process pays beyond the second.

Prints one JSON object per line, each measured in a fresh Python process:

* ``import``: ``import rimeo_ppl`` (and ``rimeo_ppl.learners``);
* ``optimizer``: the first ``torch.optim`` optimizer of a process (torch imports
  ``torch._dynamo`` then), alone;
* ``session`` per method: the first and the second session of the same size on
  FrozenLake 4x4 (gymnasium), and their difference, ``extra_first_seconds``; ``warmed``:
  the same after :func:`rimeo_ppl.learners.warm_up` (what is left).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/first_call.py [--methods rimeo,rimeo-ml]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap

_SESSION = textwrap.dedent("""
    import json, time, warnings
    warnings.filterwarnings("ignore")
    t0 = time.perf_counter()
    import rimeo_ppl
    from rimeo_ppl.learners import make_learner, warm_up
    t_import = time.perf_counter() - t0
    import gymnasium as gym
    from rimeo_ppl.interop import from_gymnasium
    prob = from_gymnasium(gym.make("FrozenLake-v1"), discount=0.95)
    first, second = prob.simulate(4, 20, seed=0), prob.simulate(4, 20, seed=1)
    t_warm = None
    if WARM:
        t0 = time.perf_counter(); warm_up(); t_warm = time.perf_counter() - t0
    learner = make_learner(METHOD, prob.mdp(), seed=0)
    t0 = time.perf_counter(); learner.session(first[0]); a = time.perf_counter() - t0
    learner = make_learner(METHOD, prob.mdp(), seed=0)
    t0 = time.perf_counter(); learner.session(second[0]); b = time.perf_counter() - t0
    print(json.dumps({"import": t_import, "warm_up": t_warm, "first": a, "second": b}))
""")

_OPTIMIZER = textwrap.dedent("""
    import json, time
    import torch
    t0 = time.perf_counter()
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])
    print(json.dumps({"seconds": time.perf_counter() - t0}))
""")


def _run(code: str) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="rimeo,rimeo-ml,rifom,mlirl")
    args = ap.parse_args()
    opt = _run(_OPTIMIZER)
    print(json.dumps({"benchmark": "first_call", "what": "optimizer",
                      "seconds": round(opt["seconds"], 3)}))
    for method in args.methods.split(","):
        for warm in (False, True):
            r = _run(f"METHOD = {method!r}\nWARM = {warm}\n" + _SESSION)
            print(json.dumps({"benchmark": "first_call", "what": "session", "method": method,
                              "warmed": warm, "import_seconds": round(r["import"], 3),
                              "warm_up_seconds": None if r["warm_up"] is None
                              else round(r["warm_up"], 3),
                              "first_seconds": round(r["first"], 3),
                              "second_seconds": round(r["second"], 3),
                              "extra_first_seconds": round(r["first"] - r["second"], 3)}))


if __name__ == "__main__":
    main()
