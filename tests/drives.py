"""Random drives of the highway: every step of Highway episodes under random actions. The
default highway's are made once for the whole test run (`default_drives`, seconds of
stepping): test_batch.py compares HighwayBatch with them bit for bit, and test_highway.py's fuzz
checks every step's output."""

import functools

import numpy as np

from highway import Highway

SEEDS = list(range(40, 52))


def drives(config, seeds=SEEDS, action_seed_base=1000):
    """[every step's (obs, reward, terminated, truncated, info) of each seed's episode], on one
    Highway(**config) reset for each seed in turn, the first step being the reset's (obs, 0.0,
    False, False, info); the actions drawn from np.random.default_rng(action_seed_base + seed)."""
    env = Highway(**config)
    episodes = []
    for seed in seeds:
        actions = np.random.default_rng(action_seed_base + seed)
        obs, info = env.reset(seed=seed)
        steps = [(obs, 0.0, False, False, info)]
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(int(actions.integers(5)))
            steps.append((obs, reward, terminated, truncated, info))
            done = terminated or truncated
        episodes.append(steps)
    return episodes


@functools.cache
def default_drives():
    """drives({}) of SEEDS, made once (the callers only read them)."""
    return drives({})
