"""The project's own error types.

Every failure a user can cause ends in one of these, with a message that names the
file, column, row, key or sample at fault. The CLI turns them into exit code 2 and a
one-line message; anything else is a bug in loopwatch.
"""


class LoopwatchError(Exception):
    """Base of every error a user can cause (bad file, bad config, bad artifact)."""


class ConfigError(LoopwatchError):
    """A configuration or scenario file is invalid; the message starts with the key path."""


class DataError(LoopwatchError):
    """A recording cannot be used as given; the message names file, column and row."""


class ArtifactError(LoopwatchError):
    """A calibration artifact is corrupted, truncated, of a newer schema or mismatched."""


class PluginError(LoopwatchError):
    """Plugins conflict (duplicate names) or a stage name / parameter is unknown."""


class EstimationError(LoopwatchError):
    """A model cannot be estimated from the data given (rank deficiency, too few samples)."""


class ParamError(ValueError):
    """Raised by a stage's ``check_params`` for one bad parameter; the registry adds the key path."""

    def __init__(self, param: str, message: str):
        super().__init__(f"{param}: {message}")
        self.param = param
        self.message = message
