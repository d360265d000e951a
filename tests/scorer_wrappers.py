"""Scorer wrappers the record-assembly tests share (importable from any test, as
shared_paths: tests/ is on the path)."""

from __future__ import annotations

from loopwatch.types import Scores


class ListLocals:
    """A scorer's results with ``local`` as a Python list of the same floats: the monitor
    then assembles its records window by window (``Monitor._scored_records_by_window``)."""

    def __init__(self, inner):
        self.inner = inner

    @staticmethod
    def _listed(s):
        return Scores(z=s.z, local=[float(v) for v in s.local], z2=s.z2, dof=s.dof)

    def score(self, e):
        return self._listed(self.inner.score(e))

    def score_many(self, E):
        return [self._listed(s) for s in self.inner.score_many(E)]
