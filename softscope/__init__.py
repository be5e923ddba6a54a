"""softscope: uncover hidden physical information of soft matter from stereo video.

The thin top-level package: CLI, experiment-file schema and end-to-end pipeline. The
stages live in the top-level packages ``calibration``, ``tracking``, ``fem``,
``inversion`` and ``data_synth``; each is usable on its own from Python.
"""

from __future__ import annotations

from softscope.errors import ComputationError, InputError, SoftscopeError

__version__ = "0.1.0"
__all__ = ["ComputationError", "InputError", "SoftscopeError", "__version__"]
