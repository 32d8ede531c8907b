"""Behaviour cloning (BC): the baseline the paper compares AILRS with.

BC reads the expert's demonstrations as a labelled data set, state -> action, and fits a
classifier to it. To compare policy class with policy class, the classifier here is the one
AILRS trains: a linear map on the normalised state,

    scores(s) = theta @ diag(sigma) ** -1/2 @ (s - mu),    action = argmax(scores),

with theta (p, n) for p actions and n state coordinates, mu the mean and sigma the variance
(the diagonal of Sigma, stored as a vector) of the demonstration states. Fitting theta is
multinomial logistic regression (softmax cross-entropy), its gradient written out by hand and
minimised by plain full-batch gradient descent.

This module also owns the state normalisation both methods share (`normalization_scale`,
`normalize`), so that `ailrs.py` imports it from here; nothing here imports `ailrs.py`.

Only numpy is needed. `fit_bc` hands back (theta, mu, sigma) in exactly the form
`ailrs.LinearPolicy(theta, mu, sigma)` takes.
"""

import numpy as np

# Coordinates whose variance is below this floor are zeroed by the normalisation instead of
# being divided by a number close to zero (what ARS's filter does too). A coordinate that never
# varied carries no information, and dividing by sqrt(1e-12) would blow any noise up.
VAR_FLOOR = 1e-8


# ---------------------------------------------------------------------------------------------
# The normalisation shared with ailrs.py: s_hat = diag(sigma) ** -1/2 (s - mu)
# ---------------------------------------------------------------------------------------------

def normalization_scale(sigma):
    """Per-coordinate factor diag(sigma) ** -1/2 of the normalisation, with low variances zeroed.

    Args:
        sigma: array (n,), the variance of every state coordinate (the diagonal of Sigma).
            Must be finite and >= 0.

    Returns:
        array (n,) float64: 1 / sqrt(sigma) where sigma >= VAR_FLOOR, else 0. A zero factor
        makes that coordinate of the normalised state 0, whatever the state.
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    if sigma.ndim != 1:
        raise ValueError(f"sigma must be a vector of variances, shape (n,); "
                         f"got shape {sigma.shape}")
    if not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
        raise ValueError("sigma (variances) must be finite and >= 0")
    scale = np.zeros_like(sigma)
    usable = sigma >= VAR_FLOOR
    scale[usable] = 1.0 / np.sqrt(sigma[usable])
    return scale


def normalize(states, mu, sigma):
    """Normalise states: s_hat = diag(sigma) ** -1/2 (s - mu), low-variance coordinates zeroed.

    Args:
        states: array (m, n) of states, one a row (or a single state, shape (n,)).
        mu: array (n,), the mean state.
        sigma: array (n,), the variance of every coordinate (see `normalization_scale`).

    Returns:
        array of the shape of `states`, float64.
    """
    states = np.asarray(states, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    scale = normalization_scale(sigma)
    if mu.shape != scale.shape:
        raise ValueError(f"mu must have shape {scale.shape} like sigma; got {mu.shape}")
    if states.shape[-1:] != mu.shape:
        raise ValueError(f"states must have {mu.shape[0]} coordinates; got shape {states.shape}")
    return (states - mu) * scale


# ---------------------------------------------------------------------------------------------
# Behaviour cloning: softmax regression of the expert's action on the normalised state
# ---------------------------------------------------------------------------------------------

def _check_demonstrations(observations, actions, n_actions):
    """Validate demonstrations; return them as float64 (T, n) and int64 (T,) arrays."""
    if isinstance(n_actions, bool) or not isinstance(n_actions, (int, np.integer)) or n_actions < 1:
        raise ValueError(f"n_actions must be an integer >= 1; got {n_actions!r}")
    observations = np.asarray(observations)
    actions = np.asarray(actions)
    if observations.ndim != 2 or observations.shape[0] < 1 or observations.shape[1] < 1:
        raise ValueError(
            f"observations must be a non-empty 2-D array (T, n); got shape {observations.shape}")
    if not np.issubdtype(observations.dtype, np.number):
        raise ValueError(f"observations must be numbers; got dtype {observations.dtype}")
    observations = observations.astype(np.float64)
    if not np.all(np.isfinite(observations)):
        raise ValueError("observations contain NaN or inf")
    if actions.shape != (observations.shape[0],):
        raise ValueError(
            f"actions must have shape ({observations.shape[0]},), one per observation; "
            f"got {actions.shape}")
    if not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"actions must be integers; got dtype {actions.dtype}")
    if np.any(actions < 0) or np.any(actions >= n_actions):
        raise ValueError(f"actions must lie in [0, {n_actions}); got values "
                         f"from {actions.min()} to {actions.max()}")
    return observations, actions.astype(np.int64)


def _log_softmax(logits):
    """Row-wise log softmax of an (m, p) array, shifted by the row maximum: exp cannot overflow."""
    z = logits - logits.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


def bc_loss_and_grad(theta, states_hat, actions, l2):
    """Mean softmax cross-entropy of theta on normalised states, and its gradient.

    L(theta) = mean_j [ -log softmax(theta s_hat_j)[a_j] ] + l2/2 ||theta||^2

    The gradient by hand: d/dlogits of -log softmax(z)[a] is softmax(z) - onehot(a), and the
    logits are theta @ s_hat, so dL/dtheta = mean_j (softmax_j - onehot_j) s_hat_j^T + l2 theta.

    Args:
        theta: array (p, n).
        states_hat: array (m, n), normalised states.
        actions: int array (m,), the expert's actions.
        l2: weight of the L2 penalty.

    Returns:
        (loss, grad): a float and an array (p, n).
    """
    m = states_hat.shape[0]
    log_probs = _log_softmax(states_hat @ theta.T)                  # (m, p)
    probs = np.exp(log_probs)
    rows = np.arange(m)
    loss = -log_probs[rows, actions].mean() + 0.5 * l2 * np.sum(theta * theta)
    probs[rows, actions] -= 1.0                                     # softmax - onehot
    grad = probs.T @ states_hat / m + l2 * theta
    return float(loss), grad


def fit_bc(observations, actions, n_actions, *, steps=500, lr=None, l2=1e-4):
    """Fit the linear policy to demonstrations by softmax regression (behaviour cloning).

    mu and sigma are the mean and (population) variance of the demonstration states; the states
    are normalised with them (coordinates with variance below VAR_FLOOR become 0), then theta
    minimises the mean cross-entropy plus l2/2 ||theta||^2 by full-batch gradient descent from
    theta = 0. No randomness is involved: the same data give the same theta.

    No bias term: `ailrs.LinearPolicy` has none (scores = theta s_hat), so to compare policy class
    with policy class BC fits none either. The cost: with normalised (zero-mean) states the model
    cannot express a preference for an action that does not depend on the state, e.g. a frequent
    "keep lane".

    Args:
        observations: array (T, n), the expert's states.
        actions: int array (T,), the expert's action in each state, in [0, n_actions).
        n_actions: p, the number of discrete actions.
        steps: number of gradient-descent steps.
        lr: step size. None (default) takes 1/L, with L = 0.5 * the largest eigenvalue of
            S_hat^T S_hat / T + l2 an upper bound on the curvature of the loss (the Hessian of the
            softmax cross-entropy in the logits is at most 1/2): with it gradient descent never
            overshoots, whatever the scale or correlation of the features.
        l2: weight of the L2 penalty on theta, >= 0. A little keeps theta finite on separable
            data, where the plain cross-entropy keeps pushing ||theta|| up.

    Returns:
        (theta, mu, sigma): arrays (p, n), (n,), (n,) float64, ready for
        `ailrs.LinearPolicy(theta, mu, sigma)`.
    """
    observations, actions = _check_demonstrations(observations, actions, n_actions)
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be an integer >= 0; got {steps!r}")
    if not (isinstance(l2, (int, float, np.floating)) and np.isfinite(l2) and l2 >= 0):
        raise ValueError(f"l2 must be a finite number >= 0; got {l2!r}")
    if lr is not None and not (isinstance(lr, (int, float, np.floating)) and np.isfinite(lr)
                               and lr > 0):
        raise ValueError(f"lr must be None or a finite number > 0; got {lr!r}")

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


def bc_accuracy(theta, mu, sigma, observations, actions):
    """Share of the demonstrations on which the linear policy picks the expert's action.

    Args:
        theta, mu, sigma: the policy, as `fit_bc` returns it.
        observations: array (T, n); actions: int array (T,).

    Returns:
        float in [0, 1]. Ties between scores go to the lowest action index (np.argmax).
    """
    scores = normalize(observations, mu, sigma) @ np.asarray(theta, dtype=np.float64).T
    return float(np.mean(np.argmax(scores, axis=1) == np.asarray(actions)))
