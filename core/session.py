"""One monitoring session: a recording's samples fed to a ``Monitor``, its records handed to sinks.

Every path that monitors a recording (``loopwatch monitor`` and its checkpoints, the API's
``FittedPipeline.monitor`` / ``learn_online``, calibration's score-law refinement, the
evaluate job and its signature learning, ``loopwatch signatures``, the fleet's flights)
is a composition of this module's ``MonitorSession``::

    session = MonitorSession(calibration, "flight-12", chunk=20_000)
    found = Collect()
    session.run(recording, [found])          # found.records: every window record
    session.transitions                      # the transition test's results

The per-window evaluation stays in ``loopwatch.monitor.Monitor``; the session is the loop
around it, in one place:

* a **source** is a stream of sample blocks, each a ``loopwatch.recording.Recording``
  (its times the recording's, its indices its own): a ``Recording`` (one block), a
  DataFrame (read with the calibration's signals, one block), or any iterable of
  Recordings in time order (``loopwatch.streaming`` gives a file's slices:
  ``iter_slices``). Each block is fed in chunks of ``chunk`` samples (default: the block
  whole); the records do not depend on the blocks nor on the chunks (``Monitor``);
* a **sink** (``Sink``) receives, in order: the records of each feed (``on_record_block``:
  a ``loopwatch.record_block.RecordBlock``, the records as columns; by default it hands
  their dicts to ``on_records``, so a sink written for dicts overrides ``on_records``
  only), the end of each block (``on_block``), the state after each feed (``on_feed``: a
  checkpoint) and the end of the recording (``on_end``). On a resumed session the
  blocks fed before the checkpoint are read again but not fed: the sinks see them
  through ``on_replay`` (a sliced coverage needs the block its state refers to).
  The session feeds by ``Monitor.feed_block``: no record dict is built unless a sink
  asks for the dicts (built once per feed, the same list for every sink that asks).

Resuming: ``get_state`` is the monitor's state and the number of samples fed
(``consumed``); a new session given it by ``set_state`` continues the same source from
there, and its records are those an uninterrupted session would have produced after
that point, to the bit (tests/core/test_session.py). A sink with its own memory
(coverage, summaries) saves and restores it itself.
"""

from __future__ import annotations

import sys
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from loopwatch.errors import DataError
from loopwatch.record_block import RecordBlock
from loopwatch.recording import Recording

__all__ = ["Collect", "MonitorSession", "Sink", "learn_online", "monitor_recording", "session_records"]


class Sink:
    """What a session hands its results to. Every hook is optional (these do nothing);
    ``session`` is the running ``MonitorSession`` (its ``monitor``, ``consumed``)."""

    def on_record_block(self, block: RecordBlock, session: "MonitorSession") -> None:
        """The records of one feed as columns (``RecordBlock``: ``column``, ``array``,
        ``records()``; read-only), in window order (possibly none). By default:
        ``on_records(block.records(), session)``. A sink that reads columns overrides
        this one; a sink that reads dicts, ``on_records``."""
        self.on_records(block.records(), session)

    def on_records(self, records: list[dict[str, Any]], session: "MonitorSession") -> None:
        """The records of one feed, in window order (possibly none), as dicts (the list
        ``Monitor.feed`` returns; shared by the feed's sinks: not to be altered)."""

    def on_block(self, block: Recording, session: "MonitorSession") -> None:
        """``block`` has been fed whole (after its last feed's ``on_records``)."""

    def on_replay(self, block: Recording, session: "MonitorSession") -> None:
        """Resuming: ``block`` was fed whole before the checkpoint (nothing is fed now)."""

    def on_feed(self, session: "MonitorSession") -> None:
        """After each feed, once the other hooks of that feed have run: the place of a checkpoint."""

    def on_end(self, session: "MonitorSession") -> None:
        """The source is exhausted: every record has been handed over."""


class Collect(Sink):
    """Keep every record, in order (``records``)."""

    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []

    def on_records(self, records: list[dict[str, Any]], session: "MonitorSession") -> None:
        self.records.extend(records)


class MonitorSession:
    """Monitor one recording: feed a source's blocks to a ``Monitor`` and hand the
    records to sinks (module docstring).

    ``recording``: the name in the records; ``chunk``: samples per ``Monitor.feed``
    (None: each block whole); ``domain_margin``, ``confirm``, ``evidence``: the
    ``Monitor``'s (None: the config's)."""

    def __init__(self, calibration: Any, recording: str = "", *, chunk: int | None = None,
                 domain_margin: float | None = None, confirm: Any = None, evidence: str | None = None):
        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1):
            raise DataError(f"chunk: expected a whole number >= 1, got {chunk!r}")
        self.calibration = calibration
        self.recording = recording
        self.chunk = None if chunk is None else int(chunk)
        from loopwatch.monitor import Monitor

        self.monitor = Monitor(calibration, recording=recording, domain_margin=domain_margin, confirm=confirm,
                               evidence=evidence)
        #: Samples of the source fed so far (a resumed session starts where its state was taken).
        self.consumed = 0
        self._ran = False

    @property
    def transitions(self) -> list[dict[str, Any]]:
        """The transition test's results so far (config ``transition_test``), in order."""
        return self.monitor.transitions

    def get_state(self) -> dict[str, Any]:
        """The monitor's state and the samples consumed (plain values: ``loopwatch.artifact.encode``)."""
        return {"consumed": int(self.consumed), "monitor": self.monitor.get_state()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from ``get_state``'s result (same calibration, same source)."""
        self.monitor.set_state(state["monitor"])
        self.consumed = int(state["consumed"])

    def blocks(self, source: Any) -> Iterator[Recording]:
        """The blocks of ``source`` (module docstring)."""
        if isinstance(source, Recording):
            yield source
            return
        pd = sys.modules.get("pandas")  # not imported: the source is no DataFrame (pandas costs ~0.7 s, ~50 MB)
        if pd is not None and isinstance(source, pd.DataFrame):
            from loopwatch.recording import recording_from_frame

            yield recording_from_frame(source, self.calibration.config.signals, name=self.recording,
                                       source=f"DataFrame {self.recording!r}")
            return
        for block in source:
            if not isinstance(block, Recording):
                raise DataError(f"monitoring source: a block is a {type(block).__name__}, expected a Recording")
            yield block
            del block  # not kept while the source makes the next one

    def run(self, source: Any, sinks: Sequence[Sink] = ()) -> "MonitorSession":
        """Feed ``source`` from sample ``consumed`` on, handing everything to ``sinks``
        (in their order, hook by hook); returns the session. A session runs one source."""
        if self._ran:
            raise RuntimeError("a MonitorSession runs one source; make a new session for another")
        self._ran = True
        monitor, start, first = self.monitor, self.consumed, 0
        for block in self.blocks(source):
            n = len(block)
            if first + n <= start and n:  # fed before the checkpoint this session resumed from
                for sink in sinks:
                    sink.on_replay(block, self)
                first += n
                continue
            step = self.chunk or max(n, 1)
            reg = block.regime_signal
            for a in range(max(0, start - first), n, step):
                b = min(n, a + step)
                new = monitor.feed_block(block.time[a:b], block.y[a:b], block.x[a:b], block.context[a:b],
                                         None if reg is None else reg[a:b])
                self.consumed = first + b
                for sink in sinks:
                    sink.on_record_block(new, self)
                if b == n:
                    for sink in sinks:
                        sink.on_block(block, self)
                for sink in sinks:
                    sink.on_feed(self)
            first += n
            block = reg = new = None  # not kept while the source makes the next block
        for sink in sinks:
            sink.on_end(self)
        return self


def session_records(calibration: Any, source: Any, recording: str = "", chunk: int | None = None,
                    **options: Any) -> tuple[list[dict[str, Any]], MonitorSession]:
    """(every record, the session) of one source: ``MonitorSession(...).run(source, [Collect()])``."""
    found = Collect()
    session = MonitorSession(calibration, recording, chunk=chunk, **options).run(source, [found])
    return found.records, session


def monitor_recording(calibration: Any, recording: Recording, chunk: int | None = None) -> list[dict[str, Any]]:
    """All window records of one recording (refused if sampled differently from the calibration)."""
    from loopwatch.monitor import check_recording

    check_recording(calibration, recording)
    return session_records(calibration, recording, recording.name, chunk=chunk)[0]


def learn_online(calibration: Any, recordings: Iterable[Any], chunk: int | None = None
                 ) -> tuple[Any, list[dict[str, Any]]]:
    """Monitor ``recordings``, one loop's in time order, carrying the score laws learnt
    online from one to the next (``Monitor.learnt_calibration``): (the calibration with
    every law so learnt, the window records). ``loopwatch monitor --save-calibration``."""
    records: list[dict[str, Any]] = []
    for rec in recordings:
        found, session = session_records(calibration, rec, rec.name, chunk=chunk)
        records.extend(found)
        calibration = session.monitor.learnt_calibration() or calibration
    return calibration, records
