"""imitation's AIRL (PPO generator) beside our tabular AIRL on onion sorting (issue 6).

Optional: needs the ``peers`` extra (``imitation==1.0.1``, which brings stable-baselines3
and gymnasium 0.29).  Without it the script prints
``{"bench": "peers_airl", "available": false, "reason": ...}`` and exits 0.

Data: the onion-sim run of ``benchmarks/methods.py`` -- 20 sessions of 2 simulated
trajectories of length 3 (40 trajectories, 120 steps), noise 0.3 -- drawn once from
``--seed``.  ``--data noisy`` uses the perceived pairs (what the learners see),
``--data truth`` the ground-truth pairs of the same roll-outs, ``--data noisy,truth``
both (one pair of rows each).

* **imitation** (``imitation.algorithms.adversarial.airl.AIRL``): the 40 trajectories in
  one batch.  Environment: ``rimeo/OnionSorting-v0`` (``rimeo_ppl.domains.gym_envs``), episodes
  truncated after the demonstrations' length (3 steps: imitation requires one horizon for
  demonstrations and roll-outs, and the generator then visits the states of the data's
  time steps, as our AIRL's time-weighted occupancy does), observations one-hot
  (:class:`OneHotObservation`, ``Box(0, 1, (S,))``).  An imitation ``Trajectory`` needs
  ``len(acts) + 1`` observations: step ``t < T - 1`` takes the next *observed* state
  ``s_{t+1}``; the last step's successor is drawn from the environment's dynamics
  ``T(. | s_{T-1}, a_{T-1})`` (a disallowed observed pair is the environment's no-op: the
  state stays) with a generator seeded from ``--seed`` -- the sampled counterpart of our
  AIRL's ``last_step="expected"``.  ``terminal=True`` (the environment truncates there).
  Reward net ``BasicShapedRewardNet`` (discount = the MDP's 0.99), generator
  ``stable_baselines3.PPO("MlpPolicy")`` with ``gamma`` 0.99, trained for
  ``--timesteps`` environment steps.  Evaluation: the PPO policy's action probabilities
  in every MDP state (one-hot input) -> an ``[S, A]`` policy -> LBA against the expert
  (disallowed actions ignored, as for every learner).
* **ours** (``make_learner("airl", mdp)``): the same data as 20 sessions of 2; the final
  session's policy.

One JSON line per (implementation, data): LBA, seconds (training only), and for
imitation its settings.

    /tmp/peers/bin/python benchmarks/peers_airl.py [--timesteps 60000] [--seed 0]
        [--data noisy,truth]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

SESSIONS, PER_SESSION, LENGTH, NOISE = 20, 2, 3, 0.3


def _unavailable(reason: str) -> int:
    print(json.dumps({"bench": "peers_airl", "available": False, "reason": reason}))
    return 0


def _demonstrations(seed: int):
    """``(noisy, truth)``: lists of ``SESSIONS`` sessions of ``PER_SESSION`` trajectories."""
    import torch

    import rimeo_ppl.domains.onion_sorting as onion

    g = torch.Generator().manual_seed(10_007 * seed + 17)
    noisy, truth = [], []
    for _ in range(SESSIONS):
        n, t = onion.simulate(PER_SESSION, LENGTH, NOISE, g)
        noisy.append(n)
        truth.append(t)
    return noisy, truth


def _to_imitation(trajectories, env, rng, num_states: int):
    """Our trajectories -> imitation ``Trajectory`` objects with one-hot observations.

    ``obs[t] = onehot(s_t)`` for ``t < T``; ``obs[T] = onehot(s')`` with ``s' ~
    env.transitions[s_{T-1}, a_{T-1}]`` (the environment's dynamics, no-op for a
    disallowed pair)."""
    import numpy as np
    from imitation.data import types

    eye = np.eye(num_states, dtype=np.float32)
    out = []
    for traj in trajectories:
        s = traj.states.numpy().astype(np.int64)
        a = traj.actions.numpy().astype(np.int64)
        last = int(rng.choice(num_states, p=env.transitions[s[-1], a[-1]]))
        obs = eye[np.append(s, last)]
        out.append(types.Trajectory(obs=obs, acts=a, infos=None, terminal=True))
    return out


def _run_imitation(demos, args, seed: int, mdp, expert):
    import gymnasium as gym
    import numpy as np
    import torch
    from imitation.algorithms.adversarial.airl import AIRL
    from imitation.rewards.reward_nets import BasicShapedRewardNet
    from imitation.util import logger as imit_logger
    from imitation.util.networks import RunningNorm
    from imitation.util.util import make_vec_env
    from stable_baselines3 import PPO

    from rimeo_ppl.metrics import learned_behavior_accuracy

    S = mdp.num_states
    gamma = float(mdp.discount)

    class OneHotObservation(gym.ObservationWrapper):
        """``Discrete(S)`` state index -> ``float32`` one-hot ``Box(0, 1, (S,))``."""

        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Box(0.0, 1.0, (S,), dtype=np.float32)
            self._eye = np.eye(S, dtype=np.float32)

        def observation(self, observation):
            return self._eye[int(observation)]

    torch.manual_seed(seed)
    venv = make_vec_env("rimeo/OnionSorting-v0", rng=np.random.default_rng(seed),
                        n_envs=args.n_envs, max_episode_steps=LENGTH,
                        post_wrappers=[lambda env, _i: OneHotObservation(env)])
    learner = PPO("MlpPolicy", venv, gamma=gamma, n_steps=args.n_steps,
                  batch_size=args.ppo_batch, n_epochs=10, learning_rate=args.ppo_lr,
                  ent_coef=args.ent_coef, seed=seed, verbose=0, device="cpu")
    reward_net = BasicShapedRewardNet(venv.observation_space, venv.action_space,
                                      normalize_input_layer=RunningNorm,
                                      discount_factor=gamma)
    log_dir = os.path.join(args.log_dir, f"seed{seed}")
    trainer = AIRL(demonstrations=demos, demo_batch_size=args.demo_batch,
                   gen_replay_buffer_capacity=args.n_envs * args.n_steps,
                   n_disc_updates_per_round=args.disc_updates, venv=venv, gen_algo=learner,
                   reward_net=reward_net, log_dir=log_dir,
                   custom_logger=imit_logger.configure(log_dir, format_strs=[]))
    t0 = time.perf_counter()
    trainer.train(args.timesteps)
    seconds = time.perf_counter() - t0
    with torch.no_grad():
        obs = torch.eye(S, dtype=torch.float32)
        probs = learner.policy.get_distribution(obs).distribution.probs
    policy = probs.to(torch.float64)
    lba = learned_behavior_accuracy(policy, expert, mdp)
    venv.close()
    return lba, seconds, policy


def _run_ours(sessions, seed: int, mdp, expert):
    from rimeo_ppl.learners import make_learner
    from rimeo_ppl.metrics import learned_behavior_accuracy

    learner = make_learner("airl", mdp, seed=seed)
    seconds = sum(learner.session(s).seconds for s in sessions)
    policy = learner.history[-1].policy
    return learned_behavior_accuracy(policy, expert, mdp), seconds, policy


def _wrong_states(policy, expert, mdp) -> list[str]:
    """Names of the states whose most probable allowed action is not the expert's."""
    learned = policy.masked_fill(~mdp.allowed, float("-inf")).argmax(-1)
    target = expert.masked_fill(~mdp.allowed, float("-inf")).argmax(-1)
    return [mdp.state_names[i] for i in (learned != target).nonzero().flatten().tolist()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=60_000,
                    help="imitation AIRL: environment steps in all (generator)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", default="noisy,truth", help="noisy, truth or noisy,truth")
    ap.add_argument("--n-envs", type=int, default=8)
    ap.add_argument("--n-steps", type=int, default=48, help="PPO steps per env per round")
    ap.add_argument("--ppo-batch", type=int, default=64)
    ap.add_argument("--ppo-lr", type=float, default=1e-3)
    ap.add_argument("--ent-coef", type=float, default=0.0)
    ap.add_argument("--demo-batch", type=int, default=60,
                    help="expert transitions per discriminator batch (<= 120)")
    ap.add_argument("--disc-updates", type=int, default=4,
                    help="discriminator updates per round")
    ap.add_argument("--log-dir", default=os.path.join("/tmp", "peers_airl_logs"))
    args = ap.parse_args(argv)
    kinds = [k for k in args.data.split(",") if k]
    if not kinds or any(k not in ("noisy", "truth") for k in kinds):
        ap.error("--data: noisy, truth or noisy,truth")
    os.environ.setdefault("TQDM_DISABLE", "1")  # imitation's per-round progress bar
    try:
        import imitation  # noqa: F401
        import stable_baselines3  # noqa: F401
        from imitation.algorithms.adversarial.airl import AIRL  # noqa: F401
    except ImportError as exc:  # the optional `peers` extra is missing
        return _unavailable(f"{type(exc).__name__}: {exc}")
    try:
        import gymnasium  # noqa: F401

        import rimeo_ppl.domains.gym_envs  # noqa: F401  (registers the ids)
    except ImportError as exc:
        return _unavailable(f"{type(exc).__name__}: {exc}")

    import numpy as np
    import torch

    import rimeo_ppl.domains.onion_sorting as onion

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", category=UserWarning)
    mdp, expert = onion.mdp(), onion.expert_policy()
    env = rimeo_ppl.domains.gym_envs.make_onion_sorting_env()
    noisy, truth = _demonstrations(args.seed)
    data = {"noisy": noisy, "truth": truth}
    common = {"bench": "peers_airl", "domain": "onion_sorting", "sessions": SESSIONS,
              "trajectories_per_session": PER_SESSION, "length": LENGTH, "noise": NOISE,
              "seed": args.seed}
    for kind in kinds:
        sessions = data[kind]
        flat = [t for s in sessions for t in s]
        rng = np.random.default_rng(args.seed)
        demos = _to_imitation(flat, env, rng, mdp.num_states)
        visited = len({int(x) for t in flat for x in t.states})
        common_kind = {**common, "data": kind, "states_in_data": visited,
                       "num_states": mdp.num_states}
        lba, seconds, policy = _run_imitation(demos, args, args.seed, mdp, expert)
        print(json.dumps({**common_kind, "impl": "imitation-1.0.1-airl-ppo",
                          "available": True, "lba": lba, "seconds": seconds,
                          "wrong_states": _wrong_states(policy, expert, mdp),
                          "timesteps": args.timesteps, "n_envs": args.n_envs,
                          "n_steps": args.n_steps, "demo_batch_size": args.demo_batch,
                          "disc_updates_per_round": args.disc_updates,
                          "batch": "all 40 trajectories at once"}), flush=True)
        lba, seconds, policy = _run_ours(sessions, args.seed, mdp, expert)
        print(json.dumps({**common_kind, "impl": "rimeo_ppl-airl-tabular",
                          "available": True, "lba": lba, "seconds": seconds,
                          "wrong_states": _wrong_states(policy, expert, mdp),
                          "batch": f"{SESSIONS} sessions of {PER_SESSION}"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
