"""The finite-difference gradient check every gradient test shares (CS231n's
eval_numerical_gradient, in numpy)."""

import numpy as np


def numerical_gradient(f, x, h=1e-6):
    """Central differences of the scalar function f at array x: an array of x's shape.

    f is called on copies of x with one entry moved by +h and -h; x is not changed.
    """
    x = np.asarray(x, dtype=np.float64)
    grad = np.zeros_like(x)
    for index in np.ndindex(*x.shape):
        plus, minus = x.copy(), x.copy()
        plus[index] += h
        minus[index] -= h
        grad[index] = (f(plus) - f(minus)) / (2 * h)
    return grad


def assert_gradient(analytic, f, x, rtol=1e-5, atol=1e-10):
    """Assert that `analytic` is the gradient of f at x, by central differences."""
    np.testing.assert_allclose(analytic, numerical_gradient(f, x), rtol=rtol, atol=atol)
