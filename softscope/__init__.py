"""softscope: uncover hidden physical information of soft matter from stereo video.

The thin top-level package: CLI, experiment-file schema and end-to-end pipeline. The
stages live in the top-level packages ``calibration``, ``tracking``, ``fem``,
``inversion`` and ``data_synth``; each is usable on its own from Python.

``softscope.run(experiment, left, right, out)`` is the Python form of ``softscope run``
(returns a :class:`softscope.pipeline.RunResult`); ``softscope.load_run(out)`` opens a
finished run folder.
"""

from __future__ import annotations

from typing import Any

from softscope.errors import ComputationError, InputError, SoftscopeError

__version__ = "0.1.0"
__all__ = ["ComputationError", "InputError", "SoftscopeError", "__version__", "run",
           "load_run"]


def run(experiment: Any, left: Any = None, right: Any = None, out: Any = "softscope-run",
        **options: Any) -> Any:
    """Run the whole pipeline; see :func:`softscope.pipeline.run` for the options."""
    from softscope.pipeline import run as _run

    return _run(experiment, left, right, out, **options)


def load_run(out: Any) -> Any:
    """Open a run folder (:func:`softscope.pipeline.load_run`)."""
    from softscope.pipeline import load_run as _load

    return _load(out)
