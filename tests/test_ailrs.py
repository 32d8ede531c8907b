"""Tests of Algorithm 1 in ailrs.py, each against an independent reference."""

import dataclasses
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import ailrs
from gradcheck import assert_gradient
from toy_env import ToyEnv, agreement, expert_action, expert_demos

ROOT = Path(__file__).resolve().parent.parent
HISTORY_KEYS = {"iteration", "d_expert", "d_policy", "reward_mean", "reward_max", "disc_loss",
                "sigma_r", "episode_length_mean", "env_return_mean", "seconds"}


def without_timing(history):
    """History records without the wall-clock field, which differs between runs."""
    return [{k: v for k, v in record.items() if k != "seconds"} for record in history]


# ------------------------------------------------------------------------------ ars_update ---

def test_ars_update_hand_computed_with_tie_broken_by_index():
    theta = np.array([[1.0, 2.0]])
    deltas = np.array([[[1.0, 0.0]], [[0.0, 1.0]], [[1.0, 1.0]], [[2.0, -1.0]]])
    r_plus = np.array([2.0, 3.0, 1.0, 0.0])
    r_minus = np.array([0.0, 1.0, 2.0, 1.0])
    # max(r+, r-) = [2, 3, 2, 1]: K = 2 keeps direction 1 (3) and, of the tie 0 / 2 at 2, the
    # lower index 0. Kept returns {3, 1, 2, 0}: mean 1.5, sigma_R = sqrt(1.25).
    # Sum: (3 - 1) [0, 1] + (2 - 0) [1, 0] = [2, 2]; step alpha / (N sigma_R) = 0.1 / (4 sqrt 1.25).
    # theta_new = [1, 2] + 0.2 / 4.47213595 * [1, 1] = [1.04472136, 2.04472136].
    new = ailrs.ars_update(theta, deltas, r_plus, r_minus, step_size=0.1, top_k=2)
    np.testing.assert_allclose(new, [[1.04472136, 2.04472136]], rtol=1e-5)   # the sheet's
    assert list(ailrs.top_directions(r_plus, r_minus, 2)) == [1, 0]
    np.testing.assert_array_equal(theta, [[1.0, 2.0]])   # input untouched


def assert_exactly_k_best_first_ties_to_the_lower_index(kept, r_plus, r_minus, top_k):
    """The rule of `top_directions`, checked without sorting: K distinct indices whose scores
    max(r+, r-) never rise, a tie in the lower index first, and no index left out that beats
    the last kept one or ties it at a lower index."""
    score = np.maximum(r_plus, r_minus)
    kept = [int(i) for i in kept]
    assert len(kept) == top_k and len(set(kept)) == top_k, kept
    for first, second in zip(kept, kept[1:]):
        assert (score[first], -first) > (score[second], -second), (kept, score)
    last = kept[-1]
    for i in sorted(set(range(len(score))) - set(kept)):
        assert (score[i], -i) < (score[last], -last), (i, kept, score)


def test_top_directions_exactly_k_best_first_ties_to_the_lower_index():
    r_plus, r_minus = np.array([1.0, 1.0, 2.0, 2.0]), np.array([0.0, 0.0, 0.0, 1.0])
    assert [int(i) for i in ailrs.top_directions(r_plus, r_minus, 1)] == [2]
    assert [int(i) for i in ailrs.top_directions(r_plus, r_minus, 3)] == [2, 3, 0]
    assert [int(i) for i in ailrs.top_directions(r_plus, r_minus, 4)] == [2, 3, 0, 1]
    # Many ties among many directions, as the oracle reward gives them (whole numbers): an
    # unstable sort (numpy's default) or a partition (np.argpartition) breaks the rule here.
    rng = np.random.default_rng(12)
    for n in (5, 17, 32, 64, 200):
        for _ in range(4):
            r_plus = rng.integers(0, 4, size=n).astype(float)
            r_minus = rng.integers(0, 4, size=n).astype(float)
            for top_k in sorted({1, 2, n // 3 + 1, n - 1, n} - {0}):
                kept = ailrs.top_directions(r_plus, r_minus, top_k)
                assert_exactly_k_best_first_ties_to_the_lower_index(kept, r_plus, r_minus, top_k)


def test_ars_update_steps_along_the_lower_index_of_a_tie():
    # max(r+, r-) = [1, 1, 2, 2]: K = 1 keeps direction 2 (index 2, not 3). Kept returns {2, 0}:
    # sigma_R = 1; theta + alpha / (N sigma_R) (2 - 0) delta_2 = theta + 0.1 / 4 * 2 * delta_2.
    theta = np.zeros((1, 2))
    deltas = np.array([[[1.0, 0.0]], [[0.0, 1.0]], [[1.0, 1.0]], [[-1.0, 3.0]]])
    r_plus, r_minus = np.array([1.0, 1.0, 2.0, 2.0]), np.array([0.0, 0.0, 0.0, 1.0])
    new = ailrs.ars_update(theta, deltas, r_plus, r_minus, step_size=0.1, top_k=1)
    np.testing.assert_allclose(new, [[0.05, 0.05]], rtol=1e-5)   # the sheet's tolerance


def test_ars_update_k_equals_n_all_directions():
    theta = np.zeros((1, 2))
    deltas = np.array([[[1.0, 0.0]], [[0.0, 1.0]], [[1.0, 1.0]]])
    r_plus, r_minus = np.array([1.0, 0.0, 2.0]), np.array([0.0, 2.0, 2.0])
    # All 3 kept; returns {1, 0, 2, 0, 2, 2}: mean 7/6, var = (1/36 + 49/36 + 25/36 * 3 + 49/36)/6
    # = 174/216, sigma_R = 0.89752747. Sum: 1 [1, 0] - 2 [0, 1] + 0 = [1, -2].
    new = ailrs.ars_update(theta, deltas, r_plus, r_minus, step_size=0.3, top_k=3)
    factor = 0.3 / (3 * math.sqrt(174 / 216))
    np.testing.assert_allclose(new, [[factor, -2 * factor]], rtol=1e-5)   # the sheet's


def test_sigma_of_kept_is_the_std_of_the_kept_returns():
    # Kept directions 2 and 0 of r+ = [1, 5, 2], r- = [4, 0, 3]: returns {2, 1, 3, 4}, mean 2.5,
    # variance (0.25 + 2.25 + 0.25 + 2.25) / 4 = 1.25 (np.var, not the sample variance).
    r_plus, r_minus = np.array([1.0, 5.0, 2.0]), np.array([4.0, 0.0, 3.0])
    assert ailrs.sigma_of_kept(r_plus, r_minus, np.array([2, 0])) == pytest.approx(
        math.sqrt(1.25), rel=1e-5)
    assert ailrs.sigma_of_kept(r_plus, r_minus, np.array([1])) == pytest.approx(2.5, rel=1e-5)


def test_ars_update_zero_sigma_returns_unchanged_copy():
    theta = np.array([[0.5, -0.5]])
    deltas = np.ones((4, 1, 2))
    # The kept directions 0 and 1 all returned 5: sigma_R = 0, although the others differ.
    new = ailrs.ars_update(theta, deltas, np.array([5.0, 5.0, 0.0, 0.0]),
                           np.array([5.0, 5.0, 0.0, 1.0]), step_size=0.1, top_k=2)
    np.testing.assert_array_equal(new, theta)
    assert new is not theta


# --------------------------------------------------------------------------- Discriminator ---

def test_discriminator_starts_at_one_half():
    disc = ailrs.Discriminator(3, 4)
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(disc.prob(rng.normal(size=(5, 4)), [0, 1, 2, 0, 1]), 0.5)


@pytest.mark.parametrize("loss", ["ls", "ce"])
def test_discriminator_gradient_matches_finite_differences(loss):
    rng = np.random.default_rng(1)
    disc = ailrs.Discriminator(3, 4, l2=0.1, loss=loss)
    disc.weights = rng.normal(size=(3, 4))
    disc.bias = rng.normal(size=3)
    s_exp, a_exp = rng.normal(size=(7, 4)), rng.integers(0, 3, size=7)
    s_pol, a_pol = rng.normal(size=(9, 4)), rng.integers(0, 3, size=9)
    weights, bias = disc.weights.copy(), disc.bias.copy()
    _, grad_w, grad_c = disc.loss_and_grad(s_exp, a_exp, s_pol, a_pol)
    # phi itself is left as it was, and the gradients are arrays of their own.
    np.testing.assert_array_equal(disc.weights, weights)
    np.testing.assert_array_equal(disc.bias, bias)
    assert grad_w.shape == (3, 4) and grad_c.shape == (3,)
    assert not np.shares_memory(grad_w, disc.weights) and not np.shares_memory(grad_c, disc.bias)

    def loss_at(weights, bias):
        probe = ailrs.Discriminator(3, 4, l2=0.1, loss=loss)
        probe.weights, probe.bias = weights, bias
        return probe.loss_and_grad(s_exp, a_exp, s_pol, a_pol)[0]

    assert_gradient(grad_w, lambda w: loss_at(w, disc.bias), disc.weights)
    assert_gradient(grad_c, lambda c: loss_at(disc.weights, c), disc.bias)


@pytest.mark.parametrize("loss", [ailrs.least_squares_loss, ailrs.cross_entropy_loss])
def test_loss_derivative_in_the_logits_matches_finite_differences(loss):
    rng = np.random.default_rng(2)
    z_exp, z_pol = rng.normal(size=6) * 3, rng.normal(size=5) * 3
    _, g_exp, g_pol = loss(z_exp, z_pol)
    assert_gradient(g_exp, lambda z: loss(z, z_pol)[0], z_exp)
    assert_gradient(g_pol, lambda z: loss(z_exp, z)[0], z_pol)


def test_cross_entropy_loss_by_hand():
    # D = 1/2 on every pair: -log(1/2) on each side, log 4 in all.
    loss, _, _ = ailrs.cross_entropy_loss(np.zeros(3), np.zeros(2))
    assert loss == pytest.approx(2 * math.log(2.0), rel=1e-12)


def test_discriminator_loss_is_least_squares():
    disc = ailrs.Discriminator(2, 1)
    disc.bias = np.array([0.0, math.log(3.0)])       # D = 0.5 for action 0, 0.75 for action 1
    loss, _, _ = disc.loss_and_grad(np.zeros((2, 1)), [0, 1], np.zeros((1, 1)), [1])
    # 1/2 mean[(0.5 - 1)^2, (0.75 - 1)^2] + 1/2 (0.75 - 0)^2
    assert loss == pytest.approx(0.5 * (0.25 + 0.0625) / 2 + 0.5 * 0.5625, rel=1e-5)


def test_discriminator_separates_state_action_pairs():
    rng = np.random.default_rng(2)
    states = rng.normal(size=(200, 3))
    states[:, 0] += np.sign(states[:, 0])            # margin: |s0| >= 1
    expert_actions = (states[:, 0] > 0).astype(np.int64)   # the expert: 1 if s0 > 0 else 0
    policy_actions = 1 - expert_actions                    # the policy: the other action
    disc = ailrs.Discriminator(2, 3)
    disc.update(states, expert_actions, states, policy_actions, steps=300, lr=2.0)
    assert disc.prob(states, expert_actions).mean() > 0.85
    assert disc.prob(states, policy_actions).mean() < 0.15
    # It must use the state: the same action scores differently on the two sides.
    assert disc.prob(states[:1] * 0 + [[2, 0, 0]], [1])[0] > 0.8
    assert disc.prob(states[:1] * 0 + [[-2, 0, 0]], [1])[0] < 0.2


def test_reward_finite_at_saturated_discriminator():
    disc = ailrs.Discriminator(2, 1)
    disc.weights = np.array([[1e300], [-1e300]])
    rewards = disc.reward(np.array([[1.0], [1.0]]), [0, 1])   # D = 1 and D = 0 exactly
    assert np.all(np.isfinite(rewards))
    assert rewards[0] == pytest.approx(-math.log(ailrs.REWARD_EPS))
    assert 0 < rewards[1] < 2e-6


# ---------------------------------------------------------------------------- RunningStat ---

def test_running_stat_matches_numpy_in_pieces_and_merged():
    rng = np.random.default_rng(3)
    # Offset 1e6, spread down to 1e-3: the naive E[x^2] - E[x]^2 would fail here.
    data = 1e6 + rng.normal(size=(1000, 5)) * [1.0, 2.0, 1e-3, 10.0, 0.5]
    stat = ailrs.RunningStat(5)
    start = 0
    for size in (0, 1, 7, 300, 1, 0, 691):
        stat.push_batch(data[start:start + size])
        start += size
    assert start == 1000 and stat.count == 1000
    np.testing.assert_allclose(stat.mean, np.mean(data, axis=0), rtol=1e-12)
    np.testing.assert_allclose(stat.var, np.var(data, axis=0), rtol=1e-6)

    first, second = ailrs.RunningStat(5), ailrs.RunningStat(5)
    first.push_batch(data[:400])
    for row in data[400:]:
        second.push_batch(row[None, :])
    first.merge(second)
    assert first.count == 1000
    np.testing.assert_allclose(first.mean, np.mean(data, axis=0), rtol=1e-12)
    np.testing.assert_allclose(first.var, np.var(data, axis=0), rtol=1e-6)

    copy = first.copy()
    copy.push_batch(data[:10])
    assert first.count == 1000 and copy.count == 1010


def test_running_stat_never_changes_an_array_in_place():
    # "Arrays are replaced, never changed in place": the mean and M2 handed out (to a policy,
    # to the other statistic of a merge) and the states pushed keep their values.
    rng = np.random.default_rng(5)
    x, y, z = (rng.normal(size=(m, 2)) + 3.0 for m in (6, 9, 4))
    for a_has_data in (False, True):
        a, b = ailrs.RunningStat(2), ailrs.RunningStat(2)
        if a_has_data:
            a.push_batch(z)
        b.push_batch(x)
        b_before = (b.count, b.mean.copy(), b.m2.copy(), b.var.copy())
        a.merge(b)                              # an empty `a` might take b's arrays as they are
        held = (a.mean, a.m2, a.mean.copy(), a.m2.copy())
        pushed = y.copy()
        a.push_batch(pushed)
        np.testing.assert_array_equal(pushed, y)
        assert b.count == b_before[0]
        for array, before in zip((b.mean, b.m2, b.var), b_before[1:]):
            np.testing.assert_array_equal(array, before)
        np.testing.assert_array_equal(held[0], held[2])
        np.testing.assert_array_equal(held[1], held[3])
        data = np.concatenate([z, x, y] if a_has_data else [x, y])
        np.testing.assert_allclose(a.mean, data.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(a.var, data.var(axis=0), rtol=1e-10)


def test_near_zero_variance_coordinate_normalises_to_zero():
    rng = np.random.default_rng(4)
    data = np.column_stack([rng.normal(size=100), np.full(100, 7.0),
                            7.0 + 1e-6 * rng.normal(size=100)])   # variance ~1e-12 < floor
    stat = ailrs.RunningStat(3)
    stat.push_batch(data)
    policy = ailrs.LinearPolicy(np.ones((2, 3)), stat.mean, stat.var)
    normalised = ailrs.normalize(data + [0.0, 5.0, 5.0], policy.mu, policy.sigma)
    assert np.all(np.isfinite(normalised))
    np.testing.assert_array_equal(normalised[:, 1:], 0.0)
    assert np.std(normalised[:, 0]) == pytest.approx(1.0)


def test_running_stat_before_any_state():
    # Empty: count 0, mean 0 and variance 0 (np.var's convention would be NaN), and Algorithm
    # 1's "Initialize: mu_0 = 0, Sigma_0 = I" comes from mu_sigma, not from the statistic.
    stat = ailrs.RunningStat(2)
    assert stat.count == 0
    np.testing.assert_array_equal(stat.mean, 0.0)
    np.testing.assert_array_equal(stat.var, 0.0)
    mu, sigma = ailrs.mu_sigma(stat)
    np.testing.assert_array_equal(mu, 0.0)
    np.testing.assert_array_equal(sigma, 1.0)
    stat.push_batch(np.zeros((0, 2)))
    assert stat.count == 0
    stat.merge(ailrs.RunningStat(2))
    assert stat.count == 0 and np.array_equal(stat.var, [0.0, 0.0])


# --------------------------------------------------------------------------- LinearPolicy ---

def test_initial_policy_always_picks_action_zero():
    policy = ailrs.LinearPolicy.initial(5, 3)
    rng = np.random.default_rng(5)
    assert all(policy.act(rng.normal(size=3) * 100) == 0 for _ in range(20))
    np.testing.assert_array_equal(policy.mu, 0.0)
    np.testing.assert_array_equal(policy.sigma, 1.0)


def test_policy_scores_by_hand():
    theta = np.array([[1.0, 2.0], [3.0, -1.0]])
    policy = ailrs.LinearPolicy(theta, mu=[1.0, 0.0], sigma=[4.0, 1.0])
    # s = [3, 2]: s_hat = [(3 - 1) / 2, 2 / 1] = [1, 2]; scores [1 + 4, 3 - 2] = [5, 1].
    np.testing.assert_allclose(policy.scores(np.array([3.0, 2.0])), [5.0, 1.0])
    assert policy.act(np.array([3.0, 2.0])) == 0
    # s = [5, 0]: s_hat = [2, 0]; scores [2, 6] -> action 1.
    np.testing.assert_allclose(policy.scores(np.array([5.0, 0.0])), [2.0, 6.0])
    assert policy.act(np.array([5.0, 0.0])) == 1
    assert type(policy.act(np.array([5.0, 0.0]))) is int
    np.testing.assert_array_equal(policy.act_batch([[3.0, 2.0], [5.0, 0.0]]), [0, 1])
    # A zero-variance coordinate counts as 0: s_hat = [1, 0]; scores [1, 3].
    zeroed = ailrs.LinearPolicy(theta, mu=[1.0, 0.0], sigma=[4.0, 0.0])
    np.testing.assert_allclose(zeroed.scores(np.array([3.0, 1e9])), [1.0, 3.0])
    # A tie goes to the lowest index.
    tied = ailrs.LinearPolicy([[1.0, 0.0], [1.0, 0.0]], [0.0, 0.0], [1.0, 1.0])
    assert tied.act(np.array([1.0, 1.0])) == 0


# ------------------------------------------------------------------------------- rollouts ---

def test_rollout_record():
    env = ToyEnv(episode_length=7)
    record = ailrs.rollout(env, ailrs.LinearPolicy.initial(3, 4), seed=11)
    assert record.length == 7 and record.observations.shape == (7, 4)
    assert record.observations.dtype == np.float64 and record.actions.dtype == np.int64
    np.testing.assert_array_equal(record.actions, 0)
    assert record.last_info["t"] == 7
    first_obs, _ = ToyEnv().reset(seed=11)
    np.testing.assert_array_equal(record.observations[0], first_obs)
    assert ailrs.rollout(env, ailrs.LinearPolicy.initial(3, 4), seed=11, max_steps=3).length == 3


# ---------------------------------------------------------------------------------- train ---

@pytest.fixture(scope="module")
def demos():
    return expert_demos(n_episodes=20)


def test_train_imitates_the_expert(demos):
    initial = agreement(ailrs.LinearPolicy.initial(3, 4))
    policy, history = ailrs.train(ToyEnv(), demos, iters=15, seed=0)
    trained = agreement(policy)
    assert initial < 0.45
    assert trained > 0.8, (initial, trained)
    assert len(history) == 15 and HISTORY_KEYS <= set(history[0])
    assert [record["iteration"] for record in history] == list(range(15))
    for record in history:
        assert all(np.isfinite(value) for key, value in record.items() if key != "info_mean")
        assert all(np.isfinite(value) for value in record["info_mean"].values())
    # The running statistic saw every state of the 2N training rollouts of every iteration.
    assert history[-1]["states_seen"] == 15 * 2 * ailrs.Config.n_directions * 20


def test_reward_is_the_sum_over_steps(demos):
    # With no discriminator steps D = 0.5 everywhere, so a step earns -log(1 - 0.5) = log 2 and
    # a rollout earns log 2 times its length; with equal lengths sigma_R = 0 and theta stays 0.
    policy, history = ailrs.train(ToyEnv(), demos, iters=2, disc_steps=0, seed=0)
    np.testing.assert_array_equal(policy.theta, 0.0)
    assert history[0]["reward_mean"] == pytest.approx(math.log(2) * 20)
    _, history = ailrs.train(ToyEnv(max_mistakes=2), demos, iters=2, disc_steps=0, seed=0)
    assert history[0]["reward_mean"] == pytest.approx(
        math.log(2) * history[0]["episode_length_mean"])
    assert history[0]["sigma_r"] > 0


def test_rollout_reward_mean_is_the_papers_expectation(demos):
    # With D = 1/2 every step earns log 2: the mean is log 2 whatever the episode's length.
    _, history = ailrs.train(ToyEnv(max_mistakes=2), demos, iters=1, disc_steps=0, seed=0,
                             rollout_reward="mean")
    assert history[0]["reward_mean"] == pytest.approx(math.log(2))
    assert history[0]["episode_length_mean"] < 20
    with pytest.raises(ValueError, match="rollout_reward"):
        ailrs.train(ToyEnv(), demos, iters=1, rollout_reward="median")


def test_oracle_reward_counts_the_experts_actions(demos):
    # The diagnostic's return of a rollout is the number of its steps where it acted as the
    # expert would; the env's own reward counts exactly that, so the two must agree.
    def oracle(states):
        return np.array([expert_action(s) for s in states])

    _, history = ailrs.train(ToyEnv(), demos, iters=3, seed=0, oracle=oracle)
    for record in history:
        assert record["reward_mean"] == pytest.approx(record["env_return_mean"])
    with pytest.raises(ValueError, match="oracle"):
        ailrs.train(ToyEnv(), demos, iters=1, oracle="expert")


def test_plus_and_minus_rollouts_share_an_env_seed(demos):
    class SeedRecordingEnv(ToyEnv):
        def reset(self, *, seed=None, options=None):
            self.seeds.append(seed)
            return super().reset(seed=seed, options=options)

    env = SeedRecordingEnv()
    env.seeds = []
    ailrs.train(env, demos, iters=2, n_directions=5, top_k=2, seed=0)
    assert len(env.seeds) == 2 * 2 * 5 and all(type(s) is int for s in env.seeds)
    assert env.seeds[0::2] == env.seeds[1::2]             # +delta_i and -delta_i: one episode
    assert len(set(env.seeds[0::2])) == 10                # every direction its own episode


def test_train_stays_finite_with_a_wild_discriminator(demos):
    # The largest step size Config allows: D saturates (a rollout's reward reaches about 255
    # in iteration 0), and the ARS step taken from those rewards must stay finite.
    policy, history = ailrs.train(ToyEnv(), demos, iters=2, disc_lr=100.0, seed=0)
    assert np.all(np.isfinite(policy.theta))
    assert all(np.isfinite(record["reward_max"]) for record in history)


def test_same_seed_same_result(demos):
    first, history_1 = ailrs.train(ToyEnv(max_mistakes=3), demos, iters=3, seed=7)
    second, history_2 = ailrs.train(ToyEnv(max_mistakes=3), demos, iters=3, seed=7)
    other, _ = ailrs.train(ToyEnv(max_mistakes=3), demos, iters=3, seed=8)
    np.testing.assert_array_equal(first.theta, second.theta)
    np.testing.assert_array_equal(first.mu, second.mu)
    assert without_timing(history_1) == without_timing(history_2)
    assert not np.array_equal(first.theta, other.theta)


def test_workers_give_the_same_result(demos):
    def make():
        return ToyEnv(max_mistakes=3)
    serial, history_1 = ailrs.train(make, demos, iters=2, seed=3, workers=1)
    parallel, history_2 = ailrs.train(make, demos, iters=2, seed=3, workers=2)
    from_instance, _ = ailrs.train(ToyEnv(max_mistakes=3), demos, iters=2, seed=3, workers=2)
    np.testing.assert_array_equal(serial.theta, parallel.theta)
    np.testing.assert_array_equal(serial.sigma, parallel.sigma)
    np.testing.assert_array_equal(serial.theta, from_instance.theta)
    assert without_timing(history_1) == without_timing(history_2)


def test_interrupt_and_resume_is_bit_identical(demos, tmp_path):
    kwargs = dict(iters=8, seed=5, n_directions=6, top_k=3)
    uninterrupted, history = ailrs.train(ToyEnv(max_mistakes=4), demos, **kwargs)

    path = tmp_path / "state.npz"

    def checkpoint_then_interrupt(state, record):
        ailrs.save_state(path, state)
        if state.iteration == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ailrs.train(ToyEnv(max_mistakes=4), demos, workers=2, callback=checkpoint_then_interrupt,
                    **kwargs)
    state = ailrs.load_state(path)
    assert state.iteration == 3 and len(state.history) == 3
    resumed, resumed_history = ailrs.train(ToyEnv(max_mistakes=4), demos, state=state, **kwargs)
    np.testing.assert_array_equal(resumed.theta, uninterrupted.theta)
    np.testing.assert_array_equal(resumed.mu, uninterrupted.mu)
    np.testing.assert_array_equal(resumed.sigma, uninterrupted.sigma)
    assert without_timing(resumed_history) == without_timing(history)
    assert state.iteration == 3                      # the loaded state was not modified
    with pytest.raises(ValueError, match="step_size"):
        ailrs.train(ToyEnv(max_mistakes=4), demos, state=state, **dict(kwargs, step_size=0.1))


def test_load_state_rejects_bad_files(demos, tmp_path):
    states = []
    ailrs.train(ToyEnv(), demos, iters=1, callback=lambda state, record: states.append(state))
    good = tmp_path / "good.npz"
    ailrs.save_state(good, states[-1])
    assert [p.name for p in tmp_path.iterdir()] == ["good.npz"]   # no temp file left behind
    loaded = ailrs.load_state(good)
    np.testing.assert_array_equal(loaded.theta, states[-1].theta)
    assert loaded.rng_state == states[-1].rng_state
    assert loaded.stat.count == states[-1].stat.count
    np.testing.assert_array_equal(loaded.stat.mean, states[-1].stat.mean)
    np.testing.assert_array_equal(loaded.stat.var, states[-1].stat.var)
    np.testing.assert_array_equal(loaded.disc.weights, states[-1].disc.weights)
    np.testing.assert_array_equal(loaded.disc.bias, states[-1].disc.bias)

    raw = good.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(raw[: len(raw) // 2])
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    missing = tmp_path / "missing.npz"
    with np.load(good) as data:
        np.savez(missing, **{k: data[k] for k in data.files if k != "theta"})
    nan = tmp_path / "nan.npz"
    with np.load(good) as data:
        np.savez(nan, **dict({k: data[k] for k in data.files},
                             stat_m2=np.full_like(data["stat_m2"], np.nan)))
    wrong_shape = tmp_path / "wrong_shape.npz"
    with np.load(good) as data:
        np.savez(wrong_shape, **dict({k: data[k] for k in data.files},
                                     disc_bias=np.zeros(len(data["disc_bias"]) + 1)))
    for path, message in ((truncated, "not a readable .npz"), (garbage, "not a readable .npz"),
                          (missing, "lacks theta"), (nan, "stat_m2 must be finite floats"),
                          (wrong_shape, "D must fit"),
                          (tmp_path / "absent.npz", "No such file"), (tmp_path, "is a folder")):
        with pytest.raises(ValueError, match=message) as error:
            ailrs.load_state(path)
        assert str(path) in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize("change, message", [
    (dict(demos=(np.zeros((5, 3)), np.zeros(5, dtype=int))), "4"),
    (dict(demos=(np.zeros((5, 4)), np.zeros(4, dtype=int))), "actions"),
    (dict(demos=(np.zeros((5, 4)), np.full(5, 3))), r"\[0, 3\)"),
    (dict(demos=(np.full((5, 4), np.nan), np.zeros(5, dtype=int))), "NaN"),
    (dict(demos=np.zeros((5, 4))), "demos"),
    (dict(top_k=ailrs.Config.n_directions + 1), "at most n_directions"),
    (dict(top_k=0), "top_k"),
    (dict(top_k=1.5), "top_k"),
    (dict(step_size=0.0), "step_size"),
    (dict(step_size=float("nan")), "step_size"),
    (dict(disc_lr=1e6), r"disc_lr must be a number > 0 and <= 100"),   # Config's limit
    (dict(disc_loss="l2"), "ls, ce"),
    (dict(noise=0.0), "noise"),
    (dict(workers=0), "workers"),
    (dict(iters=-1), "iters"),
    (dict(max_steps=0), "max_steps"),
    (dict(env=42), "env"),
])
def test_train_bad_input(demos, change, message):
    args = dict(env=ToyEnv(), demos=demos, iters=1)
    args.update(change)
    with pytest.raises(ValueError, match=message):
        ailrs.train(args.pop("env"), args.pop("demos"), **args)


def test_demos_as_an_object(demos):
    class Demos:
        observations, actions = demos
    policy, _ = ailrs.train(ToyEnv(), Demos(), iters=1, seed=0)
    reference, _ = ailrs.train(ToyEnv(), demos, iters=1, seed=0)
    np.testing.assert_array_equal(policy.theta, reference.theta)


def test_algorithm_1_needs_numpy_alone():
    # With pymunk and the project's other modules blocked, `import ailrs`, Algorithm 1 (its
    # loop, on the toy env, from `initialize`) and BC must all work: only the plumbing below
    # the banner imports highway (the range rule, the env) or expert (the file helpers).
    code = textwrap.dedent(f"""
        import sys
        for name in ("pymunk", "highway", "expert", "lidar"):
            sys.modules[name] = None      # importing any of them now raises ImportError
        sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / "tests")!r}]
        import ailrs
        from toy_env import ToyEnv, expert_demos
        observations, actions = expert_demos(n_episodes=5)
        hp = ailrs.Config(n_directions=4, top_k=2)
        env, seen = ToyEnv(), []
        theta, stat, disc, rng = ailrs.initialize(3, 4, hp)
        theta, stat, disc = ailrs.algorithm_1(
            lambda *args: ailrs.collect(env, *args), observations, actions, 0, theta, stat,
            disc, rng, hp, iters=3, after_iteration=lambda t, *args, **kw: seen.append(t))
        theta_bc, mu, sigma = ailrs.fit_bc(observations, actions, 3, steps=10)
        print("iterations", seen, "states", stat.count, "finite",
              bool((abs(theta) < 1e9).all() and (abs(theta_bc) < 1e9).all()))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[:4] == ["iterations", "[1,", "2,", "3]"], r.stdout
    assert r.stdout.split()[-1] == "True" and int(r.stdout.split()[-3]) > 0


MODULES = ("ailrs", "expert", "highway", "lidar")     # each may import only those after it


def test_imports_go_one_way():
    # Every import of one of the project's modules, at the top or inside a function, goes down
    # this list: no module imports one above it (no circle).
    import ast
    for rank, module in enumerate(MODULES):
        tree = ast.parse((ROOT / f"{module}.py").read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name.split(".")[0] for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [(node.module or "").split(".")[0]]
            else:
                continue
            for name in names:
                if name in MODULES:
                    assert MODULES.index(name) > rank, (f"{module}.py line {node.lineno} "
                                                        f"imports {name}")


def test_the_main_job_loads_each_module_once(tmp_path):
    # `python ailrs.py` runs as __main__; nothing may import it again as `ailrs` (a second copy
    # of every class: a TrainState of one would not be an instance of the other's).
    # `-X importtime` lists each module the first time it is imported.
    r = subprocess.run([sys.executable, "-X", "importtime", str(ROOT / "ailrs.py"),
                        "--iters", "1", "--n-directions", "1", "--top-k", "1", "--workers", "1",
                        "--demo-episodes", "1", "--eval-episodes", "1", "--eval-every", "0",
                        "--bc-steps", "1", "--episode-seconds", "2", "--out",
                        str(tmp_path / "run")], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    loaded = [line.rsplit("|", 1)[-1].strip() for line in r.stderr.splitlines()
              if line.startswith("import time:")]
    for module in ("expert", "highway", "lidar", "pymunk"):
        assert loaded.count(module) == 1, (module, loaded.count(module))
    assert "ailrs" not in loaded


def test_each_setting_lives_in_one_config_field():
    # A setting is one field: its default, what it may be and its doc. train's keywords, the
    # command line's flags and their help all come from the fields, so none can drift.
    fields = dataclasses.fields(ailrs.Config)
    assert [f.name for f in fields if f.metadata["train"]] == list(ailrs.TRAIN_SETTINGS)
    parser = ailrs._parser()
    flags = {a.dest: a for a in parser._actions if a.dest in {f.name for f in fields}}
    assert list(flags) == [f.name for f in fields]
    for field in fields:
        rule, action = ailrs.rule(field.name), flags[field.name]
        assert field.metadata["doc"] in action.help and f"default {field.default}" in action.help
        if rule is None:
            assert tuple(action.choices) == field.metadata["allowed"]
        else:
            assert rule.allowed in action.help and rule.accepts(field.default)
    assert ailrs.FIELDS["disc_loss"].metadata["allowed"] == tuple(ailrs.DISCRIMINATOR_LOSSES)
    # train's defaults are Config's: a run with no settings given is the run with all of them.
    demos = expert_demos(n_episodes=3)
    given = {name: getattr(ailrs.Config(), name) for name in ailrs.TRAIN_SETTINGS}
    given.update(n_directions=4, top_k=2)
    a, _ = ailrs.train(ToyEnv(), demos, iters=2, n_directions=4, top_k=2)
    b, _ = ailrs.train(ToyEnv(), demos, iters=2, **given)
    np.testing.assert_array_equal(a.theta, b.theta)


def test_train_refuses_a_setting_it_does_not_take():
    demos = expert_demos(n_episodes=2)
    with pytest.raises(TypeError, match=r"unknown setting\(s\) \['n_rays'\].*n_directions"):
        ailrs.train(ToyEnv(), demos, iters=1, n_rays=8)     # the experiment's, not train's
    with pytest.raises(ValueError, match="iters must be a whole number >= 0 and <= 1000000"):
        ailrs.train(ToyEnv(), demos, iters=10**6 + 1)


@pytest.fixture(scope="module")
def plain_help():
    """`python ailrs.py --help`, run once for the runners' comparisons."""
    plain = subprocess.run([sys.executable, "ailrs.py", "--help"], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
    assert plain.returncode == 0, plain.stderr
    return plain


@pytest.mark.parametrize("runner", [
    ["-m", "cProfile", "-o", os.devnull, "ailrs.py", "--help"],
    ["-c", "import runpy, sys; sys.argv = ['ailrs.py', '--help']; "
           "runpy.run_path('ailrs.py', run_name='__main__')"],
    ["-m", "trace", "--count", "--missing", "--no-report", "ailrs.py", "--help"],
], ids=["cProfile", "runpy", "trace"])
def test_the_help_runs_under_profilers_and_runpy(runner, plain_help):
    # Nothing reads ailrs.py's source to build --help, so the script runs as any tool runs it.
    r = subprocess.run([sys.executable, *runner], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    plain = plain_help
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert r.stdout == plain.stdout and "--n-directions N_DIRECTIONS" in r.stdout


def test_a_run_with_workers_under_a_profiler(tmp_path):
    # Under cProfile the script's module is not sys.modules["__main__"], so nothing that
    # crosses a worker's pipe may be one of its classes (they would not unpickle).
    tiny = ["--iters", "1", "--n-directions", "2", "--top-k", "1", "--demo-episodes", "1",
            "--eval-episodes", "1", "--episode-seconds", "2", "--vehicles", "4", "--n-rays", "8",
            "--bc-steps", "5", "--eval-every", "0", "--workers", "2"]
    r = subprocess.run([sys.executable, "-m", "cProfile", "-o", str(tmp_path / "profile"),
                        "ailrs.py", *tiny, "--out", str(tmp_path / "run")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "run" / "results.json").is_file() and (tmp_path / "profile").is_file()


def test_the_help_runs_under_pdb(tmp_path):
    # pdb runs the script as its own __main__ too: continue to the end, then quit. Python 3.13's
    # pdb keeps a script's --help for itself (its own flag): there the test has nothing to run.
    probe = tmp_path / "probe.py"
    probe.write_text("print('the script ran')\n")
    r = subprocess.run([sys.executable, "-m", "pdb", str(probe), "--help"], input="c\nq\n",
                       capture_output=True, text=True, timeout=60)
    if "the script ran" not in r.stdout:
        pytest.skip("this Python's pdb reads a script's --help as its own")
    r = subprocess.run([sys.executable, "-m", "pdb", "ailrs.py", "--help"], cwd=ROOT,
                       input="c\nq\n", capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "usage: ailrs.py" in r.stdout and "--n-directions N_DIRECTIONS" in r.stdout
    assert "Traceback" not in r.stdout + r.stderr and "could not find" not in r.stderr


class FailingEnv(ToyEnv):
    """A ToyEnv whose episodes from seed 13 on fail, as a broken env would."""

    def reset(self, *, seed=None, options=None):
        if seed is not None and seed % 7 == 6:
            raise ArithmeticError(f"episode {seed} cannot start")
        return super().reset(seed=seed, options=options)


def test_a_workers_exception_comes_out_of_train_and_the_workers_end(demos):
    # The env's own exception, from a worker process as from this one; the workers are gone.
    import multiprocessing
    for workers in (1, 2):
        with pytest.raises(ArithmeticError, match="cannot start"):
            ailrs.train(FailingEnv, demos, iters=5, n_directions=8, top_k=8, seed=0,
                        workers=workers)
    assert multiprocessing.active_children() == []
