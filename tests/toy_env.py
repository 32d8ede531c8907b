"""A tiny environment with gymnasium's API and an obvious expert, for testing `ailrs.train`.

Every step shows a fresh random state x = CENTRE + SCALES * z (z standard normal, 3 values) plus
a constant 1.0 (a coordinate of zero variance, which the normalisation must zero). The expert
picks one of 3 actions by the direction of (z0, z1): argmax of three unit vectors 120 degrees
apart, so each action is right about a third of the time and a linear policy on the normalised
state can match the expert exactly. z2 is a distractor.

The env pays 1 for the expert's action and 0 otherwise (evaluation only: AILRS never reads it).
An episode lasts `episode_length` steps; with `max_mistakes` it ends early (terminated) after
that many actions that differ from the expert's, which makes episode lengths vary.

Observations are float32, as many real envs return them. No gymnasium needed: `Discrete` and
`Box` below carry the two attributes the trainer reads.
"""

import numpy as np

CENTRE = np.array([2.0, -1.0, 0.5])
SCALES = np.array([3.0, 0.5, 1.0])
DIRECTIONS = np.array([[1.0, 0.0], [-0.5, 0.8660254], [-0.5, -0.8660254]])


class Discrete:
    """A discrete action space {0, ..., n-1}, like gymnasium.spaces.Discrete."""

    def __init__(self, n):
        self.n = n
        self.start = 0


class Box:
    """A box observation space, like gymnasium.spaces.Box (only .shape is used)."""

    def __init__(self, shape):
        self.shape = shape


def expert_action(obs):
    """The expert's action in an observation (n = 4): argmax of DIRECTIONS @ (z0, z1)."""
    z = (np.asarray(obs, dtype=np.float64)[:3] - CENTRE) / SCALES
    return int(np.argmax(DIRECTIONS @ z[:2]))


class ToyEnv:
    """See the module docstring.

    Args:
        episode_length: steps before the episode is truncated.
        max_mistakes: None, or end the episode (terminated) after this many non-expert actions.
    """

    def __init__(self, episode_length=20, max_mistakes=None):
        self.episode_length = episode_length
        self.max_mistakes = max_mistakes
        self.action_space = Discrete(3)
        self.observation_space = Box((4,))
        self.np_random = np.random.default_rng()
        self._obs = None
        self._t = 0
        self._mistakes = 0

    def _draw(self):
        x = CENTRE + SCALES * self.np_random.standard_normal(3)
        return np.append(x, 1.0).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        """Start an episode; `seed` fixes it entirely."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        self._t, self._mistakes = 0, 0
        self._obs = self._draw()
        return self._obs, {"t": 0}

    def step(self, action):
        """Take an action (a Python int in {0, 1, 2})."""
        if type(action) is not int or not 0 <= action < 3:
            raise TypeError(f"action must be a Python int in [0, 3); got {action!r}")
        right = action == expert_action(self._obs)
        self._mistakes += not right
        self._t += 1
        self._obs = self._draw()
        terminated = self.max_mistakes is not None and self._mistakes >= self.max_mistakes
        truncated = self._t >= self.episode_length
        return self._obs, float(right), terminated, truncated, {"t": self._t,
                                                                 "mistakes": self._mistakes}


def expert_demos(n_episodes=20, seed=1000, **env_kwargs):
    """(observations (T, 4), actions (T,)) of the expert playing n_episodes episodes."""
    env = ToyEnv(**env_kwargs)
    observations, actions = [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            action = expert_action(obs)
            observations.append(np.asarray(obs, dtype=np.float64))
            actions.append(action)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return np.array(observations), np.array(actions, dtype=np.int64)


def agreement(policy, n_episodes=10, seed=5000, **env_kwargs):
    """Share of the policy's own visited states where the expert picks the policy's action."""
    env = ToyEnv(**env_kwargs)
    same, total = 0, 0
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            state = np.asarray(obs, dtype=np.float64)
            action = policy.act(state)
            same += action == expert_action(state)
            total += 1
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return same / total
