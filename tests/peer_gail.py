"""AILRS against GAIL on the same highway, the same demonstrations and the same env-step budgets.

The paper's case for AILRS is that GAIL, with TRPO or PPO inside, "requires a large amount of
data". This script measures it on the paper's task with the peer library a user would pick:
imitation 1.0.1's `GAIL` (a PPO generator from stable-baselines3 2.2.1 and a `BasicRewardNet`,
the hyperparameters of imitation's documented GAIL example, 8 envs stepped as one `HighwayBatch`
through an SB3 VecEnv, `sb3_highway`: imitation 1.0.1 needs gymnasium 0.29, older than the
vector env of ailrs/Highway-v0), against `ailrs.train` with the experiment's settings
(`ailrs.Config`: N = K = 32, alpha = 0.025, nu = 0.05). Training episodes start from seeds below
2**31 for both (GAIL's from PPO's seed + b), apart from the demonstrations' and evaluation's.

Both learn from the same 20 demonstration episodes, recorded here by our expert exactly as
`python ailrs.py` records them (16 rays, 12 vehicles, 40 s; the digest printed is that of the
state-action pairs ailrs.py trains on), and both are scored by `ailrs.evaluate` on its 20 held-out
episodes after the same numbers of env steps. An env step is one decision step of one training
episode, counted the same way for both: AILRS's 2N rollouts an iteration, GAIL's PPO rollouts
(n_steps x 8 envs a round). Neither count includes the demonstrations or the evaluations. Each
method is scored at the end of the iteration (AILRS) or round (GAIL) nearest each budget; the
table prints the exact count. Wall and CPU seconds are those of training alone (evaluation
excluded), one thread each (torch.set_num_threads(1); AILRS with workers=1).

The peer's packages are never needed by the project; install them into a separate venv:

    python3 -m venv ../venv-peer && . ../venv-peer/bin/activate
    pip install torch==2.13.0 imitation==1.0.1 stable-baselines3==2.2.1 && pip install -e .
    nice -n 10 python tests/peer_gail.py                       # 50k to 1M steps, seeds 0 and 1
    python tests/peer_gail.py --budgets 20000 --seeds 0        # a smoke run, a few minutes

Prints a line as each (method, seed, budget) is scored, and appends it to --results; then the
table. Stopped (Ctrl-C, SIGTERM), it prints the table of the budgets it reached; `--table FILE`
prints it again. The full run takes over an hour of CPU (GAIL about 1,900 s a million env steps
and seed, AILRS about 250 s); `--jobs 4` runs the four (method, seed) jobs at once, each in its
own process.
"""

import argparse
import dataclasses
import json
import multiprocessing
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # the project's modules

import ailrs  # noqa: E402
from expert import Expert  # noqa: E402
from highway import HighwayBatch, Terminated, run_command_line  # noqa: E402

BUDGETS = (50_000, 100_000, 200_000, 500_000, 1_000_000)
PEER = "pip install torch==2.13.0 imitation==1.0.1 stable-baselines3==2.2.1"

# imitation's documented GAIL example (docs/algorithms/gail.rst of imitation 1.0.1), on 8 envs.
N_ENVS = 8
PEER_EVAL_EPISODES = 20   # held-out episodes a score (the experiment's default is more)
PPO_SETTINGS = dict(batch_size=64, ent_coef=0.0, learning_rate=0.0004, gamma=0.95, n_epochs=5)
GAIL_SETTINGS = dict(demo_batch_size=1024, gen_replay_buffer_capacity=512,
                     n_disc_updates_per_round=8)


class Clock:
    """Wall and CPU seconds of training, with the evaluations' share taken out."""

    def __init__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        self.paused_wall = self.paused_cpu = 0.0

    def elapsed(self):
        return (time.perf_counter() - self.wall - self.paused_wall,
                time.process_time() - self.cpu - self.paused_cpu)

    def evaluate(self, score):
        """Run score() off the clock; returns its result."""
        wall, cpu = time.perf_counter(), time.process_time()
        result = score()
        self.paused_wall += time.perf_counter() - wall
        self.paused_cpu += time.process_time() - cpu
        return result


def score(env, policy, expert, config):
    """Agreement and collisions per 100 episodes on `evaluate`'s held-out episodes."""
    m = ailrs.evaluate(env, policy, expert, config.eval_episodes)
    return float(np.mean(m["agreement"])), 100.0 * float(np.mean(m["collision"]))


def row(method, seed, budget, steps, elapsed, scored, results):
    """A scored row: printed, and appended to the `results` file as one JSON line (one write,
    so the jobs' lines never mix), where the table is read from, even after an interruption.
    `elapsed` is (wall, CPU) seconds of training up to `steps`."""
    (wall, cpu), (agreement, collisions) = elapsed, scored
    line = dict(method=method, seed=seed, budget=budget, steps=int(steps), agreement=agreement,
                collisions=collisions, wall=wall, cpu=cpu)
    print(f"{method} seed {seed}: {steps:,} env steps (budget {budget:,}): agreement "
          f"{agreement:.2f}, collisions/100 {collisions:.0f}, {wall:.0f} s wall, {cpu:.0f} s CPU",
          flush=True)
    fd = os.open(results, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (json.dumps(line) + "\n").encode())
    finally:
        os.close(fd)
    return line


class _Done(Exception):
    """Raised by the AILRS callback once the last budget is scored."""


def run_ailrs(seed, budgets, demos, config, results):
    """AILRS with the experiment's settings, scored at the iteration nearest each budget."""
    env = ailrs.make_highway(config)
    expert = Expert.for_env(env)
    # iters: train's largest; the callback stops the run at the last budget
    settings = dict(ailrs.train_settings(ailrs.Config(seed=seed)), iters=10**6)
    per_iteration = 2 * settings["n_directions"]
    todo, rows, last = sorted(budgets), [], {"steps": 0, "policy": None, "elapsed": None}
    clock = Clock()

    def callback(state, record):
        steps = last["steps"] + int(round(record["episode_length_mean"] * per_iteration))
        elapsed = clock.elapsed()
        while todo and steps >= todo[0]:
            budget = todo.pop(0)
            nearer_before = (last["policy"] is not None
                             and budget - last["steps"] < steps - budget)
            policy, at, took = ((last["policy"], last["steps"], last["elapsed"]) if nearer_before
                                else (state.policy(), steps, elapsed))
            rows.append(row("AILRS", seed, budget, at, took,
                            clock.evaluate(lambda: score(env, policy, expert, config)), results))
        last.update(steps=steps, policy=state.policy(), elapsed=elapsed)
        if not todo:
            raise _Done()

    try:
        ailrs.train(ailrs.highway_maker(config), demos, workers=1, callback=callback, **settings)
    except _Done:
        pass
    return rows


def sb3_highway(num_envs, config):
    """stable-baselines3's VecEnv over one `HighwayBatch`, with SB3's autoreset: an episode
    that ends is reset at once (its generator continued) and its last observation goes to
    info["terminal_observation"]. Episode b starts from seed (PPO's seed) + b."""
    import gymnasium
    from stable_baselines3.common.vec_env import VecEnv

    class HighwayVecEnv(VecEnv):
        def __init__(self):
            self.batch = HighwayBatch(num_envs, **config)
            n = self.batch.observation_space.shape[0]
            super().__init__(num_envs, gymnasium.spaces.Box(0.0, 1.0, (n,), np.float32),
                             gymnasium.spaces.Discrete(self.batch.action_space.n))
            self._actions = None

        def reset(self):
            obs, _ = self.batch.reset(seeds=self._seeds)
            self._reset_seeds()
            return obs

        def step_async(self, actions):
            self._actions = np.asarray(actions, dtype=np.int64).reshape(num_envs)

        def step_wait(self):
            obs, rewards, terminated, truncated, _ = self.batch.step(self._actions)
            dones = terminated | truncated
            infos = [{} for _ in range(num_envs)]
            for b in np.flatnonzero(dones):
                infos[b]["terminal_observation"] = obs[b].copy()
                infos[b]["TimeLimit.truncated"] = bool(truncated[b] and not terminated[b])
                obs[b], _ = self.batch.reset_episode(int(b))
            return obs, rewards.astype(np.float32), dones, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self.batch, attr_name)] * len(self._get_indices(indices))

        def set_attr(self, attr_name, value, indices=None):
            raise AttributeError("the highway's VecEnv has no settable attributes")

        def env_method(self, method_name, *args, indices=None, **kwargs):
            raise AttributeError("the highway's VecEnv has no per-env methods")

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._get_indices(indices))

    return HighwayVecEnv()


def trajectories(demos, config):
    """The demonstrations as imitation's Trajectories, each with its final observation (which
    `Demonstrations` leaves out), found by replaying the episode's actions from its seed."""
    from imitation.data.types import Trajectory
    env = ailrs.make_highway(config)
    out = []
    for (obs, actions), seed in zip(demos.episodes(), demos.seeds):
        replayed = [env.reset(seed=int(seed))[0]]
        for action in actions:
            replayed.append(env.step(int(action))[0])
        replayed = np.array(replayed, dtype=np.float32)
        if not np.array_equal(replayed[:-1], obs):
            raise RuntimeError(f"replaying demonstration seed {seed} gave other observations")
        out.append(Trajectory(obs=replayed, acts=np.asarray(actions), infos=None, terminal=True))
    return out


class _PPOPolicy:
    """A trained PPO's greedy action, batched for `evaluate`."""

    def __init__(self, model):
        self.model = model

    def act_batch(self, observations):
        return self.model.predict(np.asarray(observations, dtype=np.float32),
                                  deterministic=True)[0]

    def __call__(self, obs):
        return int(self.act_batch(np.asarray(obs)[None])[0])


def run_gail(seed, budgets, demos, config, results):
    """imitation's GAIL (its documented example), scored after the round nearest each budget."""
    import torch
    from imitation.algorithms.adversarial.gail import GAIL
    from imitation.rewards.reward_nets import BasicRewardNet
    from imitation.util import logger as imitation_logger
    from imitation.util.networks import RunningNorm
    from stable_baselines3 import PPO
    from stable_baselines3.ppo import MlpPolicy

    torch.set_num_threads(1)
    env = ailrs.make_highway(config)
    expert = Expert.for_env(env)
    demo_trajectories = trajectories(demos, config)
    clock = Clock()
    venv = sb3_highway(N_ENVS, ailrs.env_config(config))
    learner = PPO(env=venv, policy=MlpPolicy, seed=seed, device="cpu", **PPO_SETTINGS)
    reward_net = BasicRewardNet(observation_space=venv.observation_space,
                                action_space=venv.action_space,
                                normalize_input_layer=RunningNorm)
    with tempfile.TemporaryDirectory() as folder:
        gail = GAIL(demonstrations=demo_trajectories, venv=venv, gen_algo=learner,
                    reward_net=reward_net, allow_variable_horizon=True,   # collisions end early
                    custom_logger=imitation_logger.configure(folder, format_strs=[]),
                    **GAIL_SETTINGS)
        per_round = gail.gen_train_timesteps
        at_round = {}                          # round -> the budgets scored after it
        for budget in sorted(budgets):
            at_round.setdefault(max(1, int(round(budget / per_round))), []).append(budget)
        rows = []

        def callback(r):                       # r = 0 after the first round
            for budget in at_round.get(r + 1, []):
                rows.append(row("GAIL", seed, budget, (r + 1) * per_round, clock.elapsed(),
                                clock.evaluate(lambda: score(env, _PPOPolicy(learner), expert,
                                                             config)), results))

        gail.train(max(at_round) * per_round, callback=callback)
    return rows


def run_job(job):
    method, seed, budgets, config, demos, results = job
    return (run_ailrs if method == "AILRS" else run_gail)(seed, budgets, demos, config, results)


def read_results(path):
    """The rows a run has written to its results file so far."""
    if not os.path.exists(path):
        return []
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def format_table(rows, budgets, seeds):
    """The head-to-head as a markdown table: agreement (collisions per 100 episodes) for each
    seed, at each budget, with the env steps each method was scored at; then CPU seconds per
    million env steps."""
    by = {(r["method"], r["seed"], r["budget"]): r for r in rows}
    seed_text = " / ".join(f"seed {s}" for s in seeds)
    lines = [f"| env steps (AILRS; GAIL) | AILRS {seed_text}: agreement (collisions/100) "
             f"| GAIL {seed_text}: agreement (collisions/100) |", "| --- | --- | --- |"]
    for budget in sorted(budgets):
        cells, steps = [], []
        for method in ("AILRS", "GAIL"):
            got = [by.get((method, s, budget)) for s in seeds]
            cells.append(" / ".join("—" if r is None else
                                    f"{r['agreement']:.2f} ({r['collisions']:.0f})" for r in got))
            steps.append("/".join("—" if r is None else f"{r['steps']:,}" for r in got))
        lines.append(f"| {budget:,} ({steps[0]}; {steps[1]}) | {cells[0]} | {cells[1]} |")
    lines.append("")
    for method in ("AILRS", "GAIL"):
        for s in seeds:
            done = [r for r in rows if r["method"] == method and r["seed"] == s]
            if done:
                last = max(done, key=lambda r: r["steps"])
                lines.append(f"{method} seed {s}: {last['wall']:.0f} s wall, {last['cpu']:.0f} s "
                             f"CPU for {last['steps']:,} env steps ({1e6 * last['cpu'] / last['steps']:.0f}"
                             f" CPU s per million)")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budgets", type=int, nargs="+", default=list(BUDGETS),
                        help="env-step budgets to score at (default: 50k to 1M)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--methods", nargs="+", choices=["AILRS", "GAIL"],
                        default=["AILRS", "GAIL"])
    parser.add_argument("--jobs", type=int, default=1,
                        help="(method, seed) jobs run at once, each in its own process")
    parser.add_argument("--results", default="peer_gail.jsonl",
                        help="file the scored rows are appended to (default peer_gail.jsonl; "
                             "emptied first)")
    parser.add_argument("--table", metavar="RESULTS",
                        help="only print the table of a results file a run wrote")
    args = parser.parse_args(argv)
    if min(args.budgets) < 1 or min(args.seeds) < 0 or args.jobs < 1:
        parser.exit(2, "peer_gail.py: error: budgets and --jobs must be >= 1, seeds >= 0\n")
    if args.table:
        rows = read_results(args.table)
        print(format_table(rows, sorted({r["budget"] for r in rows}),
                           sorted({r["seed"] for r in rows})))
        return 0
    if "GAIL" in args.methods:
        try:
            import imitation  # noqa: F401
            import stable_baselines3  # noqa: F401
            import torch  # noqa: F401
        except ImportError as error:
            parser.exit(2, f"peer_gail.py: error: GAIL needs the peer's packages ({error.name} "
                           f"is missing): {PEER} (in a separate venv; see the docstring)\n")
    # Scored on 20 held-out episodes, as the figures of the README and the key were measured
    # (a GAIL run is an hour here): the experiment's default is more, for its intervals.
    config = dataclasses.replace(ailrs.Config(), eval_episodes=PEER_EVAL_EPISODES)
    demos = ailrs.record_demonstrations(config)   # as python ailrs.py records them
    print(f"demonstrations: {len(demos)} expert episodes, {len(demos.actions)} pairs, sha256 "
          f"{demos_sha256(demos)[:16]}; {config.n_rays} rays, {config.vehicles} vehicles, "
          f"{config.episode_seconds:g} s; scored on {config.eval_episodes} held-out episodes",
          flush=True)
    open(args.results, "w").close()
    jobs = [(method, seed, args.budgets, config, demos, args.results)
            for method in sorted(args.methods, reverse=True) for seed in args.seeds]  # GAIL first
    started, ending = time.perf_counter(), 0
    try:
        if args.jobs == 1:
            for job in jobs:
                run_job(job)
        else:
            with multiprocessing.get_context("spawn").Pool(args.jobs, maxtasksperchild=1) as pool:
                pool.map(run_job, jobs, chunksize=1)
    except KeyboardInterrupt as stop:        # Ctrl-C, or SIGTERM (see run_command_line)
        ending = 143 if isinstance(stop, Terminated) else 130
    print(f"\nAILRS against GAIL ({time.perf_counter() - started:.0f} s in all"
          + ("" if not ending else "; stopped: budgets not reached are —") + ")\n")
    print(format_table(read_results(args.results), args.budgets, args.seeds))
    return ending



def demos_sha256(demos):
    """SHA-256 of demonstrations as `ailrs.train` sees them (float64 states, int64 actions)."""
    import hashlib
    digest = hashlib.sha256(np.ascontiguousarray(demos.observations, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(demos.actions, dtype=np.int64).tobytes())
    return digest.hexdigest()


if __name__ == "__main__":
    raise SystemExit(run_command_line("peer_gail.py", main))
