"""loopwatch: model-based fault detection for actuator control loops.

The core defines the stage interfaces and orchestrates them; algorithms live in
``loopwatch.plugins`` and third-party packages registered through pluggy.
"""

from loopwatch.version import __version__

# The Python API (specs/api.md): one import for calibrate, monitor, simulate, evaluate, fleet.
from loopwatch.api import FittedPipeline, Pipeline, evaluate, fleet, simulate  # noqa: E402
from loopwatch.errors import ConfigError, DataError, LoopwatchError  # noqa: E402

__all__ = ["ConfigError", "DataError", "FittedPipeline", "LoopwatchError", "Pipeline", "__version__", "evaluate",
           "fleet", "simulate"]
