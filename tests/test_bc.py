"""Tests of the behaviour-cloning baseline (BC), in the experiment part of ailrs.py."""

import numpy as np
import pytest

import ailrs
from gradcheck import assert_gradient
from toy_env import ToyEnv, agreement, expert_action, expert_demos


def test_bc_fits_separable_demonstrations():
    observations, actions = expert_demos(n_episodes=20)      # 400 pairs, a linear expert
    theta, mu, sigma = ailrs.fit_bc(observations, actions, 3)
    assert theta.shape == (3, 4) and mu.shape == (4,) and sigma.shape == (4,)
    np.testing.assert_allclose(mu, observations.mean(axis=0))
    np.testing.assert_allclose(sigma, observations.var(axis=0))
    accuracy = ailrs.bc_accuracy(theta, mu, sigma, observations, actions)
    assert accuracy >= 0.98
    # The exact form ailrs.LinearPolicy takes, and the same decisions.
    policy = ailrs.LinearPolicy(theta, mu, sigma)
    decisions = np.array([policy.act(s) for s in observations])
    assert np.mean(decisions == actions) == accuracy
    # The constant coordinate (variance 0) is zeroed, so its column of theta never moves.
    np.testing.assert_array_equal(theta[:, 3], 0.0)


def test_bc_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    states, actions = rng.normal(size=(30, 4)), rng.integers(0, 3, size=30)
    theta = rng.normal(size=(3, 4))
    _, grad = ailrs.bc_loss_and_grad(theta, states, actions, l2=0.05)
    assert_gradient(grad, lambda t: ailrs.bc_loss_and_grad(t, states, actions, 0.05)[0], theta)


def test_bc_loss_by_hand():
    # theta = 0: every action has probability 1/3, loss log 3.
    loss, _ = ailrs.bc_loss_and_grad(np.zeros((3, 2)), np.ones((4, 2)), np.array([0, 1, 2, 0]), 0.0)
    assert loss == pytest.approx(np.log(3.0))


def test_bc_is_deterministic_and_finite_on_huge_features():
    rng = np.random.default_rng(1)
    observations = rng.normal(size=(200, 3)) * [1e6, 1.0, 1e-6]
    # Split at the mean: without a bias the boundary must pass through mu.
    actions = (observations[:, 0] > observations[:, 0].mean()).astype(np.int64)
    first = ailrs.fit_bc(observations, actions, 2, steps=50)
    second = ailrs.fit_bc(observations, actions, 2, steps=50)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.isfinite(first[0]))
    assert ailrs.bc_accuracy(*first, observations, actions) >= 0.98


def test_normalize_zeroes_low_variance():
    states = np.array([[1.0, 5.0, 2.0], [3.0, 5.0, 4.0]])
    out = ailrs.normalize(states, mu=[2.0, 5.0, 3.0], sigma=[1.0, 0.0, 1e-9])
    np.testing.assert_array_equal(out, [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])


def batch_oracle(states):
    return np.array([expert_action(s) for s in states], dtype=np.int64)


def test_dagger_round_zero_is_bc_and_each_round_adds_its_states():
    demos = expert_demos(n_episodes=3)
    policies, pairs = ailrs.dagger(ToyEnv(max_mistakes=3), batch_oracle, demos, rounds=3,
                                   episodes=4, bc_steps=30, seed_base=500)
    assert len(policies) == 3 and len(pairs) == 3 and pairs[0] == len(demos[1])
    assert all(isinstance(policy, ailrs.LinearPolicy) for policy in policies)
    # round 0 is behaviour cloning on the demonstrations alone
    np.testing.assert_allclose(policies[0].theta, ailrs.fit_bc(*demos, 3, steps=30)[0],
                               rtol=1e-9, atol=1e-12)
    # round r adds the states its own policy visits on seeds 500 + 4r + i, i < 4
    for r in range(2):
        visited = sum(ailrs.rollout(ToyEnv(max_mistakes=3), policies[r],
                                    seed=500 + 4 * r + i).length for i in range(4))
        assert pairs[r + 1] == pairs[r] + visited


def test_dagger_agrees_with_the_expert_on_its_own_states():
    demos = expert_demos(n_episodes=2)
    policies, _ = ailrs.dagger(ToyEnv(), batch_oracle, demos, rounds=4, episodes=5,
                               bc_steps=300)
    assert agreement(policies[-1]) >= 0.95
