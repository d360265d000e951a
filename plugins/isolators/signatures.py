"""Fault isolation by nearest fault signature."""

from loopwatch.hookspecs import hookimpl


@hookimpl
def loopwatch_register_stages():
    return []
