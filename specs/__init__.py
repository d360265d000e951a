"""The written specification, shipped inside the package (``loopwatch.specs``) so that the
CLI's ``demo`` and ``reproduce`` find the bundled configs and scenarios wherever
loopwatch is installed."""
