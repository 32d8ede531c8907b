"""AILRS on a gymnasium classic-control environment (the `gymnasium` exercise of EXERCISES.md).

Needs gymnasium (``pip install gymnasium``), which the project itself never does: `ailrs.train`
takes any environment with gymnasium's reset/step API and a discrete action space.

    python tests/gym_example.py                      # CartPole-v1, seed 0
    python tests/gym_example.py --seed 1 --iters 60

The expert is a hand-written controller that keeps the pole up for the 500 steps of every
episode: push towards the side the pole falls to, pole angle + 0.5 x its angular velocity.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # the project's modules

import ailrs  # noqa: E402

EXPERTS = {"CartPole-v1": lambda obs: int(obs[2] + 0.5 * obs[3] > 0)}


def episodes(env, act, seeds):
    """[(observations, actions, return)] of `act` (obs -> action) from each env seed."""
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        states, actions, total, done = [], [], 0.0, False
        while not done:
            action = act(obs)
            states.append(np.asarray(obs, dtype=np.float64))
            actions.append(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
        out.append((np.array(states), np.array(actions, dtype=np.int64), total))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPole-v1", choices=sorted(EXPERTS))
    parser.add_argument("--iters", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        import gymnasium
    except ImportError:
        parser.exit(2, "tests/gym_example.py: error: needs gymnasium: pip install gymnasium\n")
    env, expert = gymnasium.make(args.env), EXPERTS[args.env]
    demos = episodes(env, expert, range(10**4, 10**4 + 10))
    observations = np.concatenate([d[0] for d in demos])
    actions = np.concatenate([d[1] for d in demos])
    print(f"{args.env}: the expert's return {np.mean([d[2] for d in demos]):.0f} over 10 "
          f"demonstration episodes ({len(actions)} pairs)")
    started = time.perf_counter()
    policy, history = ailrs.train(lambda: gymnasium.make(args.env), (observations, actions),
                                  iters=args.iters, n_directions=16, top_k=16, step_size=0.025,
                                  noise=0.05, seed=args.seed)
    held_out = episodes(env, policy.act, range(2 * 10**4, 2 * 10**4 + 10))
    agreement = np.mean(np.concatenate([[expert(s) for s in d[0]] == d[1] for d in held_out]))
    print(f"AILRS after {args.iters} iterations ({time.perf_counter() - started:.0f} s): "
          f"return {np.mean([d[2] for d in held_out]):.0f} (min {min(d[2] for d in held_out):.0f}) "
          f"and agreement {agreement:.3f} on 10 held-out episodes; the untrained policy's return: "
          f"{np.mean([d[2] for d in episodes(env, ailrs.LinearPolicy.initial(2, 4).act, range(5))]):.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
