"""Acquisition functions (to be maximised) for minimisation, vectorised over candidates.

All take the surrogate mean ``mu`` and spread ``sd`` (arrays ``(m,)``) of the normalised
target (0 = best seen, 1 = worst seen) and the plug-in ``fmin`` (the best seen, 0).

MGF (Wang, van Stein, Emmerich, Baeck, "A new acquisition function for Bayesian
optimization based on the moment-generating function", SMC 2017; the ``MGFI`` criterion of
wangronin/MIP-EGO, mipego/InfillCriteria.py): the moment-generating function of the
improvement ``I = max(fmin - Y, 0)``, ``Y ~ N(mu, sd^2)``, at temperature ``t``::

    M(t) = Phi(beta') * exp(t (fmin - mu - 1) + t^2 sd^2 / 2),
    beta' = (fmin - (mu - t sd^2)) / sd

(the constant ``-1`` in the exponent is MIP-EGO's scaling). Large ``t`` rewards spread
(exploration), small ``t`` approaches probability of improvement (exploitation). We return
``log M(t)`` (same argmax, no overflow) using ``log Phi`` from scipy.

For a batch of ``q`` points MIP-EGO's ``ParallelBO`` draws ``q`` temperatures lognormally
around ``t``: ``t_i = exp(ln t + 0.5 N(0, 1))`` (mipego/BayesOpt.py), and maximises one
criterion per temperature; :func:`draw_temperatures` does the same from a given generator.
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_ndtr, ndtr

__all__ = ["log_mgf", "expected_improvement", "lower_confidence_bound", "draw_temperatures",
           "ACQUISITIONS"]

ACQUISITIONS = ("mgf", "ei", "lcb")

_SQRT_2PI = np.sqrt(2 * np.pi)


def log_mgf(mu: np.ndarray, sd: np.ndarray, fmin: float, t: float) -> np.ndarray:
    """``log`` of MIP-EGO's MGF of the improvement at temperature ``t`` (maximise)."""
    mu = np.asarray(mu, dtype=float)
    sd = np.asarray(sd, dtype=float)
    beta = (fmin - mu + t * sd**2) / sd
    return log_ndtr(beta) + t * (fmin - mu - 1.0) + 0.5 * t**2 * sd**2


def expected_improvement(mu: np.ndarray, sd: np.ndarray, fmin: float) -> np.ndarray:
    """Expected improvement ``E[max(fmin - Y, 0)]`` (maximise)."""
    mu = np.asarray(mu, dtype=float)
    sd = np.asarray(sd, dtype=float)
    u = (fmin - mu) / sd
    return (fmin - mu) * ndtr(u) + sd * np.exp(-0.5 * u**2) / _SQRT_2PI


def lower_confidence_bound(mu: np.ndarray, sd: np.ndarray, kappa: float) -> np.ndarray:
    """Negated lower confidence bound ``-(mu - kappa sd)`` (maximise)."""
    return -(np.asarray(mu, dtype=float) - kappa * np.asarray(sd, dtype=float))


def draw_temperatures(t: float, q: int, rng: np.random.Generator,
                      spread: float = 0.5) -> np.ndarray:
    """``q`` lognormal draws ``exp(ln t + spread N(0,1))`` (MIP-EGO: spread 0.5)."""
    return np.exp(np.log(t) + spread * rng.standard_normal(q))
