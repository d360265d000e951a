"""``loopwatch.__version__``, in a leaf module: a module that needs the version imports it
from here, not from the package (whose ``__init__`` imports the whole Python API: an
import cycle through every module that stamps the version into a file)."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("loopwatch")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"
