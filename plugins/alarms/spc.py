"""SPC charts as alarm rules for flight-cycle series: EWMA, CUSUM, Shewhart."""

from loopwatch.hookspecs import hookimpl


@hookimpl
def loopwatch_register_stages():
    return []
