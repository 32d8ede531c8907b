"""AILRS: adversarial imitation learning via random search (Shin & Kim 2019), in plain numpy.

AILRS learns a linear policy from an expert's demonstrations without ever seeing the env's
reward. It is GAIL with the policy optimiser swapped for augmented random search (ARS, Mania,
Guy & Recht 2018): a discriminator D(s, a) learns to tell the expert's state-action pairs from
the policy's (a least-squares GAN loss), -log(1 - D) is the policy's reward, and theta moves
along the random directions whose perturbed rollouts earned the most.

The file reads top to bottom in two parts:

1. **Algorithm 1**, in numpy alone, for any env with gymnasium's reset/step API and discrete
   actions. First the settings, `Config`: Algorithm 1's inputs and the experiment's, each one
   field with its default, its range and its doc. Then the loop, `algorithm_1`, with a comment
   quoting each line of the paper's Algorithm 1 above the code that does it; then its pieces in
   the order the loop uses them: the normalisation (mu, Sigma) and `RunningStat`,
   `LinearPolicy` and `rollout`, the least-squares `Discriminator`, and `ars_update`. Read it
   next to the paper.
2. Below a banner, the **plumbing**: `train` (argument checks, resume, worker processes), the
   saved training state, the experiment on the highway (demonstrations, the BC baseline,
   evaluation, the comparison, figures) and the command line, `python ailrs.py`. `import
   ailrs` and `train` need numpy alone (and lidar.py's range rule, which needs nothing else);
   the saved state, the experiment and the command line
   import `expert` (the expert and the project's file helpers) and `highway` where they need
   them. Imports go one way: ailrs -> expert -> highway -> lidar.

Every departure from the paper is marked where it happens, by a comment that opens with the
words "Departure from the paper", and listed in the README. Every random draw comes from one
np.random.Generator made from one seed, so the same seed gives the same result, with any number
of worker processes.
"""

import dataclasses
import os

import numpy as np

from highway import number_in  # TEMP (h2): h1's ailrs.py replaces this at merge

# =============================================================================================
# Algorithm 1: the loop first, then its pieces in the order it uses them
# =============================================================================================

def setting(default, doc, allowed, *, train=False):
    """One Config field: its default, its one-line doc (its --help), what it may be (a
    `number_in` range, or a tuple of words) and whether `train` takes it (train=True)."""
    return dataclasses.field(default=default,
                             metadata={"doc": doc, "allowed": allowed, "train": train})


@dataclasses.dataclass
class Config:
    """Every setting of a run, each in one place: its default (the experiment's), what it may be
    and its doc. `train`'s keywords are the train=True fields; the command line's flags, --help,
    a run folder's config.json and `check_config` all come from these fields. The bounds keep
    every run finite (a step size of 1e308 would overflow theta) and its memory and time sane."""

    iters: int = setting(200, "Max Iteration: the number of AILRS iterations.",
                         number_in(int, 1, 10**6))
    # Algorithm 1's inputs are the train=True fields: N, K, alpha, nu, the choices the paper
    # leaves open and the seed; the others are the experiment's.
    n_directions: int = setting(32, "N: random directions sampled per iteration (2N rollouts).",
                                number_in(int, 1, 1024), train=True)
    top_k: int = setting(32, "K: number of best directions used in the update of theta (K = N: "
                         "all of them).", number_in(int, 1, 1024), train=True)
    step_size: float = setting(0.025, "α: the ARS step size.",
                               number_in(float, 0.0, 100.0, above=True), train=True)
    noise: float = setting(0.05, "ν: scale of the exploration noise, θ ± νδ.",
                           number_in(float, 0.0, 100.0, above=True), train=True)
    disc_steps: int = setting(10, "Gradient steps on the discriminator D_φ per iteration.",
                              number_in(int, 0, 10**4), train=True)
    # The curvature of D's loss grows with the largest eigenvalue of the normalised states'
    # second moment: with many strongly correlated features a smaller step may be needed.
    disc_lr: float = setting(0.5, "Step size of the discriminator's gradient descent.",
                             number_in(float, 0.0, 100.0, above=True), train=True)
    disc_l2: float = setting(0.0, "L2 weight on the discriminator's weights.",
                             number_in(float, 0.0, 100.0), train=True)
    disc_loss: str = setting("ls", "The discriminator's loss: ls (the paper's least squares) or "
                             "ce (GAIL's cross-entropy).", ("ls", "ce"), train=True)
    rollout_reward: str = setting("sum", "A rollout's reward from its steps' -log(1 - D): sum "
                                  "(departure 2) or mean (the paper's).", ("sum", "mean"),
                                  train=True)
    reward: str = setting("discriminator", "discriminator (AILRS), or oracle: a diagnostic "
                          "rewarding the expert's actions, not imitation.",
                          ("discriminator", "oracle"))
    seed: int = setting(0, "The one seed of training (directions and training episodes).",
                        number_in(int, 0, 2**32 - 1), train=True)
    workers: int = setting(0, "Processes for the 2N rollouts; 0 means all cores. Results do not "
                           "depend on it.", number_in(int, 0, 4 * (os.cpu_count() or 1)))
    demo_episodes: int = setting(20, "Expert episodes recorded as demonstrations (env seeds "
                                 "2**31 + i).", number_in(int, 1, 10**4))
    eval_episodes: int = setting(20, "Held-out evaluation episodes per policy (env seeds 2**31 + "
                                 "10**6 + i).", number_in(int, 1, 10**4))
    eval_every: int = setting(20, "Evaluate θ_t (no noise) every this many iterations for the "
                              "learning curve; 0: never.", number_in(int, 0, 10**6))
    curve_episodes: int = setting(10, "Held-out episodes of each learning-curve point (env seeds "
                                  "2**31 + 2·10**6 + i).", number_in(int, 1, 1000))
    bc_steps: int = setting(2000, "Gradient steps of the behaviour-cloning fit.",
                            number_in(int, 0, 10**6))
    n_rays: int = setting(16, "LIDAR rays of the highway (the paper's simulator: 360; the "
                          "highway's default: 32).", number_in(int, 1, 3600))
    episode_seconds: float = setting(40.0, "Episode length in seconds (decisions at 2 Hz).",
                                     number_in(float, 0.0, 3600.0, above=True))
    vehicles: int = setting(12, "Other vehicles on the highway.", number_in(int, 0, 1000))


# `train`'s settings, in Config's order: what a run's checkpoint keeps and a resume must repeat.
TRAIN_SETTINGS = tuple(f.name for f in dataclasses.fields(Config) if f.metadata["train"])


def initialize(n_actions, n_features, hp):
    """"Initialize: theta_0 = 0 in R^{p x n}, mu_0 = 0 in R^n, Sigma_0 = I_n"; and phi_0 = 0
    (D = 1/2 everywhere), and the run's one random generator."""
    theta = np.zeros((n_actions, n_features))
    stat = RunningStat(n_features)          # empty: mu_0 = 0, Sigma_0 = I (see mu_sigma)
    disc = Discriminator(n_actions, n_features, l2=hp.disc_l2, loss=hp.disc_loss)
    return theta, stat, disc, np.random.default_rng(hp.seed)


def algorithm_1(collect, demo_obs, demo_actions, t, theta, stat, disc, rng, hp, *, iters,
                after_iteration, oracle=None):
    """Algorithm 1 from iteration t up to iters; returns (theta, stat, disc), updated.

    Input: the settings hp (a Config), among them alpha = hp.step_size, N = hp.n_directions,
    K = hp.top_k and nu = hp.noise; the expert's pairs demo_obs (T, n), demo_actions (T,).
    Plumbing from `train`, which changes no number: collect(thetas, mu, sigma, env_seeds) is
    `collect` below with its env bound, or one that returns the same Rollouts faster (see
    `collect`); after_iteration records the iteration. `oracle`, a diagnostic that is not
    imitation, maps states (m, n) to the expert's actions (m,) and replaces D's reward (see
    `train`).
    """
    while t < iters:   # "repeat ... until Max Iteration"
        mu, sigma = mu_sigma(stat)   # mu_t, Sigma_t, frozen for the whole iteration

        # "Sample delta_t = {delta_1, delta_2, ..., delta_N; delta_i in R^{p x n}} with i.i.d."
        deltas = rng.standard_normal((hp.n_directions,) + theta.shape)
        # Departure from the paper: the rollouts of +delta_i and -delta_i share one env seed
        # (common random numbers), so r+ - r- measures the direction, not the luck of two
        # different episodes. ARS gives every rollout its own episode.
        env_seeds = rng.integers(0, 2**31 - 1, size=hp.n_directions)

        # "Collect 2N rollouts and their corresponding rewards using the 2N policies
        #  pi_{t,+-delta_i}(s) = (theta_t +- nu delta_i) diag(Sigma_t)^-1/2 (s - mu_t)",
        #  in the order +delta_1, -delta_1, +delta_2, ...
        thetas, seeds = [], []
        for i in range(hp.n_directions):
            thetas += [theta + hp.noise * deltas[i], theta - hp.noise * deltas[i]]
            seeds += [int(env_seeds[i]), int(env_seeds[i])]
        rollouts = collect(thetas, mu, sigma, seeds)   # PLUMBING: batched, or in worker processes
        policy_obs = np.concatenate([r.observations for r in rollouts])
        policy_actions = np.concatenate([r.actions for r in rollouts])

        # "Update discriminator parameter phi_t": grad_phi L_LS on the expert's pairs (target
        #  b = 1) against the pairs of all 2N rollouts (target a = 0), normalised by mu_t, Sigma_t.
        expert_hat = normalize(demo_obs, mu, sigma)
        policy_hat = normalize(policy_obs, mu, sigma)
        disc_loss = disc.update(expert_hat, demo_actions, policy_hat, policy_actions,
                                steps=hp.disc_steps, lr=hp.disc_lr)

        # "r(pi_{t,(i),+-}) = E_{(s,a) ~ pi_{t,+-delta_i}}[-log(1 - D_phi_t(s, a))]", the
        #  just-updated D.
        if oracle is None:
            step_rewards = disc.reward(policy_hat, policy_actions)
        else:   # DIAGNOSTIC, not imitation: 1 where the expert would have acted alike, else 0
            step_rewards = (oracle(policy_obs) == policy_actions).astype(np.float64)
        # Departure from the paper: a rollout's reward is the sum over its steps, not the mean
        # (hp.rollout_reward "sum"; "mean" is the paper's E). The mean pays nothing for crashing
        # early: a short episode with a few expert-like steps would score as well as a full
        # one. (Every step's reward is > 0, so the sum also pays for staying in the episode, as
        # an expert that does not crash does.)
        ends = np.cumsum([r.length for r in rollouts])[:-1]
        chunks = np.split(step_rewards, ends)
        returns = np.array([c.sum() if hp.rollout_reward == "sum" else c.mean() for c in chunks])
        r_plus, r_minus = returns[0::2], returns[1::2]

        # "Update the policy parameter theta_t: theta_{t+1} = theta_t + alpha / (N sigma_R)
        #  sum_{i=1}^{K} [r(pi_{t,+delta_i}(s)) - r(pi_{t,-delta_i}(s))] delta_(i)"
        theta = ars_update(theta, deltas, r_plus, r_minus, step_size=hp.step_size, top_k=hp.top_k)

        # "Set mu_{t+1}, Sigma_{t+1} to be the mean and covariance of the states encountered
        #  from the start of training": the iteration's training states join the statistic
        #  after the iteration (frozen during it); evaluation rollouts never do.
        stat.push_batch(policy_obs)

        # "t = t + 1"
        t += 1
        # PLUMBING: the iteration's record (history, progress line) and the checkpoint.
        after_iteration(t, theta, stat, disc, rng, rollouts=rollouts, returns=returns,
                        disc_loss=disc_loss, expert_hat=expert_hat, policy_hat=policy_hat,
                        policy_actions=policy_actions)
    return theta, stat, disc


def collect(env, thetas, mu, sigma, seeds, max_steps=None):
    """"Collect 2N rollouts": one `rollout` of LinearPolicy(theta, mu, sigma) in `env` per
    (theta, env seed), in order. `train` hands `algorithm_1` this one, or, where the env steps
    many episodes at once or there are worker processes, `collect_batched` or `Workers.collect`:
    they return the same Rollouts, bit for bit (a test checks it)."""
    return [rollout(env, LinearPolicy(theta, mu, sigma), seed=seed, max_steps=max_steps)
            for theta, seed in zip(thetas, seeds)]


# ---------------------------------------------------------------------------------------------
# mu, Sigma: the normalisation s_hat = diag(Sigma)^-1/2 (s - mu), and the running statistic
# ---------------------------------------------------------------------------------------------

# Departure from the paper: Sigma is kept as its diagonal, the only part diag(Sigma)^-1/2 uses,
# and a coordinate whose variance is below VAR_FLOOR is zeroed instead of divided by ~0: it never
# varied, carries no information, and 1/sqrt(1e-12) would blow its noise up. (ARS's code zeroes
# such coordinates too, at another threshold: a *standard deviation* below 1e-7, a variance
# below 1e-14. Our floor is on the variance, at 1e-8.)
VAR_FLOOR = 1e-8


def normalization_scale(sigma):
    """diag(Sigma)^-1/2 as a vector (n,): 1/sqrt(sigma) where sigma >= VAR_FLOOR, else 0."""
    sigma = _check_variances(sigma)   # every argument check lives below the banner
    scale = np.zeros_like(sigma)
    usable = sigma >= VAR_FLOOR
    scale[usable] = 1.0 / np.sqrt(sigma[usable])
    return scale


def normalize(states, mu, sigma):
    """s_hat = diag(sigma)^-1/2 (s - mu) for states (m, n) or one state (n,), as float64."""
    scale = normalization_scale(sigma)
    states, mu = _check_normalize(states, mu, scale)
    return (states - mu) * scale


def mu_sigma(stat):
    """mu_t and diag(Sigma_t) from the running statistic; before any state, Algorithm 1's
    "Initialize: mu_0 = 0, Sigma_0 = I"."""
    if stat.count == 0:
        return np.zeros_like(stat.mean), np.ones_like(stat.mean)
    return stat.mean, stat.var


class RunningStat:
    """Count, mean and variance per coordinate of every state pushed so far (n coordinates).

    Keeps the count, the mean and M2, the sum of squared deviations from the mean (Welford); the
    variance is M2 / count, like np.var. A batch is folded in with Chan et al.'s formula for
    merging two sets, so states pushed in pieces give the statistics of all of them, and no sum
    of squares that could lose precision is formed. Arrays are replaced, never changed in place.
    """

    def __init__(self, n):
        n = number_in(int, 1).check("n", n)
        self.count, self.mean, self.m2 = 0, np.zeros(n), np.zeros(n)

    @property
    def var(self):
        """Population variance per coordinate, like np.var (zeros before any state)."""
        if self.count == 0:
            return np.zeros_like(self.m2)
        return self.m2 / self.count

    def _combine(self, count, mean, m2):
        """Fold in another set of `count` states with mean `mean` and M2 `m2` (Chan et al.)."""
        if count == 0:
            return
        ### BEGIN SOLUTION running-stat
        total = self.count + count
        delta = mean - self.mean
        self.mean = self.mean + delta * (count / total)
        self.m2 = self.m2 + m2 + delta * delta * (self.count * count / total)
        self.count = total
        ### END SOLUTION running-stat

    def push_batch(self, states):
        """Add a batch of states, array (m, n); m may be 0."""
        states = _check_array("states", states, (None, self.mean.shape[0]))
        if states.shape[0] == 0:
            return
        ### BEGIN SOLUTION running-stat
        batch_mean = states.mean(axis=0)
        batch_m2 = ((states - batch_mean) ** 2).sum(axis=0)
        self._combine(states.shape[0], batch_mean, batch_m2)
        ### END SOLUTION running-stat

    def merge(self, other):
        """Fold another RunningStat of the same size into this one."""
        _check_same_size(self, other)
        self._combine(other.count, other.mean, other.m2)

    def copy(self):
        other = RunningStat(self.mean.shape[0])
        other.count, other.mean, other.m2 = self.count, self.mean.copy(), self.m2.copy()
        return other


# ---------------------------------------------------------------------------------------------
# The policy: pi(s) = theta diag(Sigma)^-1/2 (s - mu), the action is the argmax
# ---------------------------------------------------------------------------------------------

class LinearPolicy:
    """ARS V2's linear policy over p actions: scores theta diag(sigma)^-1/2 (s - mu), argmax.

    theta (p, n); mu (n,), the mean state; sigma (n,), the variances (the diagonal of Sigma).
    Ties go to the lowest action, as np.argmax. theta diag(sigma)^-1/2 and its product with mu
    are computed once, so a step costs one matrix-vector product.
    """

    def __init__(self, theta, mu, sigma):
        self.theta, self.mu, self.sigma = _check_policy(theta, mu, sigma)
        self.n_actions, self.n_features = self.theta.shape              # p, n
        self._weights = self.theta * normalization_scale(self.sigma)   # theta diag(Sigma)^-1/2
        self._offset = self._weights @ self.mu                          # ... times mu

    @classmethod
    def initial(cls, n_actions, n_features):
        """Algorithm 1's "Initialize: theta_0 = 0, mu_0 = 0, Sigma_0 = I": always action 0."""
        n_actions = number_in(int, 1).check("n_actions", n_actions)
        n_features = number_in(int, 1).check("n_features", n_features)
        return cls(np.zeros((n_actions, n_features)), np.zeros(n_features), np.ones(n_features))

    def scores(self, state):
        """The p scores of one state (n,) float64 (not checked: this is the hot path)."""
        return self._weights @ state - self._offset

    def act(self, state):
        """The action for one state (n,) float64, a Python int."""
        return int(np.argmax(self._weights @ state - self._offset))

    def act_batch(self, states):
        """The actions for a batch of states (m, n): int64 array (m,), each exactly `act`'s
        (numpy's stacked matmul makes one matrix-vector product per state, as `act` does)."""
        states = _check_array("states", states, (None, self.n_features))
        scores = np.matmul(self._weights, states[:, :, None])[:, :, 0] - self._offset
        return np.argmax(scores, axis=1).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# Rollouts: one episode of a policy, with gymnasium's API
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass
class Rollout:
    """One episode: the states acted on (T, n) float64 (not the state after the last action),
    the actions (T,) int64, the sum of the env's rewards (recorded, never trained on), T, and
    the last step's info dict."""
    observations: np.ndarray
    actions: np.ndarray
    env_return: float
    length: int
    last_info: dict


def rollout(env, policy, *, seed, max_steps=None):
    """One episode of `policy` (with act(state) and n_features) in `env` from env.reset(seed),
    until the env ends it or after max_steps steps; states as float64, actions as Python ints."""
    if max_steps is not None:
        max_steps = number_in(int, 1).check("max_steps", max_steps)
    n = policy.n_features
    obs, info = env.reset(seed=None if seed is None else int(seed))
    obs = _check_observation(obs, n)
    observations, actions, env_return = [], [], 0.0
    while max_steps is None or len(actions) < max_steps:
        action = policy.act(obs)
        observations.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        env_return += float(reward)
        if terminated or truncated:
            break
        obs = np.asarray(obs, dtype=np.float64).reshape(n)
    observations = _check_array("an observation of the env",
                                np.array(observations, dtype=np.float64).reshape(-1, n), (None, n))
    return Rollout(observations, np.array(actions, dtype=np.int64), env_return, len(actions), info)


# ---------------------------------------------------------------------------------------------
# The discriminator D_phi(s, a), trained with the least-squares loss; the reward -log(1 - D)
# ---------------------------------------------------------------------------------------------

# Departure from the paper: D is clipped to [REWARD_EPS, 1 - REWARD_EPS] before the reward
# -log(1 - D) is taken, so a step's reward is always finite: at most -log(1e-6) = 13.8.
REWARD_EPS = 1e-6


def _sigmoid(z):
    """1 / (1 + exp(-z)) without overflow for any finite z."""
    e = np.exp(-np.abs(z))
    return np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def least_squares_loss(z_exp, z_pol):
    """L_LS = 1/2 mean_expert[(D - b)^2] + 1/2 mean_policy[(D - a)^2], the paper's targets b = 1
    (expert) and a = 0 (policy), and its derivative in each pair's logit z, D = sigmoid(z).

    z_exp (m_e,), z_pol (m_p,): the logits of the expert's and of the policy's pairs. Returns
    (L, dL/dz of the expert's pairs (m_e,), dL/dz of the policy's pairs (m_p,)).
    """
    ### BEGIN SOLUTION ls-discriminator
    d_exp, d_pol = _sigmoid(z_exp), _sigmoid(z_pol)
    loss = 0.5 * np.mean((d_exp - 1.0) ** 2) + 0.5 * np.mean(d_pol ** 2)
    # Chain rule: dL/dD times dD/dz = D (1 - D), per pair, with the 1/m of the means.
    g_exp = (d_exp - 1.0) * d_exp * (1.0 - d_exp) / d_exp.shape[0]
    g_pol = d_pol * d_pol * (1.0 - d_pol) / d_pol.shape[0]
    return loss, g_exp, g_pol
    ### END SOLUTION ls-discriminator


def cross_entropy_loss(z_exp, z_pol):
    """GAIL's loss, L_CE = -mean_expert[log D] - mean_policy[log(1 - D)], and its derivative in
    each pair's logit (the same arguments and results as `least_squares_loss`).

    An alternative to the paper's least squares, for comparison (`train(disc_loss="ce")`).
    -log D = softplus(-z) and -log(1 - D) = softplus(z), computed without overflow.
    """
    def softplus(z):
        return np.log1p(np.exp(-np.abs(z))) + np.maximum(z, 0.0)

    loss = np.mean(softplus(-z_exp)) + np.mean(softplus(z_pol))
    g_exp = (_sigmoid(z_exp) - 1.0) / z_exp.shape[0]     # d softplus(-z)/dz = D - 1
    g_pol = _sigmoid(z_pol) / z_pol.shape[0]             # d softplus(z)/dz = D
    return loss, g_exp, g_pol


DISCRIMINATOR_LOSSES = {"ls": least_squares_loss, "ce": cross_entropy_loss}


class Discriminator:
    """D(s_hat, a) = sigmoid(w_a . s_hat + c_a): "this pair is the expert's", on normalised states.

    Departure from the paper: the paper gives D no architecture. This is the simplest that can
    say "action a fits state s" for the linear policy class: one logistic model per action, phi =
    (w, c), all 0 at the start (D = 1/2), trained by plain gradient descent. (A logistic model of
    [s, onehot(a)] could not: its logit u . s + v_a ranks the actions alike in every state.) And
    where Algorithm 1 writes the gradient inside the square, (grad D - b)^2, a typo, we minimise
    the least-squares loss itself, as the IJCNN version does.

    p actions, n features; l2 >= 0 weighs a penalty l2/2 ||w||^2 (not on c). The loss on a
    sigmoid saturates, so 0 is fine; a little stops D growing ever surer on separable data.
    loss: "ls" (`least_squares_loss`, the paper's) or "ce" (`cross_entropy_loss`, GAIL's).
    """

    def __init__(self, n_actions, n_features, *, l2=0.0, loss="ls"):
        n_actions = number_in(int, 1).check("n_actions", n_actions)
        n_features = number_in(int, 1).check("n_features", n_features)
        self.l2 = number_in(float, 0.0).check("l2", l2)
        self.loss = _check_choice("loss", loss, DISCRIMINATOR_LOSSES)
        self.weights = np.zeros((n_actions, n_features))   # w_a, one row per action
        self.bias = np.zeros(n_actions)                     # c_a

    def _logits(self, states, actions):
        """w_a . s_hat + c_a for every pair; (m,)."""
        return (states @ self.weights.T)[np.arange(states.shape[0]), actions] + self.bias[actions]

    def prob(self, states, actions):
        """D(s_hat, a) for normalised states (m, n) and int actions (m,): array (m,)."""
        states, actions = _check_pairs(self, "", states, actions)
        return _sigmoid(self._logits(states, actions))

    def loss_and_grad(self, s_exp, a_exp, s_pol, a_pol):
        """The loss on the expert's and the policy's pairs (normalised states (m, n), actions
        (m,), m >= 1 each) plus l2/2 ||w||^2, and its gradient: (L, dL/dw (p, n), dL/dc (p,))."""
        return self._loss_and_grad(*_check_disc_data(self, s_exp, a_exp, s_pol, a_pol))

    def _loss_and_grad(self, s_exp, a_exp, s_pol, a_pol):
        """`loss_and_grad` on pairs already checked: (L, dL/dw, dL/dc), L a Python float with the
        penalty l2/2 ||w||^2 in it, dL/dw an array (p, n) with the penalty's l2 w in it, dL/dc an
        array (p,); both new arrays, and the weights and the bias are left as they are."""
        p = self.weights.shape[0]
        loss, g_exp, g_pol = DISCRIMINATOR_LOSSES[self.loss](self._logits(s_exp, a_exp),
                                                             self._logits(s_pol, a_pol))
        loss = loss + 0.5 * self.l2 * np.sum(self.weights ** 2)
        ### BEGIN SOLUTION ls-discriminator
        grad_w, grad_c = self.l2 * self.weights, np.zeros(p)
        for states, actions, g in ((s_exp, a_exp, g_exp), (s_pol, a_pol, g_pol)):
            # dz_j/dw_a = s_hat_j if a_j == a else 0; dz_j/dc_a = [a_j == a].
            per_action = np.zeros((states.shape[0], p))
            per_action[np.arange(states.shape[0]), actions] = g
            grad_w = grad_w + per_action.T @ states
            grad_c = grad_c + per_action.sum(axis=0)
        return float(loss), grad_w, grad_c
        ### END SOLUTION ls-discriminator

    def update(self, s_exp, a_exp, s_pol, a_pol, *, steps, lr):
        """`steps` plain gradient-descent steps of size `lr`; returns the loss after them.

        Not Adam: no optimiser state to save and resume, and the loss is smooth with a bounded
        gradient (the sigmoid saturates), so a fixed step is enough.
        """
        pairs = _check_disc_data(self, s_exp, a_exp, s_pol, a_pol)
        steps = number_in(int, 0).check("steps", steps)
        lr = number_in(float, 0.0, above=True).check("lr", lr)
        for _ in range(steps):
            _, grad_w, grad_c = self._loss_and_grad(*pairs)
            self.weights = self.weights - lr * grad_w
            self.bias = self.bias - lr * grad_c
        _check_finite_disc(self)
        return self._loss_and_grad(*pairs)[0]

    def reward(self, states, actions):
        """The policy's reward per pair, -log(1 - D(s_hat, a)), D clipped (see REWARD_EPS)."""
        d = np.clip(self.prob(states, actions), REWARD_EPS, 1.0 - REWARD_EPS)
        return -np.log1p(-d)

    def copy(self):
        other = Discriminator(*self.weights.shape, l2=self.l2, loss=self.loss)
        other.weights, other.bias = self.weights.copy(), self.bias.copy()
        return other


# ---------------------------------------------------------------------------------------------
# The policy update: theta_{t+1} = theta_t + alpha / (N sigma_R) sum_{i<=K} (r+ - r-) delta_(i)
# ---------------------------------------------------------------------------------------------

def top_directions(r_plus, r_minus, top_k):
    """Indices (K,) of the K directions with the largest max(r+, r-), best first."""
    # Departure from the paper: exactly K are kept, ties going to the lower index (a stable
    # sort). The paper does not say how; ARS's code keeps every direction above a percentile,
    # which can keep more than K when returns tie.
    ### BEGIN SOLUTION ars-update
    best = np.maximum(r_plus, r_minus)
    return np.argsort(-best, kind="stable")[:top_k]
    ### END SOLUTION ars-update


def sigma_of_kept(r_plus, r_minus, keep):
    """sigma_R: the standard deviation (np.std) of the 2K returns r+ and r- (N,) of the kept
    directions `keep` (K,), as a numpy float."""
    ### BEGIN SOLUTION ars-update
    return np.std(np.concatenate([r_plus[keep], r_minus[keep]]))
    ### END SOLUTION ars-update


def ars_update(theta, deltas, r_plus, r_minus, *, step_size, top_k):
    """theta_{t+1} from theta_t (p, n), the directions delta_i (N, p, n), the returns r+ and r-
    (N,) of the rollouts of theta +- nu delta_i, alpha = step_size and K = top_k.

    sigma_R is the standard deviation (np.std) of the 2K kept returns. If it is 0 there is no
    direction to prefer and theta comes back unchanged (a copy). A tiny sigma_R cannot blow the
    step up: every kept return lies within sqrt(2K) sigma_R of their mean, so
    |r+ - r-| / sigma_R <= 2 sqrt(2K).
    """
    theta, deltas, r_plus, r_minus, step_size, top_k = _check_ars_update(
        theta, deltas, r_plus, r_minus, step_size, top_k)
    ### BEGIN SOLUTION ars-update
    n_directions = deltas.shape[0]
    keep = top_directions(r_plus, r_minus, top_k)
    sigma_r = sigma_of_kept(r_plus, r_minus, keep)
    if not (np.isfinite(sigma_r) and sigma_r > 0):
        return theta.copy()
    # Divided by N sigma_R as Algorithm 1 writes it. ARS divides by K sigma_R (K is their b): a
    # constant factor N/K on alpha, so an alpha tuned for ARS is N/K times too small here.
    step = np.tensordot(r_plus[keep] - r_minus[keep], deltas[keep], axes=1)   # (p, n)
    return theta + step_size / (n_directions * sigma_r) * step
    ### END SOLUTION ars-update


# =============================================================================================
# ===== end of Algorithm 1. Below: the plumbing (checks, train, resume), the experiment ========
# =============================================================================================
#
# Nothing below changes a number Algorithm 1 computes. `train` checks its arguments once,
# resumes from a saved state, runs the rollouts in worker processes and hands the loop above
# its `collect` and `after_iteration`. Then the resumable training state, the experiment on the
# highway (demonstrations, the BC baseline, evaluation, the comparison) and the command line.

import contextlib      # noqa: E402  (the plumbing's imports live with the plumbing)
import errno           # noqa: E402
import functools       # noqa: E402
import hashlib         # noqa: E402
import json            # noqa: E402
import multiprocessing  # noqa: E402
import multiprocessing.connection  # noqa: E402
import pickle          # noqa: E402
import signal          # noqa: E402
import threading       # noqa: E402
import time            # noqa: E402
import zipfile         # noqa: E402

# ---------------------------------------------------------------------------------------------
# Input checks: bad input raises ValueError naming what was wrong and what is allowed
# ---------------------------------------------------------------------------------------------


def _real(name, value):
    """`value` as a float64 array, if it holds real numbers (not complex, text or objects)."""
    array = np.asarray(value)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{name} must hold real numbers; got dtype {array.dtype}")
    return array.astype(np.float64, copy=False)


def _check_array(name, value, shape):
    """Return `value` as a finite float64 array of `shape` (None in shape: any size there)."""
    array = _real(name, value)
    wrong = any(s is not None and s != a for s, a in zip(shape, array.shape))
    if array.ndim != len(shape) or wrong:
        expected = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {expected}; got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf")
    return array


def _check_matrix(name, value):
    """Return `value` as a finite float64 2-D array with at least one row and column."""
    array = _real(name, value)
    if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"{name} must be a 2-D array (p actions, n features); "
                         f"got shape {array.shape}")
    return _check_array(name, array, array.shape)


def _check_actions(name, actions, length, n_actions):
    """Return `actions` as an int64 array (length,) with every value in [0, n_actions)."""
    actions = np.asarray(actions)
    if actions.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), one per state; got {actions.shape}")
    if not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"{name} must be integers; got dtype {actions.dtype}")
    if length and (actions.min() < 0 or actions.max() >= n_actions):
        raise ValueError(f"{name} must lie in [0, {n_actions}); got values from "
                         f"{actions.min()} to {actions.max()}")
    return actions.astype(np.int64)


def _check_same_size(stat, other):
    """ValueError unless `other` is a RunningStat of the same size as `stat`."""
    if not isinstance(other, RunningStat) or other.mean.shape != stat.mean.shape:
        raise ValueError(f"can only merge a RunningStat with {stat.mean.shape[0]} coordinates")


def _check_finite_disc(disc):
    """FloatingPointError if the discriminator's parameters are no longer finite."""
    if not (np.all(np.isfinite(disc.weights)) and np.all(np.isfinite(disc.bias))):
        raise FloatingPointError("discriminator parameters became NaN or inf")


def _check_observation(obs, n):
    """The env's first observation as a float64 vector of the policy's size n."""
    obs = np.asarray(obs, dtype=np.float64).reshape(-1)
    if obs.shape != (n,):
        raise ValueError(f"the env's observation has {obs.size} values; the policy expects {n}")
    return obs


def _check_choice(name, value, allowed):
    """`value` if it is one of `allowed` (strings); else ValueError listing them."""
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}; got {value!r}")
    return value


def _check_variances(sigma):
    """sigma as a float64 vector of finite variances >= 0 (for `normalization_scale`)."""
    sigma = np.asarray(sigma, dtype=np.float64)
    if sigma.ndim != 1:
        raise ValueError(f"sigma must be a vector of variances, shape (n,); "
                         f"got shape {sigma.shape}")
    if not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
        raise ValueError("sigma (variances) must be finite and >= 0")
    return sigma


def _check_normalize(states, mu, scale):
    """states and mu as float64 arrays that fit a normalisation scale of shape (n,)."""
    states = np.asarray(states, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    if mu.shape != scale.shape:
        raise ValueError(f"mu must have shape {scale.shape} like sigma; got {mu.shape}")
    if states.shape[-1:] != mu.shape:
        raise ValueError(f"states must have {mu.shape[0]} coordinates; got shape {states.shape}")
    return states, mu


def _check_policy(theta, mu, sigma):
    """theta (p, n), mu (n,), sigma (n,) as finite float64 copies (for `LinearPolicy`)."""
    theta = _check_matrix("theta", theta).copy()
    mu = _check_array("mu", mu, (theta.shape[1],)).copy()
    sigma = _check_array("sigma", sigma, (theta.shape[1],)).copy()
    return theta, mu, sigma


def _check_ars_update(theta, deltas, r_plus, r_minus, step_size, top_k):
    """The arguments of `ars_update`, checked and converted."""
    theta = _check_matrix("theta", theta)
    deltas = _check_array("deltas", deltas, (None,) + theta.shape)
    n_directions = deltas.shape[0]
    if n_directions < 1:
        raise ValueError("deltas must hold at least one direction")
    r_plus = _check_array("r_plus", r_plus, (n_directions,))
    r_minus = _check_array("r_minus", r_minus, (n_directions,))
    step_size = number_in(float, 0.0, above=True).check("step_size", step_size)
    top_k = number_in(int, 1, n_directions).check("top_k", top_k)
    return theta, deltas, r_plus, r_minus, step_size, top_k


def _check_pairs(disc, name, states, actions):
    """Normalised states (m, n) and actions (m,) that fit the discriminator `disc`."""
    states = _check_array(f"{name} states", states, (None, disc.weights.shape[1]))
    actions = _check_actions(f"{name} actions", actions, states.shape[0], disc.weights.shape[0])
    return states, actions


def _check_disc_data(disc, s_exp, a_exp, s_pol, a_pol):
    """The expert's and the policy's pairs for the discriminator, at least one of each."""
    s_exp, a_exp = _check_pairs(disc, "expert", s_exp, a_exp)
    s_pol, a_pol = _check_pairs(disc, "policy", s_pol, a_pol)
    if s_exp.shape[0] == 0 or s_pol.shape[0] == 0:
        raise ValueError("the discriminator needs at least one expert pair and one policy pair")
    return s_exp, a_exp, s_pol, a_pol


def _check_demos(demos, n_actions, n_features=None):
    """Validate demonstrations; return float64 observations (T, n) and int64 actions (T,).

    demos: a pair (observations, actions) or an object with .observations and .actions.
    n_features: the env's observation size, or None to accept any.
    """
    if isinstance(demos, (tuple, list)) and len(demos) == 2:
        observations, actions = demos
    elif hasattr(demos, "observations") and hasattr(demos, "actions"):
        observations, actions = demos.observations, demos.actions
    else:
        raise ValueError("demos must be a pair (observations, actions) or an object with "
                         ".observations and .actions")
    observations = np.asarray(observations)
    if not np.issubdtype(observations.dtype, np.number):
        raise ValueError(f"demo observations must be numbers; got dtype {observations.dtype}")
    if observations.ndim != 2 or observations.shape[0] < 1 or observations.shape[1] < 1:
        raise ValueError(f"demo observations must be a non-empty array (T, n); "
                         f"got shape {observations.shape}")
    if n_features is not None and observations.shape[1] != n_features:
        raise ValueError(f"demo observations have {observations.shape[1]} values per state; the "
                         f"env's observations have {n_features}")
    observations = _check_array("demo observations", observations, observations.shape)
    actions = _check_actions("demo actions", actions, observations.shape[0], n_actions)
    return observations, actions


# ---------------------------------------------------------------------------------------------
# train: Algorithm 1 with checked arguments, resume and worker processes
# ---------------------------------------------------------------------------------------------

def train(env, demos, *, iters, workers=1, max_steps=None, callback=None, state=None,
          oracle=None, **settings):
    """Train a linear policy by AILRS (Algorithm 1) to imitate `demos` in `env`; returns
    (policy, history): LinearPolicy(theta_T, mu_T, Sigma_T) and one dict per iteration run
    (resumed ones included), whose keys `_IterationRecorder` lists.

    env is any env with gymnasium's API and a discrete action space, or a zero-argument maker
    of one; its own reward is only recorded (env_return_mean), never trained on. The result
    depends only on the arguments (not on `workers`), given that env.reset(seed=s) fixes an
    episode.

    Args:
        demos: (observations (T, n), actions (T,)), or an object with .observations, .actions.
        iters: the iteration t to reach (a resumed run starts at state.iteration).
        settings: N, K, alpha, nu, the seed and D's settings, by keyword (n_directions=...):
            the train=True fields of `Config`, with its defaults and limits.
        workers: processes for the rollouts (1: this one). Each worker owns an env, made by the
            maker or copied from the instance (picklable unless the start method is fork).
            Where the env steps many episodes at once (`batch_of`), each process steps its share
            in lockstep (`rollout_batch`); the result is bit-identical either way.
        max_steps: cap on a training rollout's length (None: the env ends its episodes).
        callback: callback(state, record) after each iteration: a TrainState snapshot that
            training never changes (save it to checkpoint) and the history record, to which it
            may add numeric keys (the experiment's learning curve).
        state: a TrainState (from load_state) to continue, of a run with the same settings.
        oracle: None (AILRS) or a DIAGNOSTIC, not imitation: states (m, n) -> the expert's
            actions (m,); a step's reward is then 1 where the policy acted as the expert and 0
            elsewhere, the best any discriminator could give (a weak reward, or a starved
            search?). D is still trained and recorded, but unused.

    Raises:
        ValueError on bad arguments. KeyboardInterrupt propagates once the workers have stopped
        (`_stop_signals_deferred`), with the last snapshot handed to `callback` consistent.
        WorkerDied (a RuntimeError) if a worker dies; a worker's exception comes out here.
    """
    unknown = sorted(set(settings) - set(TRAIN_SETTINGS))
    if unknown:
        raise TypeError(f"train() got unknown setting(s) {unknown}; its settings are "
                        f"{', '.join(TRAIN_SETTINGS)}")
    hp = check_settings(Config(**settings))
    iters = number_in(int, 0, 10**6).check("iters", iters)
    workers = number_in(int, 1).check("workers", workers)
    if max_steps is not None:
        max_steps = number_in(int, 1).check("max_steps", max_steps)
    if callback is not None and not callable(callback):
        raise ValueError("callback must be None or callable as callback(state, record)")
    if oracle is not None and not callable(oracle):
        raise ValueError("oracle must be None or a function from states (m, n) to actions (m,)")

    env_instance, made_here = _resolve_env(env)
    pool = None
    try:
        n_actions, n_features = _env_sizes(env_instance)    # p, n
        demo_obs, demo_actions = _check_demos(demos, n_actions, n_features)
        config = dict(kept_settings(hp, max_steps),
                      demos_sha256=_pairs_digest(demo_obs, demo_actions))  # resume only with them
        if state is None:
            t, history = 0, []
            theta, stat, disc, rng = initialize(n_actions, n_features, hp)
        else:
            t, theta, stat, disc, rng, history = _resumed(state, config, n_actions, n_features,
                                                          iters)
        if workers > 1 and t < iters:
            with _stop_signals_deferred():
                pool = Workers(env, workers)
        if pool is not None:
            collect_rollouts = functools.partial(pool.collect, max_steps=max_steps)
        else:
            collect_rollouts = functools.partial(collect_batched, env_instance, {},
                                                 max_steps=max_steps)
        record = _IterationRecorder(history, demo_obs, demo_actions, config, callback)
        theta, stat, disc = algorithm_1(collect_rollouts, demo_obs, demo_actions, t, theta, stat,
                                        disc, rng, hp, iters=iters, after_iteration=record,
                                        oracle=_oracle_on_floats(oracle))
    finally:
        if pool is not None:
            with _stop_signals_deferred():
                pool.stop()
        if made_here and hasattr(env_instance, "close"):
            env_instance.close()

    return LinearPolicy(theta, *mu_sigma(stat)), record.history


def check_settings(config, name=str):
    """`config` with every setting as its field allows (numbers as the field's int or float),
    and K <= N; else a ValueError naming the first that is not as name(field)."""
    values = {}
    for field in dataclasses.fields(Config):
        allowed, value = field.metadata["allowed"], getattr(config, field.name)
        if isinstance(allowed, tuple):
            if not (isinstance(value, str) and value in allowed):
                raise ValueError(f"{name(field.name)} must be one of {', '.join(allowed)}; got "
                                 f"{value!r}")
        else:
            values[field.name] = allowed.check(name(field.name), value)
    if values["top_k"] > values["n_directions"]:
        raise ValueError(f"{name('top_k')} must be at most n_directions "
                         f"({values['n_directions']}); got {values['top_k']}")
    return dataclasses.replace(config, **values)


def allowed(name):
    """What the setting `name` may be: its Config field's `number_in` range or tuple of words."""
    return next(f for f in dataclasses.fields(Config) if f.name == name).metadata["allowed"]


def train_settings(config):
    """`train`'s settings in a Config, as its keywords."""
    return {name: getattr(config, name) for name in TRAIN_SETTINGS}


def kept_settings(config, max_steps=None):
    """What a run's checkpoint keeps of its settings (a resume must repeat them): `train`'s
    settings and max_steps."""
    return dict(train_settings(config), max_steps=max_steps)


def _pairs_digest(observations, actions):
    """SHA-256 of demonstrations as `train` sees them (float64 states, int64 actions)."""
    digest = hashlib.sha256(np.ascontiguousarray(observations, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(actions, dtype=np.int64).tobytes())
    return digest.hexdigest()


def demos_digest(demos):
    """The digest `train` pins a run's demonstrations by (see TrainState.config)."""
    return _pairs_digest(*_check_demos(demos, np.iinfo(np.int64).max))


def _oracle_on_floats(oracle):
    """The oracle as `algorithm_1` calls it, on float64 states; None stays None."""
    if oracle is None:
        return None

    def on_floats(states):
        actions = np.asarray(oracle(states))
        if actions.shape != (len(states),) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"the oracle must return one integer action per state; got "
                             f"shape {actions.shape}, dtype {actions.dtype}")
        return actions
    return on_floats


def _differing_keys(config, other):
    """The sorted keys whose values differ between two config dicts (one may lack a key)."""
    return sorted(key for key in set(config) | set(other) if config.get(key) != other.get(key))


def _resumed(state, config, n_actions, n_features, iters):
    """(t, theta, stat, disc, rng, history) to continue from a TrainState, which is not changed."""
    if not isinstance(state, TrainState):
        raise ValueError(f"state must be a TrainState or None; got {type(state).__name__}")
    differing = _differing_keys(config, state.config)
    if differing:
        raise ValueError(f"state comes from a run with other hyperparameters: {differing} "
                         "differ; resume with the same ones")
    if np.shape(state.theta) != (n_actions, n_features):
        raise ValueError(f"state's theta has shape {np.shape(state.theta)}; this env needs "
                         f"{(n_actions, n_features)}")
    if state.iteration > iters:
        raise ValueError(f"state is at iteration {state.iteration}, past iters={iters}")
    return (state.iteration, np.array(state.theta, dtype=np.float64), state.stat.copy(),
            state.disc.copy(), _generator_from_state(state.rng_state), list(state.history))


def _info_means(rollouts):
    """Mean over rollouts of each numeric entry of their last info dict (e.g. the highway's
    speed and counters), for progress reports; non-numeric entries are left out."""
    keys = [k for k, v in rollouts[0].last_info.items()
            if isinstance(v, (bool, int, float, np.number)) and np.isfinite(float(v))]
    return {k: float(np.mean([float(r.last_info.get(k, np.nan)) for r in rollouts]))
            for k in keys}


class _IterationRecorder:
    """`after_iteration` for `algorithm_1`: appends the iteration's record to the history and
    hands a TrainState snapshot and the record to the user's callback."""

    def __init__(self, history, demo_obs, demo_actions, config, callback):
        self.history, self.config, self.callback = history, config, callback
        self.demo_obs, self.demo_actions = demo_obs, demo_actions
        self.started = time.perf_counter()

    def __call__(self, t, theta, stat, disc, rng, *, rollouts, returns, disc_loss, expert_hat,
                 policy_hat, policy_actions):
        if not np.all(np.isfinite(theta)):
            raise FloatingPointError("theta became NaN or inf")
        r_plus, r_minus = returns[0::2], returns[1::2]
        keep = top_directions(r_plus, r_minus, self.config["top_k"])
        record = {
            "iteration": t - 1,
            "d_expert": float(np.mean(disc.prob(expert_hat, self.demo_actions))),
            "d_policy": float(np.mean(disc.prob(policy_hat, policy_actions))),
            "reward_mean": float(np.mean(returns)),
            "reward_max": float(np.max(returns)),
            "disc_loss": float(disc_loss),
            "sigma_r": float(sigma_of_kept(r_plus, r_minus, keep)),
            "episode_length_mean": float(np.mean([r.length for r in rollouts])),
            "env_return_mean": float(np.mean([r.env_return for r in rollouts])),
            "info_mean": _info_means(rollouts),
            "states_seen": int(stat.count),
            "theta_norm": float(np.linalg.norm(theta)),
            "seconds": time.perf_counter() - self.started,
        }
        self.history.append(record)
        if self.callback is not None:
            snapshot = TrainState(t, theta.copy(), stat.copy(), disc.copy(),
                                  rng.bit_generator.state, list(self.history), dict(self.config))
            self.callback(snapshot, record)
        self.started = time.perf_counter()


# The rollouts of an iteration: in batches in this process, or in worker processes (`Workers`).

# The most episodes `collect_batched` steps as one batch; a bigger share of rollouts runs as
# several batches, one after another, and the Rollouts stay the same, bit for bit. This bounds
# what one batch allocates whatever N is: each episode has a pymunk space, and pymunk out of
# memory crashes the process instead of raising MemoryError. Bigger batches are no faster:
# 17,000 episode-steps a second at 64 and at 128 on the experiment's highway here, 15,000 at 256.
BATCH_EPISODES_MAX = 64


def collect_batched(env, batches, thetas, mu, sigma, seeds, max_steps=None):
    """`collect`, stepping the rollouts in batches of up to BATCH_EPISODES_MAX episodes
    (`rollout_batch`) where the env can step many episodes at once: it has
    ``batch_of(size)``, as the highway does, looked up on ``env.unwrapped`` where there is one
    (gymnasium's wrappers, as gymnasium.make adds them, do not pass it on; the batch then runs
    without them). Any other env runs `collect`. The Rollouts are the same, bit for bit.
    `batches` keeps the batches made so far, by size."""
    batch_of = getattr(getattr(env, "unwrapped", env), "batch_of", None)
    if not callable(batch_of) or not thetas:
        return collect(env, thetas, mu, sigma, seeds, max_steps)
    rollouts = []
    for start in range(0, len(thetas), BATCH_EPISODES_MAX):
        part = slice(start, start + BATCH_EPISODES_MAX)
        policies = [LinearPolicy(theta, mu, sigma) for theta in thetas[part]]
        if len(policies) not in batches:
            batches[len(policies)] = batch_of(len(policies))
        rollouts += rollout_batch(batches[len(policies)], policies, seeds=seeds[part],
                                  max_steps=max_steps)
    return rollouts


class WorkerDied(RuntimeError):
    """A worker process ended (killed, out of memory, ...) before it sent back its rollouts."""


class Workers:
    """PLUMBING: `count` worker processes for the rollouts, each with its own env and its own
    pipe to this process: `collect` hands worker i the i-th share of an iteration, `run` sends
    the shares and waits for the answers, `stop` ends every worker within a few seconds.

    Not multiprocessing.Pool or ProcessPoolExecutor: their workers share queues guarded by
    locks, and a worker killed while it holds one (the out-of-memory killer, a SIGTERM to the
    process group) can leave Pool waiting forever or the executor's shutdown waiting on what
    the others still run. Here nothing is shared: a dead worker is seen at once by its process
    sentinel (WorkerDied) and never replaced; stopping closes the pipes, then SIGKILLs any
    worker left after STOP_JOIN_SECONDS. Workers ignore Ctrl-C, SIGTERM and SIGHUP (the parent
    handles them: `_stop_signals_deferred`), end with their parent under any start method
    (`_end_with_parent`) and run BLAS on one thread (`_one_blas_thread`).
    """

    def __init__(self, env, count):
        self.processes, self.pipes = [], []
        self.busy = set()            # the workers that have a share and have not answered
        try:
            for _ in range(count):
                ours, theirs = multiprocessing.Pipe()
                process = multiprocessing.Process(
                    target=_worker_main, daemon=True, args=(env, theirs, self.pipes + [ours]))
                try:
                    process.start()
                except OSError as error:   # fork's ENOMEM: the system is out of memory
                    if error.errno != errno.ENOMEM:
                        raise
                    raise MemoryError(f"starting worker {len(self.processes) + 1} of {count}: "
                                      f"{error.strerror}") from None
                theirs.close()
                self.processes.append(process)
                self.pipes.append(ours)
        except BaseException:
            self.stop()
            raise

    def collect(self, thetas, mu, sigma, seeds, max_steps=None):
        """`collect` in the workers: worker i runs rollouts i, i + count, i + 2 count, ... (by
        `collect_batched`); the Rollouts come back in order."""
        count = len(self.processes)
        shares = [(thetas[i::count], mu, sigma, seeds[i::count], max_steps) for i in range(count)]
        rollouts = [None] * len(thetas)
        for i, share in enumerate(self.run(shares)):
            rollouts[i::count] = [Rollout(*fields) for fields in share]
        return rollouts

    def run(self, shares):
        """Worker i's rollouts of shares[i], for every i. A Ctrl-C or SIGTERM meanwhile waits for
        them, at most STOP_GRACE_SECONDS, then is raised (see `_stop_signals_deferred`)."""
        replies = {}
        with _stop_signals_deferred() as noted:
            for i, share in enumerate(shares):
                self._send(i, share)
            self._wait(replies, len(shares), noted)
        self._wait(replies, len(shares), [])   # only if a noted signal's handler did not raise
        results = []
        for i in range(len(shares)):
            kind, value = replies[i]
            if kind == "error":
                if isinstance(value, MemoryError):    # say whose memory ran out
                    raise MemoryError(f"in worker {i + 1} of {len(shares)}: {value}") from value
                raise value
            results.append(value)
        return results

    def _wait(self, replies, count, noted):
        """Fill replies {i: reply} from workers 0..count-1 until all are in, or until
        STOP_GRACE_SECONDS after a signal was noted."""
        deadline = None
        while len(replies) < count:
            if noted and deadline is None:
                deadline = time.monotonic() + STOP_GRACE_SECONDS
            if deadline is not None and time.monotonic() > deadline:
                return
            waiting = [i for i in range(count) if i not in replies]
            ready = multiprocessing.connection.wait(
                [self.pipes[i] for i in waiting]
                + [self.processes[i].sentinel for i in waiting], timeout=0.05)
            for i in waiting:
                if self.pipes[i] in ready or self.processes[i].sentinel in ready:
                    replies[i] = self._receive(i)

    def _send(self, i, share):
        self.busy.add(i)
        try:
            self.pipes[i].send(share)
        except OSError:             # BrokenPipeError: the worker is gone
            self._died(i)

    def _receive(self, i):
        try:
            if self.pipes[i].poll():
                reply = self.pipes[i].recv()
                self.busy.discard(i)
                return reply
        except (EOFError, OSError):
            pass
        self._died(i)

    def _died(self, i):
        process = self.processes[i]
        process.join(1.0)
        code = process.exitcode
        how = ("is still running but closed its pipe" if code is None else
               f"was killed by signal {-code} ({signal.Signals(-code).name})" if code < 0 else
               f"exited with code {code}")
        raise WorkerDied(f"worker {i + 1} of {len(self.processes)} (pid {process.pid}) {how} "
                         "before it sent back its rollouts")

    def stop(self):
        """End every worker: close the pipes, at which an idle worker ends; SIGKILL one still
        busy with a share nobody will read (the iteration was abandoned), and any still there
        after STOP_JOIN_SECONDS."""
        for pipe in self.pipes:
            pipe.close()
        for i in self.busy:
            self.processes[i].kill()
        deadline = time.monotonic() + STOP_JOIN_SECONDS
        for process in self.processes:
            process.join(max(0.0, deadline - time.monotonic()))
        for process in self.processes:
            if process.is_alive():
                process.kill()
            process.join(STOP_JOIN_SECONDS)


_STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                      if hasattr(signal, name))
STOP_GRACE_SECONDS = 2.0    # how long a Ctrl-C or SIGTERM waits for the workers' rollouts
STOP_JOIN_SECONDS = 1.0     # how long stopping waits for a worker to end before SIGKILL


@contextlib.contextmanager
def _stop_signals_deferred():
    """Defer Ctrl-C (SIGINT), SIGTERM and SIGHUP for the block: they are noted, not raised,
    and the first one is delivered to its own handler as the block ends (KeyboardInterrupt, or
    `highway.Terminated`). Yields the list of the signals noted so far.

    Why: Python raises KeyboardInterrupt wherever the main thread happens to be. Deferred, the
    signal finds the workers idle and their pipes empty (`Workers.run` waits for the
    iteration's rollouts, at most STOP_GRACE_SECONDS), so what the run keeps is always a whole
    iteration's, and stopping the workers never races their replies. (With multiprocessing.Pool
    the race can hang terminate() on a lock a killed worker held. Blocking the
    signals with pthread_sigmask is not enough: the kernel then hands them to another thread,
    numpy's BLAS threads for one, and Python still runs the handler in the main thread.) A
    process forked meanwhile (a worker) ignores them, as `_worker_main` then arranges for good.
    `python tests/bench.py --signals` measures the stops. Only the main thread receives
    signals and may set handlers: elsewhere, and for a signal whose handler was not set from
    Python or is ignored, the block runs as it is.
    """
    previous = {signum: signal.getsignal(signum) for signum in _STOP_SIGNALS}
    previous = {signum: handler for signum, handler in previous.items()
                if handler is not None and handler is not signal.SIG_IGN}
    if threading.current_thread() is not threading.main_thread():
        yield []
        return
    noted, owner = [], os.getpid()

    def note(signum, frame):
        if os.getpid() == owner:   # not in a worker forked meanwhile: it ignores them
            noted.append(signum)

    for signum in previous:
        signal.signal(signum, note)
    try:
        yield noted
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if noted:
            signal.raise_signal(noted[0])


def _worker_main(env, pipe, parent_ends):
    """A worker process (see `Workers`): make its own environment, then run every share of
    rollouts the parent sends (thetas, mu, sigma, seeds, max_steps), sending back
    ("rollouts", [the fields of each Rollout, ...]) or ("error", exception), until the parent
    closes the pipe or is gone; then end quietly, without a traceback."""
    for signum in _STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    for end in parent_ends:      # the parent's ends (inherited on fork): closed, so that the
        end.close()              # parent's close, or its death, is this end's EOF
    _end_with_parent()
    _one_blas_thread()
    batches, failure = {}, None
    try:
        env = _resolve_env(env)[0]
    except Exception as error:   # sent back as the answer to the first share
        failure = error
    try:
        while True:
            try:
                share, problem = pipe.recv(), failure    # (thetas, mu, sigma, seeds, max_steps)
            except MemoryError as error:                 # answered like an error in a share
                share, problem = None, error
            try:
                if problem is not None:
                    raise problem
                # plain fields, not Rollouts: a class pickles by its module's name, and under
                # a profiler or runpy this file's module is not the one called __main__
                rollouts = collect_batched(env, batches, *share)
                reply = ("rollouts", [(r.observations, r.actions, r.env_return, r.length,
                                       r.last_info) for r in rollouts])
            except Exception as error:
                reply = ("error", _picklable(error))
            try:
                pipe.send(reply)
            except MemoryError as error:                 # the rollouts fit; their message did not
                pipe.send(("error", MemoryError(f"sending back the rollouts: {error}")))
    except (EOFError, OSError):
        return                   # the parent closed the pipe or is gone


def _end_with_parent():
    """End this worker process the moment its parent (the trainer) ends, idle or in the middle
    of a share: a thread waits on multiprocessing's parent sentinel, which every start method
    (fork, forkserver, spawn) provides, then exits at once. (os.getppid() cannot tell: under
    forkserver a worker's parent process is the fork server. The worker holds no file or lock
    that needs cleaning up.)"""
    parent = multiprocessing.parent_process()
    if parent is None:           # not a multiprocessing child: nothing to watch
        return

    def watch():
        parent.join()
        os._exit(0)

    threading.Thread(target=watch, name="ailrs-parent-watch", daemon=True).start()


def _picklable(error):
    """The exception itself if it survives pickling, else a RuntimeError saying what it was."""
    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:
        return RuntimeError(f"in a worker process: {type(error).__name__}: {error}")


def _one_blas_thread():
    """Ask the OpenBLAS that numpy loaded to use one thread in this process, as threadpoolctl
    does; returns whether it found one. (OPENBLAS_NUM_THREADS=1 does it too, but only before
    numpy loads, and a forked worker inherits numpy loaded.) Worker processes already share
    the cores, so BLAS threads of their own would only oversubscribe them; no result changes
    (the workers' rollouts equal the single process's, a test checks it). Another BLAS, or a
    system without /proc, is left as it is. The maps are read as bytes: a mapped file's name
    may be any bytes (not UTF-8, spaces), and only OpenBLAS's own name is decoded, as the file
    system does (os.fsdecode)."""
    import ctypes
    try:
        with open("/proc/self/maps", "rb") as maps:
            # A line: address, permissions, offset, device, inode and, for a file, its name.
            names = (line.rstrip(b"\n").split(maxsplit=5)[5:] for line in maps)
            paths = sorted({name[0] for name in names
                            if name and b"openblas" in name[0].lower() and b".so" in name[0]})
    except OSError:
        return False
    for path in paths:
        try:
            library = ctypes.CDLL(os.fsdecode(path))
        except OSError:
            continue
        for name in ("openblas_set_num_threads", "openblas_set_num_threads64_",
                     "scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_"):
            setter = getattr(library, name, None)
            if setter is not None:
                setter(1)
                return True
    return False


def rollout_batch(batch, policies, *, seeds, max_steps=None):
    """`rollout` of policies[b] from seeds[b] for every b, in lockstep in a batch env.

    `batch` steps len(policies) episodes at once: ``run_episodes(act, seeds, max_steps)``, with
    act(observations (B, n), running (B,)) -> actions (B,), returns (observations (B, T, n),
    actions (B, T), rewards (B, T), infos, lengths (B,)), and ``info_of(b, info)`` gives
    episode b's info dict (`highway.HighwayBatch` is one). The policies' scores are one batched
    matrix product; numpy computes it exactly as B separate `LinearPolicy.act` would, so the
    Rollouts equal those of `rollout`, bit for bit (a test checks it).
    """
    if max_steps is not None:
        max_steps = number_in(int, 1).check("max_steps", max_steps)
    n = policies[0].n_features
    weights = np.stack([policy._weights for policy in policies])    # (B, p, n)
    offsets = np.stack([policy._offset for policy in policies])     # (B, p)

    def act(obs, running):   # every observation the episodes record passes through here
        obs = _check_array("an observation of the env",
                           np.asarray(obs, dtype=np.float64).reshape(len(policies), -1),
                           (len(policies), n))
        return np.argmax(np.matmul(weights, obs[:, :, None])[:, :, 0] - offsets, axis=1)

    states, actions, rewards, infos, lengths = batch.run_episodes(
        act, [None if seed is None else int(seed) for seed in seeds], max_steps)
    rollouts = []
    for b, length in enumerate(lengths):
        observations = states[b, :length].astype(np.float64)   # checked by `act`
        rollouts.append(Rollout(observations, actions[b, :length].astype(np.int64),
                                sum(float(reward) for reward in rewards[b, :length]), int(length),
                                batch.info_of(b, infos[length - 1])))
    return rollouts


def _resolve_env(env):
    """(instance, made_here): `env` itself if it is an environment, else the one env() makes.

    A class (e.g. `MyEnv`) has reset and step too, but is a maker: it is called.
    """
    if not isinstance(env, type) and hasattr(env, "reset") and hasattr(env, "step"):
        return env, False
    if callable(env):
        made = env()
        if not (hasattr(made, "reset") and hasattr(made, "step")):
            raise ValueError("the env maker must return an environment with reset() and step()")
        return made, True
    raise ValueError("env must be an environment with reset() and step(), or a zero-argument "
                     f"callable that makes one; got {type(env).__name__}")


def _env_sizes(env):
    """(p, n): the number of discrete actions and the size of a flattened observation."""
    try:
        n_actions = env.action_space.n
        obs_shape = tuple(env.observation_space.shape)
    except (AttributeError, TypeError) as error:
        raise ValueError("env must have a discrete action_space (with .n) and an "
                         "observation_space with a .shape") from error
    if getattr(env.action_space, "start", 0) != 0:
        raise ValueError("the discrete action space must start at 0")
    n_actions = number_in(int, 1).check("env.action_space.n", n_actions)
    n_features = number_in(int, 1).check("the observation size",
                                         int(np.prod(obs_shape, dtype=np.int64)))
    return n_actions, n_features


# ---------------------------------------------------------------------------------------------
# The training state: everything needed to continue a run exactly where it stopped
# ---------------------------------------------------------------------------------------------

# Version tag written into every saved training state, and the most bytes of arrays a state may
# declare (checked from the .npy headers before any data is read).
STATE_FORMAT = "ailrs-train-state-v1"
MAX_STATE_BYTES = 2**30


@dataclasses.dataclass
class TrainState:
    """Everything `train` needs to continue a run bit-identically.

    Attributes:
        iteration: t, the number of completed iterations.
        theta: array (p, n), theta_t.
        stat: RunningStat of every training state so far (gives mu_t, Sigma_t).
        disc: Discriminator, phi after iteration t - 1.
        rng_state: the generator's bit_generator.state (a dict of ints and strings).
        history: list of per-iteration dicts, one per completed iteration.
        config: the hyperparameters the run was started with; resuming requires the same.
        run: in an experiment's run folder, what ties the state to its run (`run_identity`);
            None elsewhere.
    """
    iteration: int
    theta: np.ndarray
    stat: RunningStat
    disc: Discriminator
    rng_state: dict
    history: list
    config: dict
    run: dict = None

    def policy(self):
        """The current policy: LinearPolicy(theta_t, mu_t, Sigma_t)."""
        return LinearPolicy(self.theta, *mu_sigma(self.stat))


def _json_array(value):
    """A JSON text as a uint8 array (np.savez stores it without pickle)."""
    return np.frombuffer(json.dumps(value, allow_nan=False).encode("utf-8"), dtype=np.uint8)


def save_state(path, state):
    """Write a TrainState to one .npz file, atomically (see `expert.write_atomic`).

    Only plain numeric arrays are stored (the generator state, the history and the config as
    JSON text in uint8 arrays), so loading needs no pickle.

    Args:
        path: the file to write (written as given; no ".npz" is appended).
        state: a TrainState.
    """
    if not isinstance(state, TrainState):
        raise ValueError(f"state must be a TrainState; got {type(state).__name__}")
    arrays = {
        "format": _json_array(STATE_FORMAT),
        "iteration": np.array(state.iteration, dtype=np.int64),
        "theta": np.asarray(state.theta, dtype=np.float64),
        "stat_count": np.array(state.stat.count, dtype=np.int64),
        "stat_mean": state.stat.mean.copy(), "stat_m2": state.stat.m2.copy(),
        "disc_weights": state.disc.weights.copy(), "disc_bias": state.disc.bias.copy(),
        "disc_l2": np.array(state.disc.l2),
        "rng_state": _json_array(state.rng_state),
        "history": _json_array(state.history),
        "config": _json_array(state.config),
    }
    if state.run is not None:
        arrays["run"] = _json_array(state.run)
    from expert import write_atomic   # the project's file helpers (imports go one way)
    write_atomic(path, lambda f: np.savez(f, **arrays))


def _stat_from_arrays(count, mean, m2):
    """A RunningStat from its saved count, mean and M2; bad values: ValueError."""
    mean = _check_array("mean", mean, (None,))
    m2 = _check_array("m2", m2, mean.shape)
    count = np.asarray(count)
    if count.shape != () or not np.issubdtype(count.dtype, np.integer) or count < 0:
        raise ValueError(f"count must be an integer scalar >= 0; got {count!r}")
    if np.any(m2 < 0):
        raise ValueError("m2 (sums of squared deviations) must be >= 0")
    stat = RunningStat(mean.shape[0])
    stat.count, stat.mean, stat.m2 = int(count), mean.copy(), m2.copy()
    return stat


def _disc_from_arrays(weights, bias, l2, loss):
    """A Discriminator from its saved weights, bias, l2 and loss; bad values: ValueError."""
    weights = _check_matrix("weights", weights)
    disc = Discriminator(weights.shape[0], weights.shape[1], l2=float(np.asarray(l2)), loss=loss)
    disc.weights = weights.copy()
    disc.bias = _check_array("bias", bias, (weights.shape[0],)).copy()
    return disc


def load_state(path):
    """Read a TrainState written by `save_state` (a regular file: see `expert.open_regular`).

    Raises:
        FileNotFoundError: if there is no such file.
        OSError: if it is not a regular file (a symbolic link, a folder, a fifo, ...).
        ValueError: if the file is corrupt, truncated, not a training state, or misses a key.
    """
    from expert import open_regular
    keys = ("format", "iteration", "theta", "stat_count", "stat_mean", "stat_m2",
            "disc_weights", "disc_bias", "disc_l2", "rng_state", "history", "config")
    with open_regular(path) as file:
        return _load_state(path, file, keys)


def _load_state(path, file, keys):
    from expert import npz_headers
    try:
        headers = npz_headers(file, MAX_STATE_BYTES)   # sizes and dtypes, before any data
        file.seek(0)
        with np.load(file, allow_pickle=False) as data:
            missing = [key for key in keys if key not in data.files]
            if missing:
                raise ValueError(f"missing key(s) {missing}")
            arrays = {key: data[key] for key in keys + (("run",) if "run" in headers else ())}
        texts = {}
        for key in ("format", "rng_state", "history", "config", "run"):
            if key not in arrays:
                continue
            if arrays[key].dtype != np.uint8 or arrays[key].ndim != 1:
                raise ValueError(f"{key} must be JSON text stored as a uint8 array")
            texts[key] = _json_text(arrays[key], key)
        if texts["format"] != STATE_FORMAT:
            raise ValueError(f"format is {texts['format']!r}, expected {STATE_FORMAT!r}")
        iteration = arrays["iteration"]
        if iteration.shape != () or not np.issubdtype(iteration.dtype, np.integer) or iteration < 0:
            raise ValueError("iteration must be an integer scalar >= 0")
        theta = _check_matrix("theta", arrays["theta"])
        stat = _stat_from_arrays(arrays["stat_count"], arrays["stat_mean"], arrays["stat_m2"])
        if not isinstance(texts["config"], dict):
            raise ValueError("config must be a dict")
        disc = _disc_from_arrays(arrays["disc_weights"], arrays["disc_bias"], arrays["disc_l2"],
                                 texts["config"].get("disc_loss", "ls"))
        if stat.mean.shape[0] != theta.shape[1] or disc.weights.shape != theta.shape:
            raise ValueError("theta, the running statistic and the discriminator disagree in size")
        history, config, rng_state = texts["history"], texts["config"], texts["rng_state"]
        _check_history(history, int(iteration))
        _generator_from_state(rng_state)   # raises ValueError if the state is unusable
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, TypeError, ValueError) as error:
        # BadZipFile: a corrupt or truncated file; ValueError also covers bad JSON and
        # UnicodeDecodeError.
        raise ValueError(f"{path}: not a valid AILRS training state: {error}") from None
    return TrainState(int(iteration), theta, stat, disc, rng_state, history, config,
                      texts.get("run"))


def _json_text(array, key):
    """The JSON value a uint8 array holds (see `_json_array`); ValueError naming `key`."""
    from expert import parse_json
    return parse_json(array.tobytes().decode("utf-8", "strict"), key)


def _check_history(history, iteration):
    """A history as `train` writes it: one dict per completed iteration, record t with
    "iteration": t, "info_mean" a dict of names to numbers, every other value a finite number."""
    if not isinstance(history, list) or len(history) != iteration:
        raise ValueError("history must be a list of one dict per completed iteration")
    for t, record in enumerate(history):
        if not isinstance(record, dict):
            raise ValueError(f"history record {t} must be a dict; got {record!r}")
        missing = sorted(set(_HISTORY_KEYS) - set(record))
        if missing:
            raise ValueError(f"history record {t} lacks {missing}")
        if not (isinstance(record["iteration"], int) and record["iteration"] == t):
            raise ValueError(f"history record {t} says iteration {record['iteration']!r}")
        info = record["info_mean"]
        if not (isinstance(info, dict) and all(map(_is_number, info.values()))):
            raise ValueError(f"history record {t}: info_mean must map names to numbers; got "
                             f"{info!r}")
        odd = [key for key, value in record.items() if key != "info_mean" and not _is_number(value)]
        if odd:
            raise ValueError(f"history record {t}: {odd[0]} must be a finite number; got "
                             f"{record[odd[0]]!r}")


_HISTORY_KEYS = ("iteration", "d_expert", "d_policy", "reward_mean", "reward_max", "disc_loss",
                 "sigma_r", "episode_length_mean", "env_return_mean", "info_mean",
                 "states_seen", "theta_norm", "seconds")


def _is_number(value):
    """An int or a finite float (as JSON gives them), not a bool."""
    if isinstance(value, bool):
        return False
    return isinstance(value, int) or (isinstance(value, float) and bool(np.isfinite(value)))


def _generator_from_state(rng_state):
    """A numpy Generator (PCG64, what default_rng makes) set to `rng_state`; ValueError if bad."""
    if not isinstance(rng_state, dict) or rng_state.get("bit_generator") != "PCG64":
        raise ValueError("rng_state must be the state of a PCG64 bit generator")
    rng = np.random.Generator(np.random.PCG64())
    try:
        rng.bit_generator.state = rng_state
    except (TypeError, KeyError, ValueError, OverflowError) as error:
        raise ValueError(f"rng_state is not a usable PCG64 state: {error}") from error
    return rng


# =============================================================================================
# The experiment: `python ailrs.py` on the highway
# =============================================================================================
#
# Record (or reuse) the expert's demonstrations, train AILRS, fit the BC baseline, evaluate
# Expert, AILRS and BC on held-out episodes, and print the paper's comparison. This is the only
# part of the file that knows the highway; it imports `highway` and `expert` where it needs them.

# Env seeds. train() draws its rollouts' seeds from [0, 2**31 - 1); demonstrations, evaluation
# and the learning curve use seeds at and above 2**31, so the sets are disjoint by construction.
DEMO_SEED_BASE = 2**31
EVAL_SEED_BASE = 2**31 + 10**6
CURVE_SEED_BASE = 2**31 + 2 * 10**6     # the learning curve's episodes (see Config.eval_every)


def check_config(config, source=None):
    """`config`, checked as `check_settings` does (numbers as their fields' types) and with a
    highway that fits its traffic; else a ValueError naming the first setting that is not
    allowed, as "--flag ..." or, with `source` (the file it came from), as "source: field"."""
    def name(field):
        return f"--{field.replace('_', '-')}" if source is None else f"{source}: {field}"

    config = check_settings(config, name)
    make_highway(config)  # an impossible highway raises its own ValueError
    return config


def env_config(config):
    """The highway keywords a Config sets."""
    return dict(n_rays=config.n_rays, episode_seconds=config.episode_seconds,
                vehicles=config.vehicles)


def make_highway(config, **kwargs):
    """The experiment's highway for a Config (imported here: the top of this file needs numpy
    alone)."""
    from highway import Highway
    return Highway(**kwargs, **env_config(config))


def record_demonstrations(config):
    """The experiment's demonstrations: config.demo_episodes expert episodes on its highway,
    episode i from env seed DEMO_SEED_BASE + i."""
    from expert import Expert, record
    env = make_highway(config)
    return record(env, Expert.for_env(env), config.demo_episodes, DEMO_SEED_BASE)


def highway_maker(config):
    """A picklable zero-argument maker of the experiment's highway, for `train`'s workers."""
    from highway import Highway
    return functools.partial(Highway, **env_config(config))


# ---------------------------------------------------------------------------------------------
# The baseline: behaviour cloning (BC), the same linear policy class fitted by softmax regression
# ---------------------------------------------------------------------------------------------
#
# BC reads the demonstrations as a labelled data set, state -> action, and fits the policy class
# AILRS trains, scores theta diag(sigma)^-1/2 (s - mu) and the argmax, with mu and sigma the mean
# and variance of the demonstration states: multinomial logistic regression (softmax
# cross-entropy), its gradient written out by hand, minimised by full-batch gradient descent.

def _log_softmax(logits):
    """Row-wise log softmax of an (m, p) array, shifted by the row maximum: exp cannot overflow."""
    z = logits - logits.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


def bc_loss_and_grad(theta, states_hat, actions, l2):
    """(L, dL/dtheta) of theta (p, n) on normalised states (m, n) and the expert's actions (m,):
    L = mean_j -log softmax(theta s_hat_j)[a_j] + l2/2 ||theta||^2. By hand: d/dlogits of
    -log softmax(z)[a] is softmax(z) - onehot(a), so dL/dtheta = mean_j (softmax_j - onehot_j)
    s_hat_j^T + l2 theta."""
    m = states_hat.shape[0]
    log_probs = _log_softmax(states_hat @ theta.T)                  # (m, p)
    probs = np.exp(log_probs)
    rows = np.arange(m)
    loss = -log_probs[rows, actions].mean() + 0.5 * l2 * np.sum(theta * theta)
    probs[rows, actions] -= 1.0                                     # softmax - onehot
    grad = probs.T @ states_hat / m + l2 * theta
    return float(loss), grad


def fit_bc(observations, actions, n_actions, *, steps=500, lr=None, l2=1e-4):
    """BC: fit the linear policy to the demonstrations (T, n) and actions (T,) in [0, n_actions)
    by softmax regression; returns (theta, mu, sigma) for `LinearPolicy`, no randomness.

    mu and sigma are the demonstration states' mean and (population) variance; theta, from 0,
    minimises the mean cross-entropy of the normalised states plus l2/2 ||theta||^2 by `steps`
    of full-batch gradient descent. lr=None takes 1/L, L = 0.5 * the largest eigenvalue of
    S_hat^T S_hat / T + l2, a bound on the loss's curvature, so a step never overshoots whatever
    the features' scale. A little l2 keeps theta finite on separable data. No bias term, as
    `LinearPolicy` has none: BC cannot prefer an action (a frequent "keep lane") regardless of
    the state.
    """
    n_actions = number_in(int, 1).check("n_actions", n_actions)
    observations, actions = _check_demos((observations, actions), n_actions)
    steps = number_in(int, 0).check("steps", steps)
    l2 = number_in(float, 0.0).check("l2", l2)
    if lr is not None:
        lr = number_in(float, 0.0, above=True).check("lr", lr)

    mu = observations.mean(axis=0)
    sigma = observations.var(axis=0)
    states_hat = normalize(observations, mu, sigma)
    if lr is None:
        gram = states_hat.T @ states_hat / states_hat.shape[0]
        curvature = 0.5 * np.linalg.eigvalsh(gram)[-1] + l2
        lr = 1.0 / curvature if curvature > 0 else 1.0   # all coordinates constant: nothing to fit

    theta = np.zeros((n_actions, observations.shape[1]))
    for _ in range(steps):
        _, grad = bc_loss_and_grad(theta, states_hat, actions, l2)
        theta = theta - lr * grad
    if not np.all(np.isfinite(theta)):
        raise FloatingPointError("behaviour cloning diverged: theta is not finite")
    return theta, mu, sigma


def dagger(env, oracle, demos, *, rounds=8, episodes=20, bc_steps=2000, seed_base=10**6):
    """DAgger (Ross, Gordon & Bagnell 2011), with the expert as the oracle: what the linear
    policy class can reach on its own states.

    Round r fits BC (`fit_bc`) on all the pairs so far, runs that policy for `episodes`
    episodes (env seeds seed_base + r * episodes + i, the +i-th of round r), and adds every
    state it visited, labelled with the oracle's action. Round 0 is plain BC on `demos`.
    DAgger asks the expert about the learner's own states, which AILRS may not: it is a
    reference for the policy class, not a baseline of the paper.

    Args:
        env: an environment with gymnasium's API (batched if it has batch_of, as the highway).
        oracle: states (m, n) -> the expert's actions (m,) (e.g. `expert_oracle(expert)`).
        demos: the expert's demonstrations (a pair, or an object with .observations/.actions).
        rounds, episodes, bc_steps: rounds of DAgger, learner episodes a round, BC's steps.

    Returns:
        (policies, pairs): the LinearPolicy of every round, round 0 first, and the number of
        pairs each was fitted on.
    """
    n_actions, n_features = _env_sizes(env)
    states, actions = _check_demos(demos, n_actions, n_features)
    policies, pairs = [], []
    for r in range(rounds):
        pairs.append(len(actions))
        # The round sets `policy` (this round's LinearPolicy, fitted on every pair so far) and
        # adds its visited states, labelled by the oracle, to `states` and `actions` (the order
        # of the pairs does not matter).
        ### BEGIN SOLUTION dagger
        policy = LinearPolicy(*fit_bc(states, actions, n_actions, steps=bc_steps))
        seeds = [seed_base + r * episodes + i for i in range(episodes)]
        for visited in collect_batched(env, {}, [policy.theta] * episodes, policy.mu,
                                       policy.sigma, seeds):   # the learner's own states ...
            states = np.concatenate([states, visited.observations])
            actions = np.concatenate([actions, oracle(visited.observations)])  # ... labelled
        ### END SOLUTION dagger
        policies.append(policy)
    return policies, pairs


def bc_accuracy(theta, mu, sigma, observations, actions):
    """Share of the demonstrations on which the linear policy picks the expert's action.

    Ties between scores go to the lowest action index (np.argmax).
    """
    scores = normalize(observations, mu, sigma) @ np.asarray(theta, dtype=np.float64).T
    return float(np.mean(np.argmax(scores, axis=1) == np.asarray(actions)))


# ---------------------------------------------------------------------------------------------
# Evaluation: the paper's comparison
# ---------------------------------------------------------------------------------------------

RESULT_METRICS = ("speed", "lane_changes", "lane_changes_normalized", "lane_change_reward",
                  "overtakes", "collisions_per_100", "return", "agreement", "action_switches")


def evaluate(env, policy, expert, episodes, seed_base=EVAL_SEED_BASE):
    """Run `policy` on held-out episodes (env seeds seed_base + i), in batches of up to
    BATCH_EPISODES_MAX episodes: per-episode metrics (see `expert.episode_metrics`), plus

    * agreement: the share of the policy's own visited states where the expert would have
      chosen the same action;
    * action_switches: how many times the chosen action differs from the previous step's.

    `policy` is a LinearPolicy, an Expert, or any callable obs → action without state.
    """
    from expert import run_episodes
    rows = []
    for start in range(0, episodes, BATCH_EPISODES_MAX):
        seeds = [seed_base + i for i in range(start, min(start + BATCH_EPISODES_MAX, episodes))]
        for observations, actions, metrics in run_episodes(env, policy, seeds):
            expert_actions = np.array([expert(obs) for obs in observations])
            metrics["agreement"] = float(np.mean(expert_actions == actions))
            metrics["action_switches"] = float(np.count_nonzero(actions[1:] != actions[:-1]))
            rows.append(metrics)
    return {k: np.array([r[k] for r in rows], dtype=np.float64) for k in rows[0]}


def summarize_results(per_policy):
    """{policy: {metric: {"mean", "std"}}}, lane changes also normalised by the expert's mean;
    where the expert made no lane change that ratio has no denominator, and its mean and std
    are None (null in results.json, "n/a" in the table)."""
    expert_lane_changes = float(np.mean(per_policy["expert"]["lane_changes"]))
    out = {}
    for name, m in per_policy.items():
        values = {
            "speed": m["speed"],
            "lane_changes": m["lane_changes"],
            "lane_changes_normalized": (m["lane_changes"] / expert_lane_changes
                                        if expert_lane_changes > 0 else None),
            "lane_change_reward": m["lane_change_reward"],
            "overtakes": m["overtakes"],
            "collisions_per_100": 100.0 * m["collision"],
            "return": m["return"],
            "agreement": m["agreement"],
            "action_switches": m["action_switches"],
        }
        out[name] = {k: {"mean": None, "std": None} if v is None else
                     {"mean": float(np.mean(v)), "std": float(np.std(v))}
                     for k, v in values.items()}
    return out


def format_results(results):
    """The comparison as a text table and text bar charts of the paper's two figures."""
    labels = {"speed": "speed km/h", "lane_changes": "lane changes",
              "lane_changes_normalized": "lane ch. / expert", "lane_change_reward": "lane-ch. reward",
              "overtakes": "overtakes", "collisions_per_100": "collisions/100",
              "return": "env return", "agreement": "agreement",
              "action_switches": "action switches"}
    lines = [f"{'':8s}" + "".join(f"{labels[k]:>19s}" for k in RESULT_METRICS)]
    for name, r in results.items():
        lines.append(f"{name:8s}" + "".join(
            f"{'n/a':>11s}{'':8s}" if r[k]["mean"] is None else
            f"{r[k]['mean']:>11.2f} ± {r[k]['std']:<5.2f}" for k in RESULT_METRICS))
    for key, title in (("lane_changes_normalized", "Normalized number of lane changes (paper Fig. 2)"),
                       ("lane_change_reward", "Rewards of lane changes (paper Fig. 3)")):
        lines += ["", title]
        means = [r[key]["mean"] for r in results.values() if r[key]["mean"] is not None]
        top = max(map(abs, means), default=0.0) or 1.0
        for name, r in results.items():
            value = r[key]["mean"]
            bar = "" if value is None else "#" * int(round(30 * abs(value) / top))
            shown = "n/a" if value is None else f"{value:.2f}"
            lines.append(f"  {name:7s} {bar:30s} {shown:>7s}")
    return "\n".join(lines)


def _or_nan(value):
    return np.nan if value is None else value


def plot_results(results, history, folder, curve=()):
    """PNG figures (the paper's two figures and the learning curve), if matplotlib is there.

    history: `train`'s per-iteration records; curve: theta_t's learning-curve points
    (`read_curve`)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    from expert import write_atomic
    written = []
    names = list(results)
    for key, title, fname in (
            ("lane_changes_normalized", "Normalized number of lane changes", "lane_changes.png"),
            ("lane_change_reward", "Rewards of lane changes", "lane_change_reward.png")):
        fig, ax = plt.subplots(figsize=(4, 3))
        ax.bar(names, [_or_nan(results[n][key]["mean"]) for n in names],
               yerr=[_or_nan(results[n][key]["std"]) for n in names], capsize=4)
        ax.set_title(title)
        fig.tight_layout()
        write_atomic(os.path.join(folder, fname), lambda f: fig.savefig(f, format="png",
                                                                         dpi=100))
        plt.close(fig)
        written.append(fname)
    if history:
        fig, axes = plt.subplots(1, 4, figsize=(14, 3))
        it = [r["iteration"] for r in history]
        axes[0].plot(it, [r["reward_mean"] for r in history])
        axes[0].set_title("mean discriminator return")
        axes[1].plot(it, [r["d_expert"] for r in history], label="expert")
        axes[1].plot(it, [r["d_policy"] for r in history], label="policy")
        axes[1].set_title("mean D")
        axes[1].legend()
        axes[2].plot(it, [r["info_mean"].get("speed", np.nan) for r in history],
                     label="perturbed rollouts")
        axes[2].plot([p["iteration"] for p in curve], [p["eval_speed"] for p in curve],
                     "o-", label="θ_t, held out")
        axes[2].set_title("speed km/h")
        axes[2].legend()
        axes[3].plot([p["iteration"] for p in curve], [p["eval_agreement"] for p in curve], "o-")
        axes[3].set_title("θ_t's agreement with the expert")
        for ax in axes:
            ax.set_xlabel("iteration")
        fig.tight_layout()
        write_atomic(os.path.join(folder, "learning_curve.png"),
                     lambda f: fig.savefig(f, format="png", dpi=100))
        plt.close(fig)
        written.append("learning_curve.png")
    return written


# ---------------------------------------------------------------------------------------------
# Run folder: config.json, demos.npz, state.npz (checkpoint), progress.csv, policy.npz,
# results.json; every file written atomically
# ---------------------------------------------------------------------------------------------

# Most bytes of arrays a policy.npz may declare (checked before reading it).
MAX_POLICY_BYTES = 2**26

# Everything a run folder may hold: `--out` takes a folder that is new, empty, or holds these
# alone (with a config.json of ours), and never a folder with anything else in it. While a
# process writes a run folder it holds its LOCK_FILE (see `expert.file_lock`).
LOCK_FILE = "run.lock"
RUN_FILES = ("config.json", "demos.npz", "progress.csv", "state.npz", "policy.npz",
             "results.json", "lane_changes.png", "lane_change_reward.png",
             "learning_curve.png", LOCK_FILE)


# Most bytes a config.json may hold (a run's settings take under 1 kB).
MAX_CONFIG_BYTES = 2**16

# What --resume may change of a run: how long it trains and on how many cores. Every other
# setting, and the demonstrations, make the run: `run_identity`.
RESUME_MAY_CHANGE = ("iters", "workers")


def run_identity(config, digest):
    """What ties a file of a run folder to its run: every setting but RESUME_MAY_CHANGE (as
    the command line reads them) with their SHA-256, and the demonstrations' digest
    (`demos_digest`). state.npz, policy.npz and results.json carry it, with their iteration."""
    checked = check_settings(config)
    settings = {field.name: getattr(checked, field.name) for field in dataclasses.fields(Config)
                if field.name not in RESUME_MAY_CHANGE}
    text = json.dumps(settings, sort_keys=True, allow_nan=False)
    return {"settings": settings, "settings_sha256": hashlib.sha256(text.encode()).hexdigest(),
            "demos_sha256": digest}


def _check_identity(folder, name, run, expected):
    """ValueError unless the identity `run` that the file `name` carries is `expected`'s."""
    if not isinstance(run, dict) or not isinstance(run.get("settings"), dict):
        raise ValueError(f"{folder}: {name} carries no run identity (it was not written by "
                         "this version of ailrs.py's run), so it cannot be told from another "
                         "run's file; start a new run with another --out")
    differing = _differing_keys(expected["settings"], run["settings"])
    if differing:
        raise ValueError(f"{folder}: {name} is another run's: its settings {differing} differ "
                         "from config.json's")
    if expected["demos_sha256"] is not None and run.get("demos_sha256") != \
            expected["demos_sha256"]:
        raise ValueError(f"{folder}: {name} is another run's: it was trained on other "
                         "demonstrations than demos.npz")


def check_run_files(folder):
    """Every file of a run folder (RUN_FILES but the lock, which `expert.file_lock` checks)
    absent or a regular file, read with lstat (no symbolic link is followed); else an OSError
    naming the first that is not. Run before anything in the folder is read or written."""
    from expert import check_regular
    for name in RUN_FILES:
        if name != LOCK_FILE:
            check_regular(os.path.join(folder, name))


def _advice(folder, *flags, mode="--resume"):
    """The command line that continues (or, `mode` "--eval", evaluates) the run in `folder`,
    from where this one was started: this script as it is reached from here, the folder quoted
    for the shell (a name that starts with "-" as ./-name, not as a flag)."""
    from expert import shell_word
    folder = os.fspath(folder)
    if folder.startswith("-"):
        folder = os.path.join(".", folder)
    script = os.path.abspath(__file__)
    if os.path.dirname(script) == os.getcwd():
        script = os.path.basename(script)
    return " ".join(["python", shell_word(script), mode, shell_word(folder),
                     *map(str, flags)])


def _write_text(path, text):
    from expert import write_atomic
    write_atomic(path, lambda f: f.write(text.encode("utf-8")))


def save_policy(path, policy, config, iteration, run=None):
    """policy.npz: theta, mu, sigma, the iteration theta is from, the run's config (JSON) and,
    in a run folder, what ties it to its run (`run_identity`)."""
    arrays = dict(theta=policy.theta, mu=policy.mu, sigma=policy.sigma,
                  config=_json_array(dataclasses.asdict(config)),
                  iteration=np.array(iteration, dtype=np.int64))
    if run is not None:
        arrays["run"] = _json_array(run)
    from expert import write_atomic
    write_atomic(path, lambda f: np.savez(f, **arrays))


def load_policy(path):
    """(LinearPolicy, config dict, iteration, run identity or None) from policy.npz, a regular
    file (`expert.open_regular`); ValueError naming what is wrong."""
    from expert import check_regular, open_regular
    if check_regular(path) is None:
        raise ValueError(f"{path}: no such policy file")
    with open_regular(path) as file:
        try:
            from expert import npz_headers
            headers = npz_headers(file, MAX_POLICY_BYTES)
            missing = [k for k in ("theta", "mu", "sigma", "config", "iteration")
                       if k not in headers]
            if missing:
                raise ValueError(f"missing key(s) {missing}")
            file.seek(0)
            with np.load(file, allow_pickle=False) as f:
                theta, mu, sigma, iteration = f["theta"], f["mu"], f["sigma"], f["iteration"]
                config = _json_text(f["config"], "config")
                run = _json_text(f["run"], "run") if "run" in headers else None
            if iteration.shape != () or iteration.dtype.kind not in "iu" or iteration < 0:
                raise ValueError("iteration must be a whole number >= 0")
            return LinearPolicy(theta, mu, sigma), config, int(iteration), run
        except (zipfile.BadZipFile, OSError, EOFError, KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path}: not a valid policy file: {error}") from None


def read_config(folder):
    """The Config in folder/config.json, held to exactly the command line's rules: every
    setting there, none unknown, each of its type and in its range; ValueError naming any that
    is not. A regular file of at most MAX_CONFIG_BYTES (`expert.read_regular`)."""
    from expert import check_regular, parse_json, read_regular
    path = os.path.join(folder, "config.json")
    if check_regular(path) is None:
        raise ValueError(f"{folder}: no config.json; is this a run folder?")
    text = read_regular(path, MAX_CONFIG_BYTES, "a run's settings")
    try:
        text = text.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: not valid JSON: {error}") from None
    fields = parse_json(text, path)
    if not isinstance(fields, dict):
        raise ValueError(f"{path}: must hold one JSON object of settings")
    names = [field.name for field in dataclasses.fields(Config)]
    missing = [name for name in names if name not in fields]
    unknown = sorted(set(fields) - set(names))
    if missing:
        raise ValueError(f"{path}: missing setting(s) {missing}; a run folder keeps every "
                         "setting, so nothing is guessed")
    if unknown:
        raise ValueError(f"{path}: unknown setting(s) {unknown}")
    # A run made on a machine with more cores: workers changes no result, so it is clamped.
    workers = fields["workers"]
    if number_in(int, 0).accepts(workers) and not allowed("workers").accepts(workers):
        fields["workers"] = os.cpu_count() or 1
    config = Config(**fields)
    check_config(config, source=path)
    return config


# One row an iteration. speed, lane_changes and collision are means over that iteration's 2N
# perturbed training rollouts; the eval_ columns are theta_t's own (no noise) on the learning
# curve's held-out episodes, every Config.eval_every iterations (empty in between).
PROGRESS_COLUMNS = ("iteration", "d_expert", "d_policy", "reward_mean", "reward_max",
                    "disc_loss", "sigma_r", "episode_length_mean", "env_return_mean", "speed",
                    "lane_changes", "collision", "theta_norm", "seconds", "eval_agreement",
                    "eval_speed", "eval_lane_changes", "eval_collisions")
CURVE_COLUMNS = PROGRESS_COLUMNS[-4:]


def _progress_row(record):
    info = record["info_mean"]
    values = [record.get(k, info.get(k, "")) for k in PROGRESS_COLUMNS]
    return ",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in values)


def _progress_text(history):
    """progress.csv's whole text for a history (on a resume it is rewritten from the
    checkpoint's, so a damaged or half-written file never carries over)."""
    return "".join([",".join(PROGRESS_COLUMNS) + "\n"]
                   + [_progress_row(record) + "\n" for record in history])


def _progress_line(record, iters, elapsed, first):
    """One printed line per iteration; ``first`` is the iteration this session started at."""
    info = record["info_mean"]
    done = record["iteration"] + 1
    eta = elapsed / (done - first) * (iters - done)
    line = (f"iter {done:4d}/{iters}  D(expert) {record['d_expert']:.2f}  "
            f"D(policy) {record['d_policy']:.2f}  reward {record['reward_mean']:7.2f}  "
            f"speed {info.get('speed', float('nan')):5.1f} km/h  "
            f"lane changes {info.get('lane_changes', float('nan')):4.1f}  "
            f"collisions {100 * info.get('collision', float('nan')):3.0f}%  "
            f"{elapsed:6.1f} s  ETA {eta:5.0f} s")
    if "eval_agreement" in record:
        line += (f"  | θ_t: agreement {record['eval_agreement']:.2f}  speed "
                 f"{record['eval_speed']:.1f}  lane changes {record['eval_lane_changes']:.1f}")
    return line


def learning_curve_point(env, policy, expert, config):
    """theta_t's agreement, speed, lane changes and collisions per 100 on the learning curve's
    held-out episodes. Measurement only: nothing in training reads it."""
    m = evaluate(env, policy, expert, config.curve_episodes, CURVE_SEED_BASE)
    return {"eval_agreement": float(np.mean(m["agreement"])),
            "eval_speed": float(np.mean(m["speed"])),
            "eval_lane_changes": float(np.mean(m["lane_changes"])),
            "eval_collisions": 100.0 * float(np.mean(m["collision"]))}


def read_curve(history):
    """The learning curve's points [{iteration, eval_agreement, ...}] in a history."""
    return [{"iteration": record["iteration"] + 1, **{k: record[k] for k in CURVE_COLUMNS}}
            for record in history if "eval_agreement" in record]


def oracle_for(config, expert):
    """`train`'s oracle for a Config: the expert's (--reward oracle), or None (AILRS)."""
    return expert_oracle(expert) if config.reward == "oracle" else None


def expert_oracle(expert):
    """The --reward oracle diagnostic: states (m, n) float64 → the expert's actions (m,)."""
    return lambda states: np.array([expert(s) for s in np.asarray(states, dtype=np.float32)],
                                   dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# The experiment: everything is checked first (`plan_new_run`, `plan_resume`), then written
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass
class Run:
    """A run `experiment` is about to start or continue, with every check already passed."""
    config: Config
    folder: str
    demos: object        # expert.Demonstrations, or None: record them
    state: object        # the TrainState to resume from, or None: a new run


def _load_demos(path, config, *, follow_symlinks=True):
    """Demonstrations from `path` for the experiment's highway (ValueError naming a mismatch);
    a run folder's demos.npz is read without following a symbolic link."""
    from expert import load
    return load(path, env=make_highway(config), follow_symlinks=follow_symlinks)


def _check_folder(folder, *, writable):
    """A run folder that exists and is a folder (and is writable), else an OSError naming it."""
    if not os.path.exists(folder):
        raise ValueError(f"{folder}: no such run folder")
    if not os.path.isdir(folder):
        raise ValueError(f"{folder}: is a file, not a run folder")   # a bad argument
    if writable and not os.access(folder, os.W_OK):
        raise PermissionError(errno.EACCES, "the run folder is read-only", folder)


def plan_new_run(given, out, demos_path):
    """A new run from the command line's settings; nothing is written yet."""
    config = Config(**given)
    check_config(config)
    folder = out or os.path.join("runs", time.strftime("%Y%m%d-%H%M%S") + f"-seed{config.seed}")
    check_new_run_folder(folder)
    demos = None
    if demos_path is not None:
        if not os.path.lexists(demos_path):
            raise ValueError(f"--demos {demos_path!r}: no such file")
        demos = _load_demos(demos_path, config)
        # --demo-episodes is for recording: config.json says how many episodes the run's
        # demonstrations hold
        config = check_config(dataclasses.replace(config, demo_episodes=len(demos.lengths)))
    return Run(config, folder, demos, None)


def _temporary(name):
    """Whether `name` is a temporary file `expert.write_atomic` makes for one of RUN_FILES."""
    return name.startswith(".") and ".tmp-" in name and \
        name[1:name.index(".tmp-")] in RUN_FILES


def check_new_run_folder(folder):
    """A folder a new run may take: absent, or holding none of a run's files (RUN_FILES) and
    nothing else, but for a stale lock and the temporary files of a writer that died. A run
    with its checkpoint: ValueError advising --resume if that would run; any other file, a
    run's (results, say, without their checkpoint) or not: ValueError, as a foreign folder."""
    if not os.path.lexists(folder):
        return
    if not os.path.isdir(folder):
        raise ValueError(f"{folder}: is a file, not a run folder")   # a bad argument
    names = sorted(name for name in os.listdir(folder) if name != LOCK_FILE
                   and not _temporary(name))
    if not names:
        return
    if "state.npz" in names and set(names) <= set(RUN_FILES):
        try:
            plan_resume(folder, {}, None)
        except (OSError, ValueError):
            pass
        else:
            raise ValueError(f"{folder} already holds a run; continue it with: "
                             f"{_advice(folder)}, or give another --out")
    shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    raise ValueError(f"--out {folder} holds files that are not a run's to start over ({shown});"
                     " a run takes a new or empty folder, so nothing of yours is overwritten")


def plan_resume(folder, given, demos_path):
    """A run to continue, checked whole before anything in its folder changes: the kinds of
    its files, its config, its checkpoint, the demonstrations it trained on and what ties each
    to the run. The checks whose refusal advises a command come last, so that the command
    advised runs. It runs inside `run_folder_lock`, which has checked that the folder exists
    and can be written."""
    from expert import check_regular
    check_run_files(folder)
    config = read_config(folder)
    # The run's hyperparameters are kept; only how long and on how many cores may change.
    changed = sorted(set(given) - set(RESUME_MAY_CHANGE))
    if changed:
        raise ValueError(f"--resume keeps the run's settings; cannot change {changed}")
    config = dataclasses.replace(config, **given)
    check_config(config)
    state_path = os.path.join(folder, "state.npz")
    if check_regular(state_path) is None:
        raise ValueError(f"{folder}: no state.npz (the run's checkpoint), so nothing to resume;"
                         " a new run takes another --out")
    demos_file = os.path.join(folder, "demos.npz")
    if check_regular(demos_file) is None:
        raise ValueError(f"{folder}: demos.npz, the demonstrations the run trained on, is "
                         "missing; it cannot be resumed faithfully without them")
    state = load_state(state_path)
    demos = _load_demos(demos_file, config, follow_symlinks=False)
    digest = demos_digest(demos)
    expected = dict(kept_settings(config), demos_sha256=digest)
    differing = _differing_keys(expected, state.config)
    if differing:
        raise ValueError(f"{folder}: state.npz comes from other settings than config.json "
                         f"({differing} differ)")
    identity = run_identity(config, digest)
    _check_identity(folder, "state.npz", state.run, identity)
    _check_policy_file(folder, identity, state.iteration)
    _check_results_file(folder, identity)
    env = make_highway(config)
    needed = (env.action_space.n, env.observation_space.shape[0])
    if state.theta.shape != needed:
        raise ValueError(f"{folder}: state.npz holds a theta of shape {state.theta.shape}; this "
                         f"run's highway needs {needed}")
    problems, flags = [], []
    if demos_path is not None:
        other = _load_demos(demos_path, config) if os.path.isfile(demos_path) else None
        if other is None or demos_digest(other) != digest:
            problems.append(f"--demos {demos_path!r} are not the demonstrations {folder} "
                            "trained on (its demos.npz)")
    if state.iteration > config.iters:
        problems.append(f"{folder} is at iteration {state.iteration}, past --iters "
                        f"{config.iters}")
        flags += ["--iters", state.iteration]
    if problems:
        if "workers" in given:
            flags += ["--workers", given["workers"]]
        raise ValueError(f"{'; '.join(problems)}; continue with: {_advice(folder, *flags)}")
    return Run(config, folder, demos, state)


def initial_state(config, demos):
    """The checkpoint of iteration 0 (`initialize`'s theta_0, mu_0, Sigma_0, phi_0 and the
    seeded generator), which a new run writes before it trains: resumed, it trains exactly as
    the run itself would."""
    env = make_highway(config)
    hp = check_settings(config)
    theta, stat, disc, rng = initialize(env.action_space.n, env.observation_space.shape[0], hp)
    digest = demos_digest(demos)
    return TrainState(0, theta, stat, disc, rng.bit_generator.state, [],
                      dict(kept_settings(hp), demos_sha256=digest),
                      run_identity(config, digest))


def _start_run(config, folder, demos, state, *, new):
    """The files a run starts from, written together (a Ctrl-C or SIGTERM waits for them).
    A `new` run writes demos.npz, config.json, progress.csv and `state`, its checkpoint of
    iteration 0, all or none; a resumed one config.json (its iters and workers may change) and
    progress.csv from the checkpoint's history."""
    from expert import save
    files = [("config.json", lambda path: _write_text(
                 path, json.dumps(dataclasses.asdict(config), indent=2) + "\n")),
             ("progress.csv", lambda path: _write_text(path, _progress_text(state.history)))]
    if new:
        files = [("demos.npz", lambda path: save(path, demos)), *files,
                 ("state.npz", lambda path: save_state(path, state))]
    written = []
    with _stop_signals_deferred():
        try:
            for name, write in files:
                write(os.path.join(folder, name))
                written.append(os.path.join(folder, name))
        except BaseException:
            for path in written if new else ():   # a new run that cannot start leaves no file
                os.unlink(path)
            raise


def run_training(config, folder, demos, state=None):
    """Train AILRS with a checkpoint and a progress line per iteration; returns (policy,
    history, iteration reached, the exit code: 0 finished, 130 Ctrl-C, 128 + the signal's
    number for SIGTERM or SIGHUP)."""
    from expert import Expert, append_regular
    workers = config.workers or os.cpu_count() or 1
    progress_path = os.path.join(folder, "progress.csv")
    identity = run_identity(config, demos_digest(demos))
    # A new run starts from its checkpoint of iteration 0, written before it trains.
    last = {"state": initial_state(config, demos) if state is None else state}
    first = last["state"].iteration
    started = time.perf_counter()
    env = make_highway(config)
    expert = Expert.for_env(env)

    def checkpoint(snapshot, record):
        t = snapshot.iteration
        if config.eval_every and (t % config.eval_every == 0 or t == config.iters):
            # Measurement only, added to the record (and so to the checkpoint's history).
            record.update(learning_curve_point(env, snapshot.policy(), expert, config))
        snapshot = dataclasses.replace(snapshot, run=identity)
        # A Ctrl-C or SIGTERM waits for the checkpoint, the progress row and `last` to agree.
        with _stop_signals_deferred():
            save_state(os.path.join(folder, "state.npz"), snapshot)
            append_regular(progress_path, (_progress_row(record) + "\n").encode("utf-8"))
            last["state"] = snapshot
        print(_progress_line(record, config.iters, time.perf_counter() - started, first),
              flush=True)

    ending, code = "finished", 0
    try:
        _start_run(config, folder, demos, last["state"], new=state is None)
        policy, history = train(highway_maker(config), demos, iters=config.iters,
                                workers=workers, callback=checkpoint, state=state,
                                oracle=oracle_for(config, expert),
                                **train_settings(config))
    except KeyboardInterrupt as interrupt:
        ending, code = _stopped(interrupt)
        snapshot = last["state"]
        policy, history = snapshot.policy(), snapshot.history
        print(f"\n{ending} after {len(history)} of {config.iters} iterations; the checkpoint "
              f"is {os.path.join(folder, 'state.npz')}; continue with: {_advice(folder)}",
              flush=True)
    except (WorkerDied, MemoryError) as error:
        done = 0 if last["state"] is None else last["state"].iteration
        what = (f"{error} (out of memory, or a kill?)" if isinstance(error, WorkerDied) else
                f"out of memory ({error})" if str(error) else "out of memory")
        raise RuntimeError(
            f"training stopped in iteration {done + 1}: {what}; "
            f"the checkpoint of iteration {done} stays in {folder}; continue with: "
            f"{_advice(folder)}") from None
    except FloatingPointError as error:
        done = last["state"].iteration
        raise RuntimeError(
            f"training stopped at iteration {done + 1}: {error}; the checkpoint of iteration "
            f"{done} stays in {folder}; a smaller --step-size (now {config.step_size:g}), "
            f"--noise ({config.noise:g}) or --disc-lr ({config.disc_lr:g}) should train") from None
    save_policy(os.path.join(folder, "policy.npz"), policy, config, len(history), identity)
    return policy, history, len(history), code


def _stopped(interrupt):
    """("interrupted", 130) for a Ctrl-C, ("terminated", 128 + its number) for SIGTERM or
    SIGHUP (`highway.Terminated`)."""
    from highway import Terminated
    if isinstance(interrupt, Terminated):
        return "terminated", 128 + interrupt.signum
    return "interrupted", 130


def run_evaluation(config, folder, policy, demos, history, iteration):
    """Fit BC, evaluate Expert, AILRS and BC, print and save the comparison (results.json
    says which iteration AILRS's theta is from, and whether training had finished)."""
    from expert import Expert
    env = make_highway(config)
    expert = Expert.for_env(env)
    bc_policy = LinearPolicy(*fit_bc(demos.observations, demos.actions, env.action_space.n,
                                     steps=config.bc_steps))
    started = time.perf_counter()
    per_policy = {
        "expert": evaluate(env, expert, expert, config.eval_episodes),
        "ailrs": evaluate(env, policy, expert, config.eval_episodes),
        "bc": evaluate(env, bc_policy, expert, config.eval_episodes),
    }
    results = {"iteration": iteration, "iters": config.iters,
               "finished": iteration >= config.iters, "eval_episodes": config.eval_episodes,
               "policies": summarize_results(per_policy),
               "run": run_identity(config, demos_digest(demos))}
    print(f"\nevaluation: {config.eval_episodes} held-out episodes per policy "
          f"({time.perf_counter() - started:.1f} s), mean ± std over episodes; AILRS's θ "
          f"after {iteration} of {config.iters} iterations"
          + ("" if results["finished"] else " (training did not finish)") + "\n")
    print(format_results(results["policies"]))
    _write_text(os.path.join(folder, "results.json"), json.dumps(results, indent=2) + "\n")
    figures = plot_results(results["policies"], history, folder, read_curve(history))
    print(f"\nwrote {os.path.join(folder, 'results.json')}"
          + (f" and {', '.join(figures)}" if figures else ""))
    return results


def experiment(run):
    """The whole of `python ailrs.py` for a checked Run: demonstrations, AILRS, BC, evaluation.
    Returns the exit code: 0, or 130 / 143 / 129 when Ctrl-C / SIGTERM / SIGHUP stopped
    training. Nothing is written before the demonstrations are recorded (`_start_run`)."""
    config, folder = run.config, run.folder
    print(f"run folder {folder}")
    demos = run.demos
    if demos is None:
        started = time.perf_counter()
        demos = record_demonstrations(config)
        print(f"demonstrations: recorded {len(demos)} expert episodes, {len(demos.actions)} "
              f"pairs, in {time.perf_counter() - started:.1f} s")
    else:
        print(f"demonstrations: {len(demos)} episodes, {len(demos.actions)} pairs")
    if run.state is not None:
        print(f"resuming at iteration {run.state.iteration} of {config.iters}")
    policy, history, iteration, code = run_training(config, folder, demos, run.state)
    try:
        run_evaluation(config, folder, policy, demos, history, iteration)
    except KeyboardInterrupt as interrupt:   # the checkpoint and policy.npz are whole
        ending, code = _stopped(interrupt)
        print(f"\n{ending} during the evaluation of the policy of iteration {iteration}; "
              f"evaluate it with: {_advice(folder, mode='--eval')}", flush=True)
    return code


def make_run_folder(folder):
    """Create a new run's folder (and its parents), or an OSError naming it."""
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as error:
        raise OSError(error.errno, f"cannot create the run folder ({error.strerror})",
                      folder) from None


@contextlib.contextmanager
def run_folder_lock(folder):
    """Hold a run folder's lock (LOCK_FILE, see `file_lock`) for the block: one writer at a
    time. The folder must exist and be writable (else ValueError or an OSError naming it)."""
    _check_folder(folder, writable=True)
    from expert import file_lock
    with file_lock(os.path.join(folder, LOCK_FILE), f"the run folder {folder}"):
        yield


def evaluate_run(folder):
    """--eval: the comparison again for a saved run (its policy.npz and demos.npz), inside
    `run_folder_lock`, which has checked that the folder exists and can be written. Every file
    read is checked to be the run's (`run_identity`) and policy.npz to be the checkpoint's
    iteration before anything is written."""
    from expert import check_regular
    check_run_files(folder)
    config = read_config(folder)
    policy, _, iteration, policy_run = _policy_for(folder, config)
    demos_file, state_path = (os.path.join(folder, name) for name in ("demos.npz", "state.npz"))
    if check_regular(demos_file) is None:
        raise ValueError(f"{folder}: demos.npz, the demonstrations the run trained on, is "
                         "missing; BC is fitted on them")
    demos = _load_demos(demos_file, config, follow_symlinks=False)
    digest = demos_digest(demos)
    if check_regular(state_path) is None:
        raise ValueError(f"{folder}: no state.npz (the run's checkpoint), so its policy.npz "
                         "cannot be told from another run's")
    state = load_state(state_path)
    if state.config.get("demos_sha256") != digest:
        raise ValueError(f"{folder}: demos.npz are not the demonstrations the run trained "
                         "on (state.npz pins them by digest); BC would be fitted on others")
    identity = run_identity(config, digest)
    _check_identity(folder, "state.npz", state.run, identity)
    _check_identity(folder, "policy.npz", policy_run, identity)
    _check_results_file(folder, identity)
    if state.iteration > config.iters:
        raise ValueError(f"{folder}: state.npz is at iteration {state.iteration}, past "
                         f"config.json's iters {config.iters}")
    if iteration != state.iteration:
        raise ValueError(f"{folder}: policy.npz holds the θ of iteration {iteration}, not of "
                         f"the checkpoint's {state.iteration}; continue with: {_advice(folder)}")
    run_evaluation(config, folder, policy, demos, state.history, iteration)
    return 0


def _policy_for(folder, config):
    """policy.npz of a run, checked to fit the run's highway, to carry its settings and to be
    of an iteration within its iters: (policy, its config, iteration, its run identity)."""
    policy, policy_config, iteration, run = load_policy(os.path.join(folder, "policy.npz"))
    env = make_highway(config)
    needed = (env.action_space.n, env.observation_space.shape[0])
    if policy.theta.shape != needed:
        raise ValueError(f"{folder}: policy.npz holds a theta of shape {policy.theta.shape}; "
                         f"this run's highway needs {needed} ({needed[0]} actions, "
                         f"n_rays + 6 = {needed[1]} inputs)")
    _check_identity(folder, "policy.npz", run, run_identity(config, None))
    if iteration > config.iters:
        raise ValueError(f"{folder}: policy.npz holds the θ of iteration {iteration}, past "
                         f"config.json's iters {config.iters}: it is another run's")
    return policy, policy_config, iteration, run


def _check_policy_file(folder, identity, iteration):
    """policy.npz, where there is one, checked to be this run's (`identity`) and of no later
    iteration than the checkpoint's, before --resume replaces it (another run's file, or one
    that is not a policy, is refused, not overwritten)."""
    from expert import check_regular
    if check_regular(os.path.join(folder, "policy.npz")) is not None:
        _, _, at, run = load_policy(os.path.join(folder, "policy.npz"))
        _check_identity(folder, "policy.npz", run, identity)
        if at > iteration:
            raise ValueError(f"{folder}: policy.npz holds the θ of iteration {at}, past the "
                             f"checkpoint's {iteration}: it is another run's")


# Most bytes a results.json may hold (a run's takes about 2 kB).
MAX_RESULTS_BYTES = 2**20


def _check_results_file(folder, identity):
    """results.json, where there is one, checked to be this run's before --resume or --eval
    replaces it."""
    from expert import check_regular, parse_json, read_regular
    path = os.path.join(folder, "results.json")
    if check_regular(path) is not None:
        results = parse_json(read_regular(path, MAX_RESULTS_BYTES, "results.json"), path)
        run = results.get("run") if isinstance(results, dict) else None
        _check_identity(folder, "results.json", run, identity)


def watch(folder, fps):
    """--watch: the saved policy of a run drives one held-out episode in the terminal."""
    from highway import play
    _check_folder(folder, writable=False)
    check_run_files(folder)
    config = read_config(folder)
    policy, _, _, _ = _policy_for(folder, config)
    play(make_highway(config, render_mode="ansi"), policy.act, seed=EVAL_SEED_BASE, fps=fps,
         label="ailrs")
    return 0


# ---------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------

def _path(text):
    """An argparse type for a path: any text but an empty one (an unset $RUN, say), which would
    otherwise mean "no path" and start a default training."""
    import argparse
    if not text:
        raise argparse.ArgumentTypeError("an empty path; give a file or folder name")
    return text


def _parser():
    from highway import OneLineParser, frames_per_second
    parser = OneLineParser(prog="ailrs.py", description="AILRS (Shin & Kim 2019) on the highway: "
                           "demonstrations, training, BC baseline, the paper's comparison.")
    for field in dataclasses.fields(Config):
        rule, words = field.metadata["allowed"], isinstance(field.metadata["allowed"], tuple)
        parser.add_argument("--" + field.name.replace("_", "-"), type=str if words else rule,
                            choices=rule if words else None, default=None,
                            metavar=field.name.upper(),
                            help=f"{field.metadata['doc']} (default {field.default}"
                            + ("" if words else f"; {rule.allowed}") + ")")
    parser.add_argument("--demos", metavar="PATH", type=_path,
                        help="reuse these demonstrations (.npz)")
    parser.add_argument("--out", metavar="DIR", type=_path,
                        help="run folder, new or empty (default runs/<time>-seed<seed>)")
    parser.add_argument("--resume", metavar="DIR", type=_path, help="continue the run in DIR")
    parser.add_argument("--eval", metavar="DIR", type=_path,
                        help="re-evaluate the saved policy in DIR")
    parser.add_argument("--watch", metavar="DIR", type=_path,
                        help="watch the saved policy in DIR drive")
    parser.add_argument("--fps", type=frames_per_second, default=None,
                        help="frames a second for --watch (default 8; 0: no pause; else 0.1 to "
                        "1000)")
    return parser


def _main(argv):
    parser = _parser()
    args = parser.parse_args(argv)
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Config)
             if getattr(args, f.name) is not None}
    modes = [m for m in ("resume", "eval", "watch") if getattr(args, m) is not None]
    try:
        if len(modes) > 1:
            raise ValueError(f"use one of --resume, --eval, --watch, not {len(modes)}")
        mode = modes[0] if modes else None
        if mode in ("eval", "watch") and (given or args.out is not None
                                          or args.demos is not None):
            raise ValueError(f"--{mode} uses the run's own settings; give no others")
        if mode == "resume" and args.out is not None:
            raise ValueError("--resume continues the run in its own folder; give no --out")
        if args.fps is not None and mode != "watch":
            raise ValueError("--fps is for --watch alone")
        if args.watch is not None:
            return watch(args.watch, 8.0 if args.fps is None else args.fps)
        if args.eval is not None:
            with run_folder_lock(args.eval):      # results.json and the figures are rewritten
                return evaluate_run(args.eval)
        if args.resume is not None:
            with run_folder_lock(args.resume):
                return experiment(plan_resume(args.resume, given, args.demos))
        run = plan_new_run(given, args.out, args.demos)
        make_run_folder(run.folder)
        with run_folder_lock(run.folder):
            check_new_run_folder(run.folder)      # again, now that no one else may write it
            return experiment(run)
    except ValueError as error:
        parser.exit(2, f"ailrs.py: error: {error}\n")
    except RuntimeError as error:   # training could not go on (see run_training)
        parser.exit(1, f"ailrs.py: error: {error}\n")
    except MemoryError as error:    # outside training: recording, fitting BC, evaluating
        parser.exit(1, f"ailrs.py: error: out of memory{f' ({error})' if str(error) else ''}\n")


def main(argv=None):
    """`python ailrs.py`; exit codes: 0 done, 1 the file system or training failed, 2 a bad
    argument or file, 130 Ctrl-C, 143 SIGTERM (each with one line on stderr)."""
    from highway import run_command_line
    return run_command_line("ailrs.py", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
