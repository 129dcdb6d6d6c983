"""The linear probe of `experiments.probe_room_features`: its softmax regression reaches scipy's optimum of the same
convex objective, finds a linearly coded label on held-out samples, and does no better than the majority class on
labels unrelated to the features."""
import numpy as np
import pytest
from scipy.optimize import minimize

from experiments.probe_room_features import accuracy, fit_softmax, probe

L2 = 1e-2


def _objective(flat, x, y, k):
    w = flat.reshape(x.shape[1] + 1, k)
    z = np.c_[x, np.ones(len(x))] @ w
    z = z - z.max(1, keepdims=True)
    logp = z - np.log(np.exp(z).sum(1, keepdims=True))
    return -logp[np.arange(len(y)), y].mean() + 0.5 * L2 * (w ** 2).sum()


def test_gradient_descent_reaches_the_optimum():
    rng = np.random.default_rng(0)
    x, y, k = rng.normal(size=(200, 5)), rng.integers(0, 3, 200), 3
    w = fit_softmax(x, y, k, l2=L2)
    best = minimize(_objective, np.zeros(6 * k), args=(x, y, k), method="L-BFGS-B", tol=1e-12)
    assert _objective(w.ravel(), x, y, k) == pytest.approx(best.fun, abs=1e-6)


def test_finds_a_linear_code_and_nothing_where_there_is_none():
    rng = np.random.default_rng(1)
    k, d = 4, 16
    centres = rng.normal(size=(k, d)) * 2.0
    sample = lambda n, y: centres[y] + rng.normal(size=(n, d))
    ya, yb = rng.integers(0, k, 400), rng.integers(0, k, 200)
    coded = probe((sample(400, ya), ya), (sample(200, yb), yb), k)
    assert coded["test_acc"] > 0.95 and coded["n_train"] == 400 and sum(coded["counts_test"]) == 200
    noise = probe((rng.normal(size=(400, d)), ya), (rng.normal(size=(200, d)), yb), k)
    assert noise["test_acc"] < noise["majority_test"] + 0.12
    assert accuracy(np.zeros((d + 1, k)), np.zeros((3, d)), np.zeros(3, int)) == 1.0   # ties: class 0
