"""An env wrapper the tests and the benchmarks share."""

from highway import Highway


class OneByOne:
    """The highway without `batch_of`, so that `ailrs.train` runs its rollouts one by one."""

    def __init__(self, **config):
        self.env = Highway(**config)
        self.action_space, self.observation_space = (self.env.action_space,
                                                     self.env.observation_space)

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        return self.env.step(action)
