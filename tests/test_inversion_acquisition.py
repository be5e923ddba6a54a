"""Acquisition functions against direct integration, and MIP-EGO's temperature draws."""

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.stats import norm

from inversion import draw_temperatures, expected_improvement, log_mgf, lower_confidence_bound
from inversion.surrogate import RandomForestSurrogate


@pytest.mark.parametrize("mu, sd, t", [(0.3, 0.2, 1.0), (0.05, 0.1, 3.0), (0.6, 0.3, 0.5)])
def test_mgf_is_the_moment_generating_function_of_the_improvement(mu, sd, t):
    # MIP-EGO's closed form, with its constant exp(-t): E[exp(t I) 1{I > 0}] exp(-t),
    # I = fmin - Y, fmin = 0, Y ~ N(mu, sd^2)
    f = lambda y: np.exp(-t * y) * norm.pdf(y, mu, sd)  # noqa: E731
    direct = quad(f, mu - 12 * sd, 0.0, epsabs=0, epsrel=1e-10)[0] * np.exp(-t)
    closed = np.exp(log_mgf(np.array([mu]), np.array([sd]), 0.0, t))[0]
    assert closed == pytest.approx(direct, rel=1e-7)


def test_expected_improvement_matches_direct_integration():
    direct = quad(lambda y: (0.1 - y) * norm.pdf(y, 0.2, 0.15), -np.inf, 0.1)[0]
    ei = expected_improvement(np.array([0.2]), np.array([0.15]), 0.1)[0]
    assert ei == pytest.approx(direct, rel=1e-7)


def test_mgf_log_form_does_not_overflow_and_orders_like_exploration():
    mu = np.array([0.5, 0.5])
    sd = np.array([0.01, 0.3])
    v = log_mgf(mu, sd, 0.0, 50.0)
    assert np.all(np.isfinite(v)) and v[1] > v[0]          # high t rewards the spread
    assert lower_confidence_bound(mu, sd, 1.0)[1] > lower_confidence_bound(mu, sd, 1.0)[0]


def test_temperatures_are_lognormal_around_t():
    t = draw_temperatures(2.0, 200_000, np.random.default_rng(0))
    assert np.median(t) == pytest.approx(2.0, rel=0.01)
    assert np.std(np.log(t)) == pytest.approx(0.5, rel=0.01)


def test_forest_spread_is_larger_away_from_the_data():
    rng = np.random.default_rng(0)
    X = rng.random((80, 2)) * [1.0, 0.5]                   # data only in the lower half
    y = np.sin(6 * X[:, 0]) + X[:, 1]
    model = RandomForestSurrogate(random_state=0).fit(X, y)
    Xi = rng.random((200, 2)) * [1.0, 0.5]
    mu_in, sd_in = model.predict(Xi)
    _, sd_out = model.predict(rng.random((200, 2)) * [1.0, 0.5] + [0.0, 0.5])
    assert np.sqrt(np.mean((mu_in - (np.sin(6 * Xi[:, 0]) + Xi[:, 1])) ** 2)) < 0.15
    assert np.median(sd_out) > np.median(sd_in)
