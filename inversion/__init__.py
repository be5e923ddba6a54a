"""inversion: parallel random-forest Bayesian optimisation, polish, identifiability.

The forward model is any picklable ``simulate(params: dict) -> ndarray``; ``inversion``
knows nothing of FE internals. Quick start::

    from inversion import Real, Space, Observations, ObservationBlock, optimize
    space = Space([Real("E_b", 1e2, 1e10, log=True, unit="Pa"), Real("C", 0, 50, unit="mm")])
    obs = Observations([ObservationBlock("pins", y_pins, 0.05),
                        ObservationBlock("force", y_force, 1e-3)])
    result = optimize(simulate, space, obs, budget=150, batch_size=10, journal="run.sqlite")
    print(result.summary())

See docs/inversion.md.
"""

from .acquisition import draw_temperatures, expected_improvement, log_mgf, lower_confidence_bound
from .api import Progress, optimize
from .executors import DaskExecutor, Outcome, ProcessExecutor, SerialExecutor, make_executor
from .identifiability import (Combination, Equivalence, FlatDirection, IdentifiabilityReport,
                              ParameterEstimate, analyze)
from .journal import Journal
from .observations import ObservationBlock, Observations, PredictionError
from .optimizer import BayesOptimizer
from .polish import PolishResult, finite_difference_jacobian, polish
from .result import InversionResult
from .space import Categorical, Integer, Real, Space
from .surrogate import RandomForestSurrogate
from .trials import Trial

__all__ = [
    "BayesOptimizer", "Categorical", "Combination", "DaskExecutor", "Equivalence",
    "FlatDirection", "IdentifiabilityReport", "Integer", "InversionResult", "Journal",
    "ObservationBlock", "Observations", "Outcome", "ParameterEstimate", "PolishResult",
    "PredictionError", "ProcessExecutor", "Progress", "RandomForestSurrogate", "Real",
    "SerialExecutor", "Space", "Trial", "analyze", "draw_temperatures", "expected_improvement",
    "finite_difference_jacobian", "log_mgf", "lower_confidence_bound", "make_executor",
    "optimize", "polish",
]
