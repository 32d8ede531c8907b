"""HighwayBatch against Highway, and the trainer's batched rollouts against its one-by-one path:
bit for bit, collisions included."""

import functools

import numpy as np
import pytest

import ailrs
from drives import SEEDS, default_drives, drives
from highway import CAR_LENGTH, CAR_WIDTH, CONTACT_RADIUS, Highway, HighwayBatch
from wrappers import OneByOne


@pytest.mark.parametrize("config, collisions", [
    (dict(), 0),                                                             # the defaults
    # dense: crashes, three of these seeds' within the first 13 s (40 s episodes cost twice
    # the stepping and crash no more; vehicles are recycled, or find no free lane, throughout)
    (dict(n_rays=16, vehicles=36, lanes=3, traffic_kmh=(60.0, 120.0), episode_seconds=20.0), 2),
])
def test_each_episode_of_a_batch_is_the_single_env_bit_for_bit(config, collisions):
    # The single env's episodes of the defaults are shared with test_highway.py's fuzz.
    expected = default_drives() if config == {} else drives(config)
    rngs = [np.random.default_rng(1000 + seed) for seed in SEEDS]
    batch = HighwayBatch(len(SEEDS), **config)
    obs, info = batch.reset(seeds=SEEDS)
    t = 0
    for b in range(len(SEEDS)):
        np.testing.assert_array_equal(obs[b], expected[b][0][0])
        assert batch.info_of(b, info) == expected[b][0][4]
    while not batch.done.all():
        running = ~batch.done
        actions = np.array([rng.integers(5) if running[b] else 0 for b, rng in enumerate(rngs)])
        obs, rewards, terminated, truncated, info = batch.step(actions)
        t += 1
        for b in np.flatnonzero(running):
            want_obs, want_reward, want_term, want_trunc, want_info = expected[b][t]
            np.testing.assert_array_equal(obs[b], want_obs)
            assert rewards[b] == want_reward and terminated[b] == want_term
            assert truncated[b] == want_trunc
            got_info = batch.info_of(b, info)
            assert got_info == want_info and all(
                type(got_info[k]) is type(want_info[k]) for k in want_info)
        for b in np.flatnonzero(~running):   # an ended episode stays as it was
            assert rewards[b] == 0.0 and not terminated[b] and not truncated[b]
    assert all(t + 1 >= len(e) for e in expected)
    assert sum(e[-1][4]["collision"] for e in expected) >= collisions


def test_resetting_one_episode_leaves_the_others_alone():
    batch = HighwayBatch(3, n_rays=8)
    batch.reset(seeds=[1, 2, 3])
    for _ in range(4):
        batch.step(np.array([1, 3, 0]))
    x_before = batch.x.copy()
    obs, info = batch.reset_episode(1, seed=7)
    np.testing.assert_array_equal(batch.x[[0, 2]], x_before[[0, 2]])
    fresh = Highway(n_rays=8)
    want, want_info = fresh.reset(seed=7)
    np.testing.assert_array_equal(obs, want)
    assert batch.info_of(0, info) == want_info


def test_contact_radius_covers_every_touching_pair():
    # Two boxes that touch have centres closer than their half-diagonals; the sync rule rests
    # on it. Check against random poses of two 5 m x 2 m boxes by separating-axis geometry.
    rng = np.random.default_rng(0)

    def corners(x, y, angle):
        c, s = np.cos(angle), np.sin(angle)
        local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [CAR_LENGTH / 2, CAR_WIDTH / 2]
        return local @ np.array([[c, s], [-s, c]]) + [x, y]

    def overlap(a, b):
        for poly in (a, b):
            for k in range(4):
                edge = poly[(k + 1) % 4] - poly[k]
                axis = np.array([-edge[1], edge[0]])
                pa, pb = a @ axis, b @ axis
                if pa.max() < pb.min() or pb.max() < pa.min():
                    return False
        return True

    touching = 0
    for _ in range(1500):
        pose = rng.uniform([-8, -8, -0.3], [8, 8, 0.3])
        if overlap(corners(0.0, 0.0, rng.uniform(-0.3, 0.3)), corners(*pose)):
            touching += 1
            assert np.hypot(pose[0], pose[1]) < CONTACT_RADIUS
    assert touching > 100


def test_batch_bad_input():
    with pytest.raises(ValueError, match="size"):
        HighwayBatch(0)
    batch = HighwayBatch(2, n_rays=8)
    with pytest.raises(RuntimeError, match="reset"):
        batch.step(np.array([0, 0]))
    with pytest.raises(ValueError, match="one seed per episode"):
        batch.reset(seeds=[1])
    batch.reset(seeds=[1, 2])
    with pytest.raises(ValueError, match="one action per episode"):
        batch.step(np.array([0, 0, 0]))
    with pytest.raises(ValueError, match="0 KEEP"):
        batch.step(np.array([0, 7]))
    with pytest.raises(ValueError, match="0 KEEP"):
        batch.step([0, 1.5])


SMALL = dict(n_rays=8, vehicles=8, episode_seconds=8.0)


def test_rollout_batch_equals_rollout():
    env = Highway(**SMALL)
    rng = np.random.default_rng(3)
    mu, sigma = rng.uniform(0, 1, 14), rng.uniform(0.01, 0.2, 14)
    policies = [ailrs.LinearPolicy(rng.standard_normal((5, 14)), mu, sigma) for _ in range(12)]
    seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=12)]
    for max_steps in (None, 5):
        batched = ailrs.rollout_batch(env.batch_of(12), policies, seeds=seeds,
                                      max_steps=max_steps)
        for policy, seed, got in zip(policies, seeds, batched):
            want = ailrs.rollout(env, policy, seed=seed, max_steps=max_steps)
            np.testing.assert_array_equal(got.observations, want.observations)
            np.testing.assert_array_equal(got.actions, want.actions)
            assert (got.env_return, got.length, got.last_info) == (want.env_return,
                                                                 want.length, want.last_info)


def test_run_episodes_equals_run_episode():
    # `evaluate` scores every policy with expert.run_episodes (a batch); each episode must be the
    # one expert.run_episode gives, for a policy with act_batch and for a plain callable.
    from expert import Expert, run_episode, run_episodes
    env = Highway(**SMALL)
    rng = np.random.default_rng(4)
    linear = ailrs.LinearPolicy(rng.standard_normal((5, 14)), rng.uniform(0, 1, 14),
                                rng.uniform(0.01, 0.2, 14))
    seeds = [7, 8, 9, 10]
    for policy, one in ((Expert.for_env(env), None), (linear, linear.act)):
        for seed, (obs, actions, metrics) in zip(seeds, run_episodes(env, policy, seeds)):
            want_obs, want_actions, want_metrics = run_episode(env, one or policy, seed)
            np.testing.assert_array_equal(obs, want_obs)
            np.testing.assert_array_equal(actions, want_actions)
            assert metrics == want_metrics


def test_batched_training_equals_one_by_one_and_any_workers():
    env = Highway(**SMALL)
    from expert import Expert, record
    demos = record(env, Expert.for_env(env), 2, ailrs.DEMO_SEED_BASE)
    kwargs = dict(iters=2, n_directions=4, top_k=4, seed=5)
    one_by_one, history = ailrs.train(functools.partial(OneByOne, **SMALL), demos, **kwargs)
    for workers in (1, 2):
        batched, batched_history = ailrs.train(functools.partial(Highway, **SMALL), demos,
                                               workers=workers, **kwargs)
        np.testing.assert_array_equal(batched.theta, one_by_one.theta)
        np.testing.assert_array_equal(batched.mu, one_by_one.mu)
        np.testing.assert_array_equal(batched.sigma, one_by_one.sigma)
        drop = ("seconds",)
        assert [{k: v for k, v in r.items() if k not in drop} for r in batched_history] == \
            [{k: v for k, v in r.items() if k not in drop} for r in history]
