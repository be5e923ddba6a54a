"""The result of an inversion run."""

from __future__ import annotations

import platform
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .identifiability import IdentifiabilityReport
from .space import Space
from .trials import Trial

__all__ = ["InversionResult", "versions"]


def versions() -> dict[str, str]:
    """Versions of the packages that shape the numbers."""
    import scipy
    import sklearn

    out = {"python": platform.python_version(), "numpy": np.__version__,
           "scipy": scipy.__version__, "scikit-learn": sklearn.__version__}
    try:
        from importlib.metadata import version
        out["softscope"] = version("softscope")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        out["softscope"] = "unknown"
    return out


@dataclass(frozen=True)
class InversionResult:
    """Best parameters, their uncertainty and identifiability, and every trial.

    Attributes
    ----------
    best_params : dict
        Parameter values (physical units) of the best evaluated point. For a parameter whose
        status is not ``"identified"`` this value is one of several equally good ones:
        read :attr:`identifiability` before quoting it.
    best_loss : float
        Chi-square at ``best_params``.
    best_trial_id : int
    sigma : dict
        1-sigma uncertainty in physical units for identified parameters, None otherwise.
    status : dict
        ``name -> "identified" | "lower bound" | "upper bound" | "not identifiable" | ...``.
    identifiability : IdentifiabilityReport or None
        None when no Jacobian could be evaluated (budget, failures).
    trials : tuple of Trial
        Every simulation asked for, with outcome.
    n_evaluations : int
        Simulations run (all phases, this run and resumed ones).
    n_failed : int
    wall_time : float
        Seconds of this run (a resumed run counts from its restart).
    seed : int
    polish_message : str
    versions : dict
    """

    space: Space
    best_params: dict[str, Any]
    best_loss: float
    best_trial_id: int
    sigma: dict[str, float | None]
    status: dict[str, str]
    identifiability: IdentifiabilityReport | None
    trials: tuple[Trial, ...] = field(repr=False)
    n_evaluations: int = 0
    n_failed: int = 0
    wall_time: float = 0.0
    seed: int = 0
    polish_message: str = ""
    evaluations_by_phase: dict[str, int] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=versions)

    def better_trial(self) -> Trial | None:
        """An evaluated trial that fits better than the reported optimum (a flat-direction
        scan can find one when the polish stopped short of the minimum), or None."""
        ok = [t for t in self.trials if t.status == "ok" and t.loss is not None]
        if not ok:
            return None
        t = min(ok, key=lambda t: (t.loss, t.trial_id))
        # below the reported chi2 by more than round-off and by more than 0.1 (a tenth of
        # the 1-sigma rise): a real miss, not numerical noise at a converged minimum
        if t.loss < self.best_loss - max(0.1, 1e-9 * abs(self.best_loss)):
            return t
        return None

    def summary(self) -> str:
        """Human-readable report: never shows an unidentifiable parameter as measured."""
        lines = [f"best chi2 {self.best_loss:.6g} after {self.n_evaluations} simulations "
                 f"({', '.join(f'{k} {v}' for k, v in self.evaluations_by_phase.items())}; "
                 f"{self.n_failed} failed), {self.wall_time:.1f} s, seed {self.seed}"]
        if self.polish_message:
            lines.append(f"polish: {self.polish_message}")
        if self.identifiability is not None:
            lines.append(self.identifiability.summary())
            bt = self.better_trial()
            if bt is not None:
                at = ", ".join(f"{k} = {v:.5g}" if isinstance(v, float) else f"{k} = {v}"
                               for k, v in bt.params.items())
                lines.append(f"note: not converged: a {bt.phase} simulation fits better "
                             f"(chi2 {bt.loss:.6g}, {self.best_loss - bt.loss:.4g} lower) at "
                             f"{at}; the values above are where the polish stopped, and the "
                             "parameters that differ there are not pinned down (a larger "
                             "budget, with --resume, continues)")
        else:
            lines.append("identifiability not assessed (no Jacobian at the optimum): values "
                         "below are best-fit points, not measurements")
            for k, v in self.best_params.items():
                lines.append(f"  {k} = {v}  not assessed")
        return "\n".join(lines)

    def to_dict(self, trials: bool = True) -> dict:
        """JSON-serialisable dict (for result.json)."""
        d = {
            "best_params": {k: (v.item() if hasattr(v, "item") else v)
                            for k, v in self.best_params.items()},
            "best_loss": self.best_loss, "best_trial_id": self.best_trial_id,
            "sigma": self.sigma, "status": self.status,
            "identifiability": None if self.identifiability is None
            else self.identifiability.to_dict(),
            "n_evaluations": self.n_evaluations, "n_failed": self.n_failed,
            "evaluations_by_phase": self.evaluations_by_phase,
            "wall_time": self.wall_time, "seed": self.seed,
            "polish_message": self.polish_message, "versions": self.versions,
            "better_trial": None if (bt := self.better_trial()) is None else
            {"trial_id": bt.trial_id, "phase": bt.phase, "loss": bt.loss,
             "params": {k: (v.item() if hasattr(v, "item") else v)
                        for k, v in bt.params.items()}},
            "space": self.space.to_dict(), "summary": self.summary(),
        }
        if trials:
            d["trials"] = [t.to_dict() for t in self.trials]
        return d
