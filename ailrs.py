"""AILRS: adversarial imitation learning via random search (Shin & Kim 2019), in plain numpy.

AILRS learns a linear policy from an expert's demonstrations without ever seeing the env's
reward. It is GAIL with the policy optimiser swapped for augmented random search (ARS, Mania,
Guy & Recht 2018): a discriminator D(s, a) learns to tell the expert's state-action pairs from
the policy's (a least-squares GAN loss), -log(1 - D) is the policy's reward, and theta moves
along the random directions whose perturbed rollouts earned the most.

The file has two parts. First **Algorithm 1**, in numpy alone, for any env with gymnasium's
reset/step API and discrete actions: the settings (`Config`), the loop (`algorithm_1`, each
line of the paper's Algorithm 1 quoted above the code that does it), then its pieces in the
order the loop uses them. Read it next to the paper; it assumes valid input, checked once where
it enters (`train`, the command line, the checkpoint's loader). Below a banner, the
**plumbing**: `train`, the worker processes, the checkpoint, the experiment on the highway and
the command line, `python ailrs.py`; it imports `highway` and `expert` inside the functions
that need them (imports go one way: ailrs -> expert -> highway -> lidar).

Every departure from the paper is marked where it happens, by a comment that opens with the
words "Departure from the paper", and listed in the README. Every random draw comes from one
np.random.Generator made from one seed, so the same seed gives the same result, with any number
of worker processes.
"""

import dataclasses
import os

import numpy as np

# =============================================================================================
# Algorithm 1: the loop first, then its pieces in the order it uses them
# =============================================================================================

def setting(default, doc, allowed, *, train=False):
    """One Config field: its default, its one-line doc (its --help), what it may be and whether
    `train` takes it (train=True). `allowed` is plain data: a range (kind, low, high), with
    "above" after it if low itself is excluded (`highway.number_in` reads it: see `rule`), or
    a tuple of words."""
    return dataclasses.field(default=default,
                             metadata={"doc": doc, "allowed": allowed, "train": train})


@dataclasses.dataclass
class Config:
    """Every setting of a run, each in one place: its default (the experiment's), what it may be
    and its doc. `train`'s keywords are the train=True fields; the command line's flags, --help,
    a run's checkpoint and `check_settings` all come from these fields. The bounds keep
    every run finite (a step size of 1e308 would overflow theta) and its memory and time sane."""

    iters: int = setting(200, "Max Iteration: the number of AILRS iterations.", (int, 1, 10**6))
    # Algorithm 1's inputs are the train=True fields: N, K, alpha, nu, the choices the paper
    # leaves open and the seed; the others are the experiment's.
    n_directions: int = setting(32, "N: random directions sampled per iteration (2N rollouts).",
                                (int, 1, 1024), train=True)
    top_k: int = setting(32, "K: number of best directions used in the update of theta (K = N: "
                         "all of them).", (int, 1, 1024), train=True)
    step_size: float = setting(0.025, "α: the ARS step size.",
                               (float, 0.0, 100.0, "above"), train=True)
    noise: float = setting(0.05, "ν: scale of the exploration noise, θ ± νδ.",
                           (float, 0.0, 100.0, "above"), train=True)
    disc_steps: int = setting(10, "Gradient steps on the discriminator D_φ per iteration.",
                              (int, 0, 10**4), train=True)
    # The curvature of D's loss grows with the largest eigenvalue of the normalised states'
    # second moment: with many strongly correlated features a smaller step may be needed.
    disc_lr: float = setting(0.5, "Step size of the discriminator's gradient descent.",
                             (float, 0.0, 100.0, "above"), train=True)
    disc_l2: float = setting(0.0, "L2 weight on the discriminator's weights.",
                             (float, 0.0, 100.0), train=True)
    disc_loss: str = setting("ls", "The discriminator's loss: ls (the paper's least squares) or "
                             "ce (GAIL's cross-entropy).", ("ls", "ce"), train=True)
    rollout_reward: str = setting("sum", "A rollout's reward from its steps' -log(1 - D): sum "
                                  "(departure 2) or mean (the paper's).", ("sum", "mean"),
                                  train=True)
    reward: str = setting("discriminator", "discriminator (AILRS), or oracle: a diagnostic "
                          "rewarding the expert's actions, not imitation.",
                          ("discriminator", "oracle"))
    seed: int = setting(0, "The one seed of training (directions and training episodes).",
                        (int, 0, 2**32 - 1), train=True)
    workers: int = setting(0, "Processes for the 2N rollouts; 0 means all cores. Results do not "
                           "depend on it.", (int, 0, 256))
    demo_episodes: int = setting(20, "Expert episodes recorded as demonstrations (env seeds "
                                 "2**31 + i).", (int, 1, 10**4))
    eval_episodes: int = setting(250, "Held-out evaluation episodes per policy, the same for "
                                 "every policy (env seeds 2**31 + 10**6 + i).", (int, 1, 10**4))
    eval_every: int = setting(20, "Evaluate θ_t (no noise) every this many iterations for the "
                              "learning curve; 0: never.", (int, 0, 10**6))
    curve_episodes: int = setting(50, "Held-out episodes of each learning-curve point (env seeds "
                                  "2**31 + 2·10**6 + i).", (int, 1, 1000))
    bc_steps: int = setting(2000, "Gradient steps of the behaviour-cloning fit.", (int, 0, 10**6))
    n_rays: int = setting(16, "LIDAR rays of the highway (the paper's simulator: 360; the "
                          "highway's default: 32).", (int, 1, 3600))
    episode_seconds: float = setting(40.0, "Episode length in seconds (decisions at 2 Hz).",
                                     (float, 0.0, 3600.0, "above"))
    vehicles: int = setting(12, "Other vehicles on the highway.", (int, 0, 1000))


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
    Plumbing from `train`, which changes no number: collect(thetas, mu, sigma, env_seeds)
    returns `collect`'s Rollouts; after_iteration records the iteration. `oracle` (a
    diagnostic, not imitation: see `train`) maps states (m, n) to the expert's actions (m,)
    and replaces D's reward.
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
        # (hp.rollout_reward "sum"; "mean" is the paper's E). What the mean does is exercise
        # rollout-reward's question; the README's key, under departure 2, has the answer.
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
    (theta, env seed), in order. `collect_batched` and `Workers.collect`, which `train` uses,
    return the same Rollouts, bit for bit (a test checks it)."""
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
    """diag(Sigma)^-1/2 as a vector (n,): 1/sqrt(sigma) where sigma >= VAR_FLOOR, else 0.
    Assumes valid input (variances >= 0), as all of Algorithm 1: checked where it enters."""
    sigma = np.asarray(sigma, dtype=np.float64)
    scale = np.zeros_like(sigma)
    usable = sigma >= VAR_FLOOR
    scale[usable] = 1.0 / np.sqrt(sigma[usable])
    return scale


def normalize(states, mu, sigma):
    """s_hat = diag(sigma)^-1/2 (s - mu) for states (m, n) or one state (n,), as float64."""
    scale = normalization_scale(sigma)
    return (np.asarray(states, dtype=np.float64) - np.asarray(mu, dtype=np.float64)) * scale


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
    Assumes valid input (n >= 1, finite states of n coordinates): checked where it enters.
    """

    def __init__(self, n):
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
        states = np.asarray(states, dtype=np.float64)
        if states.shape[0] == 0:
            return
        ### BEGIN SOLUTION running-stat
        batch_mean = states.mean(axis=0)
        batch_m2 = ((states - batch_mean) ** 2).sum(axis=0)
        self._combine(states.shape[0], batch_mean, batch_m2)
        ### END SOLUTION running-stat

    def merge(self, other):
        """Fold another RunningStat of the same size into this one."""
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
    are computed once, so a step costs one matrix-vector product. Assumes valid input (finite,
    of those shapes): checked where it enters; theta, mu and sigma are kept as float64 copies.
    """

    def __init__(self, theta, mu, sigma):
        self.theta, self.mu, self.sigma = (np.array(x, dtype=np.float64)
                                           for x in (theta, mu, sigma))
        self.n_actions, self.n_features = self.theta.shape              # p, n
        self._weights = self.theta * normalization_scale(self.sigma)   # theta diag(Sigma)^-1/2
        self._offset = self._weights @ self.mu                          # ... times mu

    @classmethod
    def initial(cls, n_actions, n_features):
        """Algorithm 1's "Initialize: theta_0 = 0, mu_0 = 0, Sigma_0 = I": always action 0."""
        return cls(np.zeros((n_actions, n_features)), np.zeros(n_features), np.ones(n_features))

    def scores(self, state):
        """The p scores of one state (n,) float64 (not checked: this is the hot path)."""
        return self._weights @ state - self._offset

    def act(self, state):
        """The action for one state (n,) float64, a Python int."""
        return int(np.argmax(self.scores(state)))

    def act_batch(self, states):
        """The actions for a batch of states (m, n): int64 array (m,), each exactly `act`'s
        (numpy's stacked matmul makes one matrix-vector product per state, as `act` does)."""
        states = np.asarray(states, dtype=np.float64)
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
    until the env ends it or after max_steps steps; states as float64, actions as Python ints.
    Assumes valid input (observations of n_features values): checked where it enters."""
    n = policy.n_features
    obs, info = env.reset(seed=None if seed is None else int(seed))
    obs = np.asarray(obs, dtype=np.float64).reshape(n)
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
    observations = np.array(observations, dtype=np.float64).reshape(-1, n)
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
    Assumes valid input (pairs of n features and actions in [0, p), at least one of each side):
    checked where it enters.
    """

    def __init__(self, n_actions, n_features, *, l2=0.0, loss="ls"):
        self.l2, self.loss = l2, loss
        self.weights = np.zeros((n_actions, n_features))   # w_a, one row per action
        self.bias = np.zeros(n_actions)                     # c_a

    def _logits(self, states, actions):
        """w_a . s_hat + c_a for every pair; (m,)."""
        return (states @ self.weights.T)[np.arange(states.shape[0]), actions] + self.bias[actions]

    def prob(self, states, actions):
        """D(s_hat, a) for normalised states (m, n) and int actions (m,): array (m,)."""
        return _sigmoid(self._logits(states, actions))

    def _loss_and_grad(self, s_exp, a_exp, s_pol, a_pol):
        """The loss on the expert's and the policy's pairs (normalised states (m, n), actions
        (m,), m >= 1 each) plus l2/2 ||w||^2, and its gradient: (L a float, dL/dw (p, n),
        dL/dc (p,)), new arrays; the weights and the bias are left as they are."""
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

    loss_and_grad = _loss_and_grad

    def update(self, s_exp, a_exp, s_pol, a_pol, *, steps, lr):
        """`steps` plain gradient-descent steps of size `lr`; returns the loss after them.

        Not Adam: no optimiser state to save and resume, and the loss is smooth with a bounded
        gradient (the sigmoid saturates), so a fixed step is enough.
        """
        pairs = (s_exp, a_exp, s_pol, a_pol)
        for _ in range(steps):
            _, grad_w, grad_c = self._loss_and_grad(*pairs)
            self.weights = self.weights - lr * grad_w
            self.bias = self.bias - lr * grad_c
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
    |r+ - r-| / sigma_R <= 2 sqrt(2K). Assumes valid input (1 <= K <= N, alpha > 0, finite
    arrays of those shapes): checked where it enters (`train`).
    """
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
# ===== end of Algorithm 1. Below: the plumbing (train, workers, checkpoint), the experiment ===
# =============================================================================================
# Nothing below changes a number Algorithm 1 computes.

import contextlib      # noqa: E402  (the plumbing's imports live with the plumbing)
import functools       # noqa: E402
import json            # noqa: E402
import multiprocessing  # noqa: E402
import multiprocessing.connection  # noqa: E402
import signal          # noqa: E402
import sys             # noqa: E402
import time            # noqa: E402

FIELDS = {field.name: field for field in dataclasses.fields(Config)}


def rule(name):
    """The `highway.number_in` rule of the numeric setting `name`, made from its Config field's
    plain data; None for a setting of words."""
    allowed = FIELDS[name].metadata["allowed"]
    if isinstance(allowed[0], str):
        return None
    from highway import number_in
    kind, low, high, *above = allowed
    return number_in(kind, low, high, above=bool(above))


def check_settings(config, name=str):
    """`config` with every setting as its field allows (numbers as the field's int or float),
    and K <= N; else a ValueError naming the first that is not, as name(field)."""
    values = {}
    for field in dataclasses.fields(Config):
        value, numeric = getattr(config, field.name), rule(field.name)
        if numeric is not None:
            values[field.name] = numeric.check(name(field.name), value)
        elif not (isinstance(value, str) and value in field.metadata["allowed"]):
            words = ", ".join(field.metadata["allowed"])
            raise ValueError(f"{name(field.name)} must be one of {words}; got {value!r}")
    if values["top_k"] > values["n_directions"]:
        raise ValueError(f"{name('top_k')} must be at most n_directions "
                         f"({values['n_directions']}); got {values['top_k']}")
    return dataclasses.replace(config, **values)


def train_settings(config):
    """`train`'s settings in a Config, as its keywords."""
    return {name: getattr(config, name) for name in TRAIN_SETTINGS}


def train(env, demos, *, iters, workers=1, max_steps=None, callback=None, state=None,
          oracle=None, **settings):
    """Train a linear policy by AILRS (Algorithm 1) to imitate `demos` in `env`: returns
    (LinearPolicy(theta_T, mu_T, Sigma_T), history: a dict per iteration, resumed ones too),
    the same for any `workers` if env.reset(seed=s) fixes an episode. Every argument is
    checked here, once: Algorithm 1's functions assume valid input.

    env: an env with gymnasium's API and discrete actions (its reward is recorded, never
    trained on), or a zero-argument maker of one. demos: (observations (T, n), actions (T,)),
    or an object with .observations, .actions. settings: the train=True fields of `Config`.
    workers: processes for the rollouts (`Workers`). max_steps: cap on a training rollout's
    length. callback(state, record) after each iteration: a TrainState snapshot and the
    history record, to which it may add numbers. state: a TrainState to continue, of the same
    settings. oracle: None (AILRS) or a DIAGNOSTIC, not imitation: states (m, n) -> the
    expert's actions (m,); a step's reward is then 1 where the policy acted as the expert,
    else 0 (D is trained, unused). Raises ValueError (TypeError for an unknown setting), a
    worker's exception, WorkerDied, FloatingPointError (diverged); a KeyboardInterrupt comes
    out once the workers are stopped.
    """
    from highway import number_in
    unknown = sorted(set(settings) - set(TRAIN_SETTINGS))
    if unknown:
        raise TypeError(f"train() got unknown setting(s) {unknown}; its settings are "
                        f"{', '.join(TRAIN_SETTINGS)}")
    hp = check_settings(Config(**settings))
    iters = number_in(int, 0, 10**6).check("iters", iters)
    workers = number_in(int, 1).check("workers", workers)
    if max_steps is not None:
        max_steps = number_in(int, 1).check("max_steps", max_steps)
    for name, value in (("callback", callback), ("oracle", oracle)):
        if value is not None and not callable(value):
            raise ValueError(f"{name} must be None or callable")
    env_instance, made_here = _resolve_env(env)
    pool = None
    try:
        n_actions, n_features = _env_sizes(env_instance)    # p, n
        demo_obs, demo_actions = check_demos(demos, n_actions, n_features)
        config = dict(train_settings(hp), max_steps=max_steps)   # what a resume must repeat
        if state is None:
            t, history = 0, []
            theta, stat, disc, rng = initialize(n_actions, n_features, hp)
        else:
            t, theta, stat, disc, rng, history = _resumed(state, config, (n_actions, n_features),
                                                          iters)
        if workers > 1 and t < iters:
            pool = Workers(env, workers)
            collect_rollouts = functools.partial(pool.collect, max_steps=max_steps)
        else:
            collect_rollouts = functools.partial(collect_batched, env_instance, {},
                                                 max_steps=max_steps)
        record = _recorder(history, demo_actions, config, callback)
        theta, stat, disc = algorithm_1(collect_rollouts, demo_obs, demo_actions, t, theta, stat,
                                        disc, rng, hp, iters=iters, after_iteration=record,
                                        oracle=oracle)
    finally:
        if pool is not None:
            pool.stop()
        if made_here and hasattr(env_instance, "close"):
            env_instance.close()
    return LinearPolicy(theta, *mu_sigma(stat)), history


def check_demos(demos, n_actions, n_features):
    """Demonstrations as they enter (a pair (observations, actions) or an object with
    .observations and .actions): finite float64 (T >= 1, n_features) and int64 actions (T,)
    in [0, n_actions), else a ValueError."""
    pair = demos if isinstance(demos, (tuple, list)) and len(demos) == 2 else \
        (getattr(demos, "observations", None), getattr(demos, "actions", None))
    observations, actions = map(np.asarray, pair)
    if observations.dtype.kind not in "biuf" or observations.ndim != 2 or \
            observations.shape[0] < 1 or observations.shape[1] != n_features:
        raise ValueError(f"demos must be (observations, actions) of real observations (T >= 1, "
                         f"{n_features}); got {observations.dtype} of shape {observations.shape}")
    if not np.all(np.isfinite(observations)):
        raise ValueError("demo observations contain NaN or inf")
    if actions.dtype.kind not in "iu" or actions.shape != observations.shape[:1] or \
            actions.min() < 0 or actions.max() >= n_actions:
        raise ValueError(f"demo actions must be ({len(observations)},) integers, one a state, in "
                         f"[0, {n_actions}); got {actions.dtype} of shape {actions.shape}")
    return observations.astype(np.float64), actions.astype(np.int64)


def _resolve_env(env):
    """(instance, made_here): `env` itself if it is an environment, else the one env() makes
    (a class, e.g. `MyEnv`, has reset and step too, but is a maker)."""
    if not isinstance(env, type) and hasattr(env, "reset") and hasattr(env, "step"):
        return env, False
    if callable(env):
        return env(), True
    raise ValueError("env must be an environment with reset() and step(), or a zero-argument "
                     f"callable that makes one; got {type(env).__name__}")


def _env_sizes(env):
    """(p, n): the number of discrete actions and the size of a flattened observation."""
    from highway import number_in
    space = getattr(env, "action_space", None)
    shape = getattr(getattr(env, "observation_space", None), "shape", None)
    n_features = int(np.prod(shape, dtype=np.int64)) if isinstance(shape, tuple) else 0
    if not (number_in(int, 1).accepts(getattr(space, "n", None)) and n_features >= 1
            and getattr(space, "start", 0) == 0):
        raise ValueError("env must have a discrete action_space (.n >= 1 actions from 0) and "
                         "an observation_space with a .shape")
    return int(space.n), n_features


def _resumed(state, config, shape, iters):
    """(t, theta, stat, disc, rng, history) to continue from a TrainState, which is not changed."""
    if not isinstance(state, TrainState):
        raise ValueError(f"state must be a TrainState or None; got {type(state).__name__}")
    differing = sorted(k for k in {*config, *state.config} if config.get(k) != state.config.get(k))
    if differing:
        raise ValueError(f"state comes from a run with other settings: {differing} differ")
    if np.shape(state.theta) != shape or state.iteration > iters:
        raise ValueError(f"state (theta {np.shape(state.theta)}, iteration {state.iteration}) "
                         f"does not fit this env's {shape} and iters={iters}")
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = state.rng_state
    return (state.iteration, np.array(state.theta, dtype=np.float64), state.stat.copy(),
            state.disc.copy(), rng, list(state.history))


def _recorder(history, demo_actions, config, callback):
    """`after_iteration`: the iteration's record into `history`, a snapshot to the callback."""
    started = [time.perf_counter()]

    def after_iteration(t, theta, stat, disc, rng, *, rollouts, returns, disc_loss, expert_hat,
                        policy_hat, policy_actions):
        if not all(np.all(np.isfinite(a)) for a in (theta, stat.mean, stat.m2, disc.weights)):
            raise FloatingPointError("theta, the states' statistic or D became NaN or inf (an "
                                     "observation of the env that is not finite?)")
        r_plus, r_minus = returns[0::2], returns[1::2]
        keep = top_directions(r_plus, r_minus, config["top_k"])
        info = [r.last_info for r in rollouts]     # the means of its finite numbers (speed, ...)
        numbers = [k for k, v in info[0].items()
                   if isinstance(v, (bool, int, float, np.number)) and np.isfinite(float(v))]
        record = {
            "iteration": t - 1,
            "d_expert": float(np.mean(disc.prob(expert_hat, demo_actions))),
            "d_policy": float(np.mean(disc.prob(policy_hat, policy_actions))),
            "reward_mean": float(np.mean(returns)), "reward_max": float(np.max(returns)),
            "disc_loss": float(disc_loss),
            "sigma_r": float(sigma_of_kept(r_plus, r_minus, keep)),
            "episode_length_mean": float(np.mean([r.length for r in rollouts])),
            "env_return_mean": float(np.mean([r.env_return for r in rollouts])),
            "info_mean": {k: float(np.mean([float(i.get(k, np.nan)) for i in info]))
                          for k in numbers},
            "states_seen": int(stat.count), "theta_norm": float(np.linalg.norm(theta)),
            "seconds": time.perf_counter() - started[0],
        }
        history.append(record)
        if callback is not None:
            callback(TrainState(t, theta.copy(), stat.copy(), disc.copy(),
                                rng.bit_generator.state, list(history), dict(config)), record)
        started[0] = time.perf_counter()

    return after_iteration


# The most episodes `collect_batched` steps as one batch (a bigger share runs as several, with
# the same Rollouts): it bounds what a batch allocates whatever N is (pymunk out of memory
# crashes the process), and bigger batches are no faster.
BATCH_EPISODES_MAX = 64


def collect_batched(env, batches, thetas, mu, sigma, seeds, max_steps=None):
    """`collect`, by `rollout_batch` in batches of up to BATCH_EPISODES_MAX episodes where the
    env (or env.unwrapped) has ``batch_of(size)``: the same Rollouts, bit for bit. `batches`
    keeps the batch envs by size."""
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


def rollout_batch(batch, policies, *, seeds, max_steps=None):
    """`rollout` of policies[b] from seeds[b] for every b, in lockstep in a batch env (with
    ``run_episodes(act, seeds, max_steps)`` and ``info_of(b, info)``, as `highway.HighwayBatch`).
    numpy's stacked matmul scores a state exactly as `LinearPolicy.act`, and a return is added
    as `rollout` adds it (+= in step order, not sum(), which Python 3.12 compensates): the
    Rollouts equal `rollout`'s, bit for bit (a test checks it)."""
    n = policies[0].n_features
    weights = np.stack([policy._weights for policy in policies])    # (B, p, n)
    offsets = np.stack([policy._offset for policy in policies])     # (B, p)

    def act(obs, running):
        obs = np.asarray(obs, dtype=np.float64).reshape(len(policies), n)
        return np.argmax(np.matmul(weights, obs[:, :, None])[:, :, 0] - offsets, axis=1)

    states, actions, rewards, infos, lengths = batch.run_episodes(
        act, [None if seed is None else int(seed) for seed in seeds], max_steps)
    rollouts = []
    for b, length in enumerate(lengths):
        env_return = 0.0
        for reward in rewards[b, :length]:
            env_return += float(reward)
        rollouts.append(Rollout(states[b, :length].astype(np.float64),
                                actions[b, :length].astype(np.int64), env_return, int(length),
                                batch.info_of(b, infos[length - 1])))
    return rollouts


class WorkerDied(RuntimeError):
    """A worker process ended (killed, out of memory, ...) before it sent back its rollouts."""


# What the workers ignore: the trainer alone handles them (a terminal's Ctrl-C goes to all).
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, name))


class Workers:
    """`count` worker processes, each with its own env and one duplex pipe: `collect` hands
    worker i the rollouts i, i + count, ... and returns them all in order; `stop` ends them. A
    worker holds only its own end of its own pipe (it closes the others it inherited), so the
    trainer's close, or its death, is EOF at the worker, which ends, under fork, forkserver and
    spawn alike; a dead worker is seen by its sentinel (WorkerDied). Not multiprocessing.Pool:
    its workers share queues and outlive a SIGKILLed trainer (`tests/bench.py --pool`)."""

    def __init__(self, env, count):
        self.processes, self.pipes, self.busy = [], [], set()
        try:
            for _ in range(count):
                ours, theirs = multiprocessing.Pipe()
                process = multiprocessing.Process(target=_worker_main, daemon=True,
                                                  args=(env, theirs, self.pipes + [ours]))
                # Blocked while the worker starts, the stop signals cannot reach it before it
                # ignores them; this process takes its own as soon as they are unblocked.
                mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
                try:
                    process.start()
                finally:
                    signal.pthread_sigmask(signal.SIG_SETMASK, mask)
                theirs.close()
                self.processes.append(process)
                self.pipes.append(ours)
        except BaseException:
            self.stop()
            raise

    def collect(self, thetas, mu, sigma, seeds, max_steps=None):
        """`collect` in the workers (each runs its share by `collect_batched`)."""
        count, rollouts, failure = len(self.processes), [None] * len(thetas), None
        try:
            for i, pipe in enumerate(self.pipes):
                self.busy.add(i)
                pipe.send((thetas[i::count], mu, sigma, seeds[i::count], max_steps))
            while self.busy and failure is None:
                ready = multiprocessing.connection.wait(
                    [self.pipes[i] for i in self.busy] + [self.processes[i].sentinel
                                                          for i in self.busy])
                for i in sorted(self.busy):
                    if self.pipes[i] in ready or self.processes[i].sentinel in ready:
                        kind, value = self.pipes[i].recv()     # EOFError: it died first
                        self.busy.discard(i)
                        if kind == "error":
                            failure = value
                            break
                        rollouts[i::count] = [Rollout(*fields) for fields in value]
        except (EOFError, OSError):       # a pipe without a worker at its other end
            process = self.processes[i]
            process.join(1.0)
            code = process.exitcode
            how = ("is still running but closed its pipe" if code is None else
                   f"was killed by signal {-code} ({signal.Signals(-code).name})" if code < 0
                   else f"exited with code {code}")
            raise WorkerDied(f"worker {i + 1} of {count} (pid {process.pid}) {how} before it "
                             "sent back its rollouts") from None
        if failure is not None:
            raise failure
        return rollouts

    def stop(self):
        """Close the pipes (an idle worker ends at EOF), SIGKILL the workers still busy with a
        share nobody will read, and any still there after a second."""
        for pipe in self.pipes:
            pipe.close()
        for i in self.busy:
            self.processes[i].kill()
        deadline = time.monotonic() + 1.0
        for process in self.processes:
            process.join(max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.kill()
                process.join(1.0)


def _worker_main(env, pipe, parent_ends):
    """A worker (see `Workers`): answer each share (thetas, mu, sigma, seeds, max_steps) with
    ("rollouts", [each Rollout's fields]) or ("error", the exception) until EOF. (Plain fields,
    not Rollouts: under a profiler or runpy this file's module is not __main__.)"""
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    for end in parent_ends:
        end.close()
    batches, failure = {}, None
    try:
        env = _resolve_env(env)[0]
    except Exception as error:    # the answer to every share
        failure = error
    try:
        while True:
            share = pipe.recv()
            try:
                if failure is not None:
                    raise failure
                reply = ("rollouts", [(r.observations, r.actions, r.env_return, r.length,
                                       r.last_info) for r in collect_batched(env, batches, *share)])
            except Exception as error:
                reply = ("error", error)
            try:
                pipe.send(reply)
            except (EOFError, OSError):
                raise
            except Exception as problem:   # what does not pickle is sent as text
                pipe.send(("error", RuntimeError(f"in a worker: {reply[1]!r:.500} ({problem})")))
    except (EOFError, OSError):
        return                    # the trainer closed the pipe, or is gone


# ---------------------------------------------------------------------------------------------
# The checkpoint: a TrainState in one .npz, read back by one loader
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass
class TrainState:
    """Everything `train` needs to continue a run bit for bit: t; theta_t; the RunningStat of
    every training state so far; D; the generator's state; one history record an iteration;
    `train`'s settings and max_steps. A run folder's checkpoint adds run =
    (Config, observations, actions, lengths): a resume or an evaluation needs no other file."""
    iteration: int
    theta: np.ndarray
    stat: RunningStat
    disc: Discriminator
    rng_state: dict
    history: list
    config: dict
    run: tuple = None

    def policy(self):
        """The current policy: LinearPolicy(theta_t, mu_t, Sigma_t)."""
        return LinearPolicy(self.theta, *mu_sigma(self.stat))


def _json_array(value):
    """A JSON text as a uint8 array (np.savez stores it without pickle)."""
    return np.frombuffer(json.dumps(value, allow_nan=False).encode("utf-8"), dtype=np.uint8)


def save_state(path, state):
    """Write a TrainState to one .npz by `expert.write_atomic` (the old file or the whole new
    one, whatever happens meanwhile): plain arrays, and JSON text in uint8 arrays for the
    generator's state, the history and the settings, so that loading needs no pickle."""
    arrays = dict(iteration=np.int64(state.iteration), theta=state.theta,
                  stat_count=np.int64(state.stat.count), stat_mean=state.stat.mean,
                  stat_m2=state.stat.m2, disc_weights=state.disc.weights,
                  disc_bias=state.disc.bias, rng_state=_json_array(state.rng_state),
                  history=_json_array(state.history), config=_json_array(state.config))
    if state.run is not None:
        config, observations, actions, lengths = state.run
        arrays.update(settings=_json_array(dataclasses.asdict(config)),
                      demo_observations=observations, demo_actions=actions, demo_lengths=lengths)
    from expert import write_atomic
    write_atomic(path, lambda f: np.savez(f, **arrays))


# A checkpoint's arrays: kind (finite floats, whole numbers, JSON text) and dimensions. A run
# folder's has RUN_KEYS too.
STATE_KEYS = dict(iteration="i0", theta="f2", stat_count="i0", stat_mean="f1", stat_m2="f1",
                  disc_weights="f2", disc_bias="f1", rng_state="t1", history="t1", config="t1")
RUN_KEYS = dict(settings="t1", demo_observations="f2", demo_actions="i1", demo_lengths="i1")


def _need(ok, what):
    if not ok:
        raise ValueError(what)


def load_state(path, given=None):
    """The TrainState `save_state` wrote to `path`, read by `expert.read_npz` (no pickle; a
    regular file) and checked whole: keys, dtypes, shapes that fit, finite numbers, every
    setting in its Config range (after `given` replaces some: --resume's --iters, --workers),
    demonstrations that fit theta. Anything else: a ValueError of one line naming the file."""
    from expert import read_npz
    a = read_npz(path)
    try:
        keys = dict(STATE_KEYS, **(RUN_KEYS if "settings" in a else {}))
        missing = [key for key in keys if key not in a]
        _need(not missing, f"it lacks {', '.join(missing)}")
        for key, (kind, ndim) in keys.items():
            dtype_ok = (a[key].dtype == np.uint8 if kind == "t" else
                        a[key].dtype.kind in {"i": "iu", "f": "f"}[kind])
            _need(a[key].ndim == int(ndim) and dtype_ok and
                  (kind != "f" or np.all(np.isfinite(a[key]))),
                  f"{key} must be {dict(f='finite floats', i='whole numbers', t='JSON text')[kind]}"
                  f" of {ndim} dimension(s)")
        text = {key: json.loads(a[key].tobytes()) for key, kind in keys.items() if kind == "t1"}
        theta, iteration, count = a["theta"].astype(np.float64), int(a["iteration"]), \
            int(a["stat_count"])
        (p, n), config, history = theta.shape, text["config"], text["history"]
        _need(min(p, n, iteration + 1, count + 1) >= 1 and np.all(a["stat_m2"] >= 0)
              and a["stat_mean"].shape == a["stat_m2"].shape == (n,)
              and a["disc_weights"].shape == (p, n) and a["disc_bias"].shape == (p,),
              "theta (p, n), the statistic of n coordinates (count, m2 >= 0) and D must fit")
        _need(isinstance(config, dict) and set(config) == {*TRAIN_SETTINGS, "max_steps"} and
              (config["max_steps"] is None or rule("iters").accepts(config["max_steps"])),
              "config must hold train's settings and max_steps (None or a whole number >= 1)")
        hp = check_settings(Config(**{k: config[k] for k in TRAIN_SETTINGS}),
                            lambda f: f"config {f}")
        _need(isinstance(history, list) and len(history) == iteration and
              all(isinstance(r, dict) and r.get("iteration") == t for t, r in enumerate(history)),
              "history must hold one record per completed iteration")
        np.random.Generator(np.random.PCG64()).bit_generator.state = text["rng_state"]  # usable?
        stat, disc = RunningStat(n), Discriminator(p, n, l2=hp.disc_l2, loss=hp.disc_loss)
        stat.count, stat.mean, stat.m2 = count, *(a[k].astype(np.float64) for k in ("stat_mean",
                                                                                      "stat_m2"))
        disc.weights, disc.bias = (a[k].astype(np.float64) for k in ("disc_weights", "disc_bias"))
        run = None
        if "settings" in text:
            _need(isinstance(text["settings"], dict) and set(text["settings"]) == set(FIELDS),
                  "settings must hold every setting of the run")
            run_config = check_config(Config(**dict(text["settings"], **(given or {}))),
                                      lambda f: f"settings {f}")
            env = make_highway(run_config)
            _need((p, n) == (env.action_space.n, env.observation_space.shape[0]),
                  f"theta {(p, n)} does not fit the run's highway")
            observations, actions = check_demos((a["demo_observations"], a["demo_actions"]), p, n)
            lengths = a["demo_lengths"].astype(np.int64)
            _need(np.all(lengths >= 1) and lengths.sum() == len(actions),
                  "demo_lengths must be >= 1 and sum to the demonstrations' pairs")
            run = (run_config, observations, actions, lengths)
    except (KeyError, TypeError, ValueError, OverflowError) as error:
        raise ValueError(f"{path}: not a valid AILRS checkpoint ({error})") from None
    return TrainState(iteration, theta, stat, disc, text["rng_state"], history, config, run)


# =============================================================================================
# The experiment: `python ailrs.py` on the highway. Record (or reuse) the expert's demonstrations,
# train AILRS, fit the BC baseline, evaluate Expert, AILRS and BC, print the paper's comparison.
# =============================================================================================

# Env seeds. train() draws its rollouts' seeds from [0, 2**31 - 1); demonstrations, evaluation
# and the learning curve use seeds at and above 2**31, so the sets are disjoint by construction.
DEMO_SEED_BASE = 2**31
EVAL_SEED_BASE = 2**31 + 10**6
CURVE_SEED_BASE = 2**31 + 2 * 10**6     # the learning curve's episodes (see Config.eval_every)


def check_config(config, name=lambda field: "--" + field.replace("_", "-")):
    """`check_settings`, settings named as flags, and a highway that fits (its own ValueError)."""
    config = check_settings(config, name)
    make_highway(config)
    return config


def env_config(config):
    """The highway's keywords in a Config."""
    return dict(n_rays=config.n_rays, episode_seconds=config.episode_seconds,
                vehicles=config.vehicles)


def make_highway(config, **kwargs):
    """The experiment's highway for a Config."""
    return highway_maker(config)(**kwargs)


def highway_maker(config):
    """A picklable zero-argument maker of the experiment's highway, for `train`'s workers."""
    from highway import Highway
    return functools.partial(Highway, **env_config(config))


def record_demonstrations(config):
    """config.demo_episodes expert episodes, episode i from env seed DEMO_SEED_BASE + i."""
    from expert import Expert, record
    env = make_highway(config)
    return record(env, Expert.for_env(env), config.demo_episodes, DEMO_SEED_BASE)


def oracle_for(config, expert):
    """`train`'s oracle for a Config: the expert's (--reward oracle), or None (AILRS)."""
    return expert_oracle(expert) if config.reward == "oracle" else None


def expert_oracle(expert):
    """The --reward oracle diagnostic: states (m, n) float64 → the expert's actions (m,)."""
    return lambda states: np.array([expert(s) for s in np.asarray(states, dtype=np.float32)],
                                   dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# The baseline: behaviour cloning (BC), the same linear policy class fitted by softmax regression
# ---------------------------------------------------------------------------------------------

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
    as a labelled data set, by softmax regression (its gradient by hand, `bc_loss_and_grad`);
    returns (theta, mu, sigma) for `LinearPolicy`, no randomness.

    mu and sigma are the states' mean and variance; theta, from 0, minimises the mean
    cross-entropy plus l2/2 ||theta||^2 by `steps` of full-batch gradient descent. lr=None takes
    1/L, L = 0.5 * the largest eigenvalue of S_hat^T S_hat / T + l2, a bound on the curvature,
    so a step never overshoots; a little l2 keeps theta finite on separable data. No bias, as
    `LinearPolicy` has none. Assumes valid input (as `train` checks demonstrations)."""
    observations = np.asarray(observations, dtype=np.float64)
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
    return theta, mu, sigma


def dagger(env, oracle, demos, *, rounds=8, episodes=20, bc_steps=2000, seed_base=10**6):
    """DAgger (Ross, Gordon & Bagnell 2011), the expert as the oracle (states (m, n) -> its
    actions (m,)): what the linear class can reach on its own states (it asks the expert, which
    AILRS may not: a reference, not the paper's baseline). Round r fits BC on every pair so far
    (round 0: `demos`), runs it for `episodes` episodes (env seeds seed_base + r * episodes +
    i) and adds the states it visited, labelled by the oracle. Returns (each round's
    LinearPolicy, the number of pairs each was fitted on)."""
    n_actions, n_features = _env_sizes(env)
    states, actions = check_demos(demos, n_actions, n_features)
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
    """Share of the demonstrations on which the linear policy picks the expert's action (ties
    to the lowest action, as np.argmax)."""
    scores = normalize(observations, mu, sigma) @ np.asarray(theta, dtype=np.float64).T
    return float(np.mean(np.argmax(scores, axis=1) == np.asarray(actions)))


# ---------------------------------------------------------------------------------------------
# Evaluation: the paper's comparison, the learning curve, the progress line and file
# ---------------------------------------------------------------------------------------------

RESULT_METRICS = ("speed", "lane_changes", "lane_changes_normalized", "lane_change_reward",
                  "overtakes", "collisions_per_100", "return", "agreement", "action_switches")


def evaluate(env, policy, expert, episodes, seed_base=EVAL_SEED_BASE):
    """Per-episode metrics of `policy` (a LinearPolicy, an Expert, any stateless obs → action)
    on held-out episodes (env seeds seed_base + i, in batches of BATCH_EPISODES_MAX): those of
    `expert.episode_metrics`, plus agreement (the share of the policy's own states where the
    expert would have acted alike) and action_switches (steps whose action is not the last's).
    Episode i's seed does not depend on the policy: policies so evaluated are compared episode
    by episode (`paired_interval`)."""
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


# Student's t distribution's 97.5 % quantile by degrees of freedom, as statistics tables print
# it (df 1-30, 40, 60, 120, and the normal's 1.96 at infinity). Between rows `t_975`
# interpolates linearly in 1 / df, the tables' own rule: within 0.001 of the exact quantile.
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
         9: 2.262, 10: 2.228, 11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120,
         17: 2.110, 18: 2.101, 19: 2.093, 20: 2.086, 21: 2.080, 22: 2.074, 23: 2.069, 24: 2.064,
         25: 2.060, 26: 2.056, 27: 2.052, 28: 2.048, 29: 2.045, 30: 2.042, 40: 2.021, 60: 2.000,
         120: 1.980, float("inf"): 1.960}


def t_975(df):
    """Student's t 97.5 % quantile on df >= 1 degrees of freedom, from the table T_975."""
    inverse = [1.0 / d for d in T_975]                      # 1, 1/2, ..., 1/120, 0: decreasing
    return float(np.interp(1.0 / df, inverse[::-1], list(T_975.values())[::-1]))


def interval(values):
    """(mean, low, high): the mean of `values` (one number an episode, or a seed) and its 95 %
    confidence interval, the one way every reported figure gets its uncertainty. The normal
    approximation with Student's t: mean ± t_975(n - 1) s / sqrt(n), s the standard deviation
    with n - 1 in its denominator. Closed form: no resampling, no random draw. t rather than
    the normal's 1.96 keeps it right for a few seeds (6 seeds: 2.571; 250 episodes: 1.970).
    It may reach past a metric's range (a rate near 0), and it is a single point where every
    value is equal (the expert's agreement). One value has no interval: (mean, nan, nan)."""
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size == 0:
        raise ValueError("interval: no values")
    mean = float(np.mean(values))
    if values.size < 2:
        return mean, float("nan"), float("nan")
    half = t_975(values.size - 1) * float(np.std(values, ddof=1)) / float(np.sqrt(values.size))
    return mean, mean - half, mean + half


def paired_interval(values, reference):
    """`interval` of the per-episode differences values - reference: a comparison on the same
    episodes. `evaluate` runs every policy on the same env seeds, seed_base + i, so episode i of
    a policy and of the expert start from the same highway, and the pairing takes out the spread
    that the episodes' traffic gives both."""
    values, reference = (np.asarray(v, dtype=np.float64) for v in (values, reference))
    if values.shape != reference.shape:
        raise ValueError(f"paired_interval: {values.shape} values against {reference.shape}")
    return interval(values - reference)


# The paper's two claims on AILRS (and BC) against the expert: a difference policy - expert on
# the same episodes, its metric, and the sign the claim gives it (+1: the policy's is larger).
CLAIMS = (("more lane changes than the expert", "lane_changes", +1),
          ("a smaller (more negative) lane-change reward than the expert's",
           "lane_change_reward", -1))


def verdict(low, high, sign):
    """A claim that a difference has the sign `sign` (+1 above 0, -1 below), read from its 95 %
    interval [low, high]: "supported" if the whole interval is on the claim's side of 0,
    "contradicted" if it is all on the other side, "undecided" if it holds 0 (or is nan)."""
    near, far = sorted((sign * low, sign * high))
    if near > 0:
        return "supported"
    if far < 0:
        return "contradicted"
    return "undecided"


def figure_of(mean, low, high, **more):
    """A figure as results.json holds it: {"mean", ..., "ci95": [low, high]}, ci95 None where
    there is no interval (one value: `interval`'s nan; JSON holds no nan)."""
    return dict(mean=mean, **more, ci95=None if np.isnan(low) else [low, high])


def summarize_results(per_policy):
    """{policy: {metric: {"mean", "std", "ci95": [low, high]}}} of `evaluate`'s per-episode
    metrics: std over the episodes, ci95 the mean's 95 % `interval`; lane changes normalised by
    the expert's too (`normalized_lane_changes`)."""
    expert_lane_changes = per_policy["expert"]["lane_changes"]
    out = {}
    for name, m in per_policy.items():
        values = dict(m, collisions_per_100=100.0 * m["collision"])
        out[name] = {k: normalized_lane_changes(m["lane_changes"], expert_lane_changes)
                     if k == "lane_changes_normalized" else
                     figure_of(*interval(values[k]), std=float(np.std(values[k])))
                     for k in RESULT_METRICS}
    return out


def normalized_lane_changes(lane_changes, expert_lane_changes):
    """A policy's lane changes over the expert's mean, episode by episode on the same episodes:
    the ratio of the means, None where the expert made none (null in results.json, "n/a" in the
    table). Its interval is the paired difference's (`paired_interval`) over the expert's mean,
    plus 1: the expert's mean is the unit, not a second uncertain figure, so the expert's own
    is [1, 1] and a policy's excludes 1 exactly where claim 1 (CLAIMS) is decided."""
    unit = float(np.mean(expert_lane_changes))
    if unit == 0:
        return {"mean": None, "std": None, "ci95": None}
    difference = paired_interval(lane_changes, expert_lane_changes)
    return figure_of(*(1.0 + d / unit for d in difference), std=float(np.std(lane_changes)) / unit)


def judge_claims(per_policy):
    """Each of CLAIMS for every policy but the expert: [{"claim", "metric", policy: {"mean",
    "ci95", "verdict"}}], the mean and interval of the paired per-episode difference policy -
    expert (`paired_interval`) and the claim's `verdict` from it."""
    judged = []
    for claim, metric, sign in CLAIMS:
        entry = {"claim": claim, "metric": metric}
        for name in per_policy:
            if name != "expert":
                mean, low, high = paired_interval(per_policy[name][metric],
                                                  per_policy["expert"][metric])
                entry[name] = figure_of(mean, low, high, verdict=verdict(low, high, sign))
        judged.append(entry)
    return judged


FIGURES = (("lane_changes_normalized", "Normalized number of lane changes (paper Fig. 2)"),
           ("lane_change_reward", "Rewards of lane changes (paper Fig. 3)"))


def format_interval(figure, signed=False):
    """A results.json figure as text, "mean [low, high]" ("n/a" without a mean, "mean [n/a]"
    without an interval); signed: each number with its sign, for a difference."""
    if figure["mean"] is None:
        return "n/a"
    number = "{:+.2f}" if signed else "{:.2f}"
    bounds = "n/a" if figure["ci95"] is None else ", ".join(map(number.format, figure["ci95"]))
    return f"{number.format(figure['mean'])} [{bounds}]"


def format_claims(claims):
    """One line a claim: each policy's verdict, and the paired difference it is read from."""
    return [f"claim {i}, {c['claim']}: " + ", ".join(
        f"{name} {c[name]['verdict']} ({format_interval(c[name], signed=True)})"
        for name in c if name not in ("claim", "metric")) for i, c in enumerate(claims, 1)]


def format_results(results):
    """results.json's comparison as text: a table of each metric's mean [95 % interval] per
    policy, the paper's two claims judged, and text bar charts of the paper's two figures."""
    labels = ("speed km/h", "lane changes", "lane ch. / expert", "lane-ch. reward", "overtakes",
              "collisions/100", "env return", "agreement", "action switches")
    policies, width = results["policies"], 22
    lines = [f"{'':8s}" + "".join(f"{label:>{width}s}" for label in labels)]
    for name, r in policies.items():
        lines.append(f"{name:8s}" + "".join(f" {format_interval(r[k]):>{width - 1}s}"
                                            for k in RESULT_METRICS))   # a space, however wide
    lines += ["", f"The paper's claims, from the paired difference policy - expert on the same "
              f"{results['eval_episodes']} episodes, mean [95 % interval]:",
              *format_claims(results["claims"])]
    for key, title in FIGURES:
        lines += ["", title]
        means = [r[key]["mean"] for r in policies.values() if r[key]["mean"] is not None]
        top = max(map(abs, means), default=0.0) or 1.0
        for name, r in policies.items():
            value = r[key]["mean"]
            bar = "" if value is None else "#" * int(round(30 * abs(value) / top))
            lines.append(f"  {name:7s} {bar:30s} {format_interval(r[key]):>20s}")
    return "\n".join(lines)


def plot_results(results, history, folder, curve=()):
    """PNG figures, if matplotlib is there: the paper's two and the learning curve (history:
    `train`'s records; curve: theta_t's points, `read_curve`). Returns the files written."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    names, written = list(results), []

    def save(fig, name):
        fig.tight_layout()
        _write(folder, name, lambda f: fig.savefig(f, format="png", dpi=100))
        plt.close(fig)
        written.append(name)

    for (key, title), name in zip(FIGURES, ("lane_changes.png", "lane_change_reward.png")):
        fig, ax = plt.subplots(figsize=(4, 3))
        mean = np.array([results[n][key]["mean"] for n in names], dtype=float)   # None: nan
        low, high = np.array([results[n][key]["ci95"] or [np.nan] * 2 for n in names],
                             dtype=float).T
        ax.bar(names, mean, yerr=[mean - low, high - mean], capsize=4)   # the 95 % interval
        ax.set_title(title.split(" (")[0])
        save(fig, name)
    if history:
        fig, axes = plt.subplots(1, 4, figsize=(14, 3))
        it, at = [r["iteration"] for r in history], [p["iteration"] for p in curve]
        axes[0].plot(it, [r["reward_mean"] for r in history])
        axes[1].plot(it, [r["d_expert"] for r in history], label="expert")
        axes[1].plot(it, [r["d_policy"] for r in history], label="policy")
        axes[2].plot(it, [r["info_mean"].get("speed", np.nan) for r in history],
                     label="perturbed rollouts")
        axes[2].plot(at, [p["eval_speed"] for p in curve], "o-", label="θ_t, held out")
        axes[3].plot(at, [p["eval_agreement"] for p in curve], "o-")
        axes[3].fill_between(at, *(np.array([p[k] for p in curve], dtype=float)    # None: nan
                                   for k in ("eval_agreement_low", "eval_agreement_high")),
                             alpha=0.3)
        for ax, title in zip(axes, ("mean discriminator return", "mean D", "speed km/h",
                                    "θ_t's agreement with the expert (95 %)")):
            ax.set_title(title)
            ax.set_xlabel("iteration")
        axes[1].legend()
        axes[2].legend()
        save(fig, "learning_curve.png")
    return written


def learning_curve_point(env, policy, expert, config):
    """theta_t's agreement with its 95 % `interval` (None for one episode: the checkpoint's
    JSON holds no nan), speed, lane changes and collisions per 100 on the learning curve's
    config.curve_episodes held-out episodes. Measurement only: nothing in training reads it."""
    m = evaluate(env, policy, expert, config.curve_episodes, CURVE_SEED_BASE)
    agreement, low, high = interval(m["agreement"])
    return {"eval_agreement": agreement,
            "eval_agreement_low": None if np.isnan(low) else low,
            "eval_agreement_high": None if np.isnan(high) else high,
            "eval_speed": float(np.mean(m["speed"])),
            "eval_lane_changes": float(np.mean(m["lane_changes"])),
            "eval_collisions": 100.0 * float(np.mean(m["collision"])),
            "curve_episodes": config.curve_episodes}


def read_curve(history):
    """The learning curve's points [{iteration, eval_agreement, ...}] in a history (None for a
    column a record lacks: a checkpoint written before the column was)."""
    return [{"iteration": record["iteration"] + 1, **{k: record.get(k) for k in CURVE_COLUMNS}}
            for record in history if "eval_agreement" in record]


# One row an iteration. speed, lane_changes and collision are means over that iteration's 2N
# perturbed training rollouts; the eval_ columns are theta_t's own (no noise) on the learning
# curve's curve_episodes held-out episodes, every Config.eval_every iterations (empty in
# between): eval_agreement_low and _high bound its 95 % interval (`interval`).
PROGRESS_COLUMNS = ("iteration", "d_expert", "d_policy", "reward_mean", "reward_max",
                    "disc_loss", "sigma_r", "episode_length_mean", "env_return_mean", "speed",
                    "lane_changes", "collision", "theta_norm", "seconds", "eval_agreement",
                    "eval_agreement_low", "eval_agreement_high", "eval_speed",
                    "eval_lane_changes", "eval_collisions", "curve_episodes")
CURVE_COLUMNS = PROGRESS_COLUMNS[PROGRESS_COLUMNS.index("eval_agreement"):]


def _progress_text(history):
    """progress.csv's whole text for a history (rewritten each iteration, from the checkpoint's)."""
    rows = [["" if v is None else v for v in
             (record.get(k, record["info_mean"].get(k, "")) for k in PROGRESS_COLUMNS)]
            for record in history]
    return "".join(",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row) + "\n"
                   for row in [PROGRESS_COLUMNS, *rows])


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
    if "eval_agreement" in record:   # a learning-curve point (`learning_curve_point`)
        low, high = record["eval_agreement_low"], record["eval_agreement_high"]
        agreement = dict(mean=record["eval_agreement"], ci95=None if low is None else [low, high])
        line += (f"  | θ_t on {record['curve_episodes']} episodes: agreement "
                 f"{format_interval(agreement)}  speed {record['eval_speed']:.1f}  lane changes "
                 f"{record['eval_lane_changes']:.1f}")
    return line


# ---------------------------------------------------------------------------------------------
# The run folder. state.npz is the one file read back (by a resume, --eval and --watch); the
# others are for people. Every file is written by `expert.write_atomic` under the folder's flock.
# ---------------------------------------------------------------------------------------------

RESUME_MAY_CHANGE = ("iters", "workers")   # a resume trains longer or on more cores, no more


@contextlib.contextmanager
def run_folder(folder, *, new=False):
    """Hold `folder` as its one writer for the block: an exclusive flock on the folder's own
    descriptor, released by the kernel when this process ends (nothing stale to judge). A
    `new` run's folder is made (with its parents) if absent, and must be empty."""
    import errno
    import fcntl
    if new:
        os.makedirs(os.path.dirname(os.path.abspath(folder)), exist_ok=True)
        with contextlib.suppress(FileExistsError):   # then it must be an empty folder
            os.mkdir(folder)
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except FileNotFoundError:
        raise ValueError(f"{folder}: no such run folder") from None
    except NotADirectoryError:
        raise ValueError(f"{folder}: a file, not a run folder") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BlockingIOError(errno.EAGAIN, "another ailrs.py is writing this run folder",
                                  folder) from None
        names = os.listdir(fd) if new else []
        if names:
            raise ValueError(f"--out {folder} is not empty (a new run takes a new or empty "
                             "folder)" + (f"; continue its run with: {_advice(folder)}"
                                          if "state.npz" in names else ""))
        yield
    finally:
        os.close(fd)


def _advice(folder, mode="--resume"):
    """The command line that continues (or, mode "--eval", evaluates) the run in `folder`."""
    import shlex
    folder = os.path.join(".", folder) if folder.startswith("-") else folder
    return f"python {shlex.quote(sys.argv[0])} {mode} {shlex.quote(folder)}"


def _write(folder, name, data):
    """folder/name, written whole (`expert.write_atomic`); data: text, or a writer of a file."""
    from expert import write_atomic
    write_atomic(os.path.join(folder, name),
                 data if callable(data) else lambda f: f.write(data.encode("utf-8")))


def load_run(folder, given=None):
    """A run folder's checkpoint (`load_state`), with the `given` settings replacing its own."""
    state = load_state(os.path.join(folder, "state.npz"), given)
    if state.run is None:
        raise ValueError(f"{folder}: its state.npz is a TrainState, not a run folder's")
    return state


def new_run(given, out, demos_path):
    """`python ailrs.py`: a new run. The settings and any --demos are checked before the folder
    is made; once the demonstrations are recorded, `experiment` writes the first checkpoint."""
    from expert import load
    config = check_config(Config(**given))
    demos = None if demos_path is None else load(demos_path, env=make_highway(config))
    if demos is not None:   # --demo-episodes is for recording: the given episodes count
        config = check_config(dataclasses.replace(config, demo_episodes=len(demos.lengths)))
    folder = out or os.path.join("runs", time.strftime("%Y%m%d-%H%M%S") + f"-seed{config.seed}")
    with run_folder(folder, new=True):
        print(f"run folder {folder}")
        if demos is None:
            started = time.perf_counter()
            demos = record_demonstrations(config)
            print(f"demonstrations: recorded {len(demos)} expert episodes, {len(demos.actions)} "
                  f"pairs, in {time.perf_counter() - started:.1f} s")
        else:
            print(f"demonstrations: {len(demos)} episodes, {len(demos.actions)} pairs")
        env = make_highway(config)
        theta, stat, disc, rng = initialize(env.action_space.n, env.observation_space.shape[0],
                                            config)
        state = TrainState(0, theta, stat, disc, rng.bit_generator.state, [],
                           dict(train_settings(config), max_steps=None),
                           (config, demos.observations, demos.actions, demos.lengths))
        return experiment(folder, state, demos)


def resume(folder, given):
    """--resume DIR: continue DIR's run from its checkpoint (--iters, --workers as given)."""
    changed = sorted(set(given) - set(RESUME_MAY_CHANGE))
    if changed:
        raise ValueError(f"--resume keeps the run's settings; it may change --iters and "
                         f"--workers, not {', '.join('--' + c.replace('_', '-') for c in changed)}")
    with run_folder(folder):
        state = load_run(folder, given)
        config, _, actions, lengths = state.run
        if state.iteration > config.iters:
            raise ValueError(f"{folder} is at iteration {state.iteration}, past --iters "
                             f"{config.iters}")
        print(f"run folder {folder}\ndemonstrations: {len(lengths)} episodes, {len(actions)} "
              f"pairs\nresuming at iteration {state.iteration} of {config.iters}")
        return experiment(folder, state)


def experiment(folder, state, demos=None):
    """Train from the checkpoint `state` to its iters, with a checkpoint (state.npz, then
    progress.csv) and a printed line per iteration, then fit BC and evaluate. A new run
    (`demos`, its expert.Demonstrations) first writes `state`, its checkpoint of iteration 0,
    then demos.npz, config.json, progress.csv. A Ctrl-C or SIGTERM prints how to continue
    (once there is a checkpoint), then goes on up (exit 130 / 143)."""
    from expert import Expert, save
    config = state.run[0]
    env = make_highway(config)
    expert, first, last = Expert.for_env(env), state.iteration, [state]
    started = time.perf_counter()

    def checkpoint(snapshot, record):
        t = snapshot.iteration
        if config.eval_every and (t % config.eval_every == 0 or t == config.iters):
            # Measurement only, added to the record (and so to the checkpoint's history).
            record.update(learning_curve_point(env, snapshot.policy(), expert, config))
        last[0] = dataclasses.replace(snapshot, run=state.run)
        save_state(os.path.join(folder, "state.npz"), last[0])
        _write(folder, "progress.csv", _progress_text(snapshot.history))
        print(_progress_line(record, config.iters, time.perf_counter() - started, first),
              flush=True)

    try:
        if demos is not None:
            save_state(os.path.join(folder, "state.npz"), state)
            save(os.path.join(folder, "demos.npz"), demos)
        _write(folder, "config.json", json.dumps(dataclasses.asdict(config), indent=2) + "\n")
        _write(folder, "progress.csv", _progress_text(state.history))
        train(highway_maker(config), state.run[1:3], iters=config.iters,
              workers=config.workers or os.cpu_count() or 1, callback=checkpoint, state=state,
              oracle=oracle_for(config, expert), **train_settings(config))
    except KeyboardInterrupt:
        if os.path.exists(os.path.join(folder, "state.npz")):
            print(f"\nstopped; the last checkpoint is {os.path.join(folder, 'state.npz')}; "
                  f"continue with: {_advice(folder)}", flush=True)
        raise
    except (WorkerDied, FloatingPointError, MemoryError) as error:
        what = f"out of memory ({error})" if isinstance(error, MemoryError) else error
        raise RuntimeError(f"training stopped: {what}; the last checkpoint stays in {folder}; "
                           f"continue with: {_advice(folder)}") from None
    policy = last[0].policy()
    try:
        _write(folder, "policy.npz", lambda f: np.savez(f, theta=policy.theta, mu=policy.mu,
                                                        sigma=policy.sigma))
        run_evaluation(folder, last[0])
    except KeyboardInterrupt:
        print(f"\nstopped during the evaluation; evaluate with: {_advice(folder, '--eval')}",
              flush=True)
        raise
    return 0


def run_evaluation(folder, state):
    """Fit BC on the run's demonstrations, evaluate Expert, AILRS (the checkpoint's theta) and
    BC on held-out episodes, print and write the comparison (results.json, the figures)."""
    from expert import Expert
    config, observations, actions, _ = state.run
    env = make_highway(config)
    expert = Expert.for_env(env)
    bc_policy = LinearPolicy(*fit_bc(observations, actions, env.action_space.n,
                                     steps=config.bc_steps))
    started = time.perf_counter()
    # Every policy on the same episodes (env seeds EVAL_SEED_BASE + i): the claims are paired.
    per_policy = {name: evaluate(env, policy, expert, config.eval_episodes) for name, policy in
                  (("expert", expert), ("ailrs", state.policy()), ("bc", bc_policy))}
    results = {"iteration": state.iteration, "iters": config.iters,
               "finished": state.iteration >= config.iters, "seed": config.seed,
               "eval_episodes": config.eval_episodes, "policies": summarize_results(per_policy),
               "claims": judge_claims(per_policy)}
    print(f"\nevaluation: {config.eval_episodes} held-out episodes per policy, the same for "
          f"each ({time.perf_counter() - started:.1f} s), mean [95 % interval] over the "
          f"episodes; AILRS's θ after {state.iteration} of {config.iters} iterations"
          + ("" if results["finished"] else " (training did not finish)") + "\n")
    print(format_results(results))
    _write(folder, "results.json", json.dumps(results, indent=2) + "\n")
    figures = plot_results(results["policies"], state.history, folder, read_curve(state.history))
    print(f"\nwrote {os.path.join(folder, 'results.json')}"
          + (f" and {', '.join(figures)}" if figures else ""))
    return results


def evaluate_run(folder):
    """--eval DIR: the comparison again, from DIR's checkpoint alone."""
    with run_folder(folder):
        run_evaluation(folder, load_run(folder))
    return 0


def watch(folder, fps):
    """--watch DIR: the checkpoint's policy drives one held-out episode in the terminal."""
    from highway import play
    state = load_run(folder)
    play(make_highway(state.run[0], render_mode="ansi"), state.policy().act,
         seed=EVAL_SEED_BASE, fps=fps, label="ailrs")
    return 0


# ---------------------------------------------------------------------------------------------
# The command line: its arguments checked where they enter, one line and exit 2 if bad
# ---------------------------------------------------------------------------------------------

def _path(text):
    """An argparse type for a path: any text but an empty one (an unset $RUN, say)."""
    import argparse
    if not text:
        raise argparse.ArgumentTypeError("an empty path; give a file or folder name")
    return text


def _parser():
    from highway import OneLineParser, frames_per_second
    parser = OneLineParser(prog="ailrs.py", description="AILRS (Shin & Kim 2019) on the highway: "
                           "demonstrations, training, BC baseline, the paper's comparison.")
    for field in dataclasses.fields(Config):
        numeric = rule(field.name)
        parser.add_argument("--" + field.name.replace("_", "-"), type=numeric or str,
                            choices=None if numeric else field.metadata["allowed"],
                            metavar=field.name.upper(), help=f"{field.metadata['doc']} (default "
                            f"{field.default}" + (f"; {numeric.allowed})" if numeric else ")"))
    for flag, metavar, text in (("--demos", "PATH", "reuse these demonstrations (.npz)"),
                                ("--out", "DIR", "run folder, new or empty (default "
                                                 "runs/<time>-seed<seed>)"),
                                ("--resume", "DIR", "continue the run in DIR"),
                                ("--eval", "DIR", "re-evaluate the saved policy in DIR"),
                                ("--watch", "DIR", "watch the saved policy in DIR drive")):
        parser.add_argument(flag, metavar=metavar, type=_path, help=text)
    parser.add_argument("--fps", type=frames_per_second, help="frames a second for --watch "
                        "(default 8; 0: no pause; else 0.1 to 1000)")
    return parser


def _main(argv):
    parser = _parser()
    args = parser.parse_args(argv)
    given = {f: getattr(args, f) for f in FIELDS if getattr(args, f) is not None}
    modes = [m for m in ("resume", "eval", "watch") if getattr(args, m) is not None]
    try:
        if len(modes) > 1:
            raise ValueError(f"use one of --resume, --eval, --watch, not {len(modes)}")
        mode = modes[0] if modes else None
        if mode in ("eval", "watch") and (given or args.out or args.demos):
            raise ValueError(f"--{mode} uses the run's own settings; give no others")
        if mode == "resume" and (args.out or args.demos):
            raise ValueError("--resume continues the run in its own folder, on its own "
                             "demonstrations; give no --out or --demos")
        if args.fps is not None and mode != "watch":
            raise ValueError("--fps is for --watch alone")
        if mode == "watch":
            return watch(args.watch, 8.0 if args.fps is None else args.fps)
        if mode == "eval":
            return evaluate_run(args.eval)
        return resume(args.resume, given) if mode else new_run(given, args.out, args.demos)
    except ValueError as error:
        parser.exit(2, f"ailrs.py: error: {error}\n")
    except RuntimeError as error:   # training could not go on (see experiment)
        parser.exit(1, f"ailrs.py: error: {error}\n")
    except MemoryError as error:    # recording, fitting BC, evaluating
        parser.exit(1, f"ailrs.py: error: out of memory{f' ({error})' if str(error) else ''}\n")


def main(argv=None):
    """`python ailrs.py`; exit codes: 0 done, 1 the file system or training failed, 2 a bad
    argument or file, 130 Ctrl-C, 143 SIGTERM (each with one line on stderr)."""
    from highway import run_command_line
    return run_command_line("ailrs.py", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
