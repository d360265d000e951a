"""The window records of one feed as columns (``Monitor.feed_block``), dicts on demand.

``Monitor.feed`` returns a list of record dicts (one per window, every key of
``loopwatch.monitor.record_columns`` in that order). Building those dicts, and taking
them apart again in the sinks that write the Arrow records table, the CSV text, the
summary and the coverage, was most of those stages' time (~1.2 µs a record to build,
~1.5 to take apart). ``Monitor.feed_block`` returns the same records as a
``RecordBlock``: the scored windows of a block as columns (numpy arrays, lists, one
value for a column constant over the block), the few skip records as dicts, in window
order. A sink reads columns (``column``: the Python values the dicts would hold;
``array``: a float column as float64); ``records()`` builds the dicts, once, the same
keys in the same order and the same values as ``Monitor.feed``'s (it is what ``feed``
returns).

A block is read-only: its columns and dicts are not to be altered (the dicts of
``records()`` are built once and shared by every caller, as ``feed``'s were shared by
a session's sinks; a change to them is not seen by ``column``).
"""

from __future__ import annotations

from itertools import chain
from operator import itemgetter
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["RecordBlock"]


class Const:
    """A column holding one value on every row of a ``Rows`` part."""

    __slots__ = ("value",)

    def __init__(self, value: Any):
        self.value = value


class Rows:
    """Consecutive windows' records as columns (the monitor's scored windows of one
    block): ``columns[key]`` is a numpy array (its ``tolist`` the record values), a list
    of the values, or a ``Const``; ``first`` the index of the first window in the feed."""

    __slots__ = ("first", "n", "columns")

    def __init__(self, first: int, n: int, columns: dict[str, Any]):
        self.first, self.n, self.columns = first, n, columns

    def column(self, key: str) -> list[Any]:
        col = self.columns[key]
        if type(col) is Const:
            return [col.value] * self.n
        return col.tolist() if isinstance(col, np.ndarray) else list(col)

    def array(self, key: str) -> np.ndarray:
        col = self.columns[key]
        if type(col) is Const:
            return np.full(self.n, col.value, dtype=float)
        return np.asarray(col, dtype=float)

    def dicts(self) -> list[dict[str, Any]]:
        """The records: copies of one template (every key in order, the constants set),
        filled column by column (setting a key keeps its place; copying a dict of the
        final size, then setting, is ~2x cheaper than ``dict(zip(keys, row))``)."""
        cols = self.columns
        template = {k: (c.value if type(c) is Const else None) for k, c in cols.items()}
        copy_template = template.copy
        recs = [copy_template() for _ in range(self.n)]
        for key, col in cols.items():
            if type(col) is not Const:
                for rec, v in zip(recs, col.tolist() if isinstance(col, np.ndarray) else col):
                    rec[key] = v
        return recs

    def row(self, i: int) -> dict[str, Any]:
        """Record i of the part (the same dict ``dicts()[i]`` is equal to)."""
        out = {}
        for key, col in self.columns.items():
            if type(col) is Const:
                out[key] = col.value
            else:
                v = col[i]
                out[key] = v.item() if isinstance(col, np.ndarray) else v
        return out


class RecordBlock(Sequence):
    """The records of one feed, in window order (module docstring). ``parts``: lists of
    record dicts and ``Rows``, in order; ``keys``: a record's keys in order."""

    def __init__(self, keys: Sequence[str], parts: Sequence[Any] = ()):
        self.keys = tuple(keys)
        self.parts = [p for p in parts if (p.n if type(p) is Rows else len(p))]
        self._n = sum(p.n if type(p) is Rows else len(p) for p in self.parts)
        self._records: list[dict[str, Any]] | None = None
        self._dict_columns: dict[int, dict[str, tuple[Any, ...]]] = {}  # a dict part's columns, by position

    @classmethod
    def of(cls, records: Sequence[dict[str, Any]], keys: Sequence[str] = ()) -> "RecordBlock":
        """A block of record dicts (no columns): ``records()`` is ``records`` itself."""
        block = cls(keys, [list(records)] if len(records) else [])
        block._records = records if isinstance(records, list) else list(records)
        return block

    @classmethod
    def joined(cls, blocks: Sequence["RecordBlock"]) -> "RecordBlock":
        """One block of the records of ``blocks`` (of the same keys), in order: their parts
        end to end (a single block is returned as it is)."""
        if len(blocks) == 1:
            return blocks[0]
        return cls(blocks[0].keys, [p for b in blocks for p in b.parts])

    @property
    def has_columns(self) -> bool:
        """Some records are held as columns (else the block is its dicts, ``records()``)."""
        return any(type(p) is Rows for p in self.parts)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):  # type: ignore[override]
        return self.records()[i]

    def __iter__(self):
        return iter(self.records())

    def records(self) -> list[dict[str, Any]]:
        """The record dicts (built once): the same keys, order and values as ``Monitor.feed``'s."""
        if self._records is None:
            parts = self.parts
            if len(parts) == 1:
                p = parts[0]
                self._records = p.dicts() if type(p) is Rows else p
            else:
                self._records = list(chain.from_iterable(p.dicts() if type(p) is Rows else p for p in parts))
        return self._records

    def part_values(self, i: int, key: str) -> Sequence[Any]:
        """The values of ``key`` in dict part ``i`` (the part's dicts taken apart once, by
        ``itemgetter`` over every key when each dict has them all, as the monitor's do)."""
        cols = self._dict_columns.get(i)
        if cols is None:
            part = self.parts[i]
            keys = self.keys
            try:
                rows = list(map(itemgetter(*keys), part)) if len(keys) > 1 else None
            except KeyError:
                rows = None
            cols = dict(zip(keys, zip(*rows))) if rows is not None else {}
            self._dict_columns[i] = cols
        values = cols.get(key)
        return list(map(itemgetter(key), self.parts[i])) if values is None else values

    def part_column(self, i: int, key: str) -> Sequence[Any]:
        """The values of ``key`` in part ``i``, whichever its kind (columns or dicts)."""
        p = self.parts[i]
        return p.column(key) if type(p) is Rows else self.part_values(i, key)

    def column(self, key: str) -> list[Any]:
        """Every record's value of ``key`` (a record without it: KeyError), in order: the
        Python values ``[r[key] for r in records()]`` holds."""
        if len(self.parts) == 1:
            return list(self.part_column(0, key))
        return list(chain.from_iterable(self.part_column(i, key) for i in range(len(self.parts))))

    def distinct(self, key: str) -> set[Any]:
        """``set(column(key))`` without the list: a constant column of a part is one value."""
        out: set[Any] = set()
        for i, p in enumerate(self.parts):
            col = p.columns[key] if type(p) is Rows else None
            if type(col) is Const:
                out.add(col.value)
            else:
                out.update(self.part_column(i, key))
        return out

    def array(self, key: str) -> np.ndarray:
        """A number column as float64: ``np.array(column(key), dtype=float)``, without the lists."""
        parts = self.parts
        if not parts:
            return np.empty(0)
        pieces = [p.array(key) if type(p) is Rows else np.array(self.part_values(i, key), dtype=float)
                  for i, p in enumerate(parts)]
        return pieces[0] if len(pieces) == 1 else np.concatenate(pieces)

    def constant(self, key: str) -> tuple[bool, Any]:
        """(True, value) when the block is one part of columns in which ``key`` is one value; else (False, None)."""
        if len(self.parts) == 1 and type(self.parts[0]) is Rows:
            col = self.parts[0].columns[key]
            if type(col) is Const:
                return True, col.value
        return False, None

    def record(self, i: int) -> dict[str, Any]:
        """Record i (equal to ``records()[i]``; built alone while the dicts are not)."""
        if self._records is not None:
            return self._records[i]
        if i < 0:
            i += self._n
        for p in self.parts:
            n = p.n if type(p) is Rows else len(p)
            if i < n:
                return p.row(i) if type(p) is Rows else p[i]
            i -= n
        raise IndexError("record index out of range")
