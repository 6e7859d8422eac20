"""A compact column of variable-length rows (set, multi-label and ranking answers): two flat arrays.

A list per vote costs ~100 B in Python (the list, its pointers, its int objects); `Ragged` keeps
`values` (every row's items, one after the other: int64 when every item is a plain int, else the
items themselves as objects) and `offsets` (int64, row `i` is `values[offsets[i]:offsets[i + 1]]`):
8 B a row and 8 B an integer id. It reads as a sequence of tuples of Python values, so
code written for a list of lists keeps working; models that know it (`SetKofN`) use the arrays.
"""
from __future__ import annotations

import itertools
import operator
from collections.abc import Sequence
from typing import Any, Iterable, Iterator

import numpy as np

_ITER_BLOCK = 4096  # rows turned into Python values at a time when iterating


class Ragged(Sequence):
    """Read-only sequence of `len(offsets) - 1` rows; row `i` is `tuple(values[offsets[i]:offsets[i+1]])`."""

    __slots__ = ("offsets", "values")

    def __init__(self, offsets: np.ndarray, values: np.ndarray):
        offsets = np.asarray(offsets, dtype=np.int64).view()  # views: the caller's arrays keep their flags
        values = values.view() if isinstance(values, np.ndarray) else _array(list(values))
        if offsets.ndim != 1 or len(offsets) == 0 or offsets[0] != 0 or offsets[-1] != len(values) \
                or (offsets[1:] < offsets[:-1]).any():
            raise ValueError("offsets must start at 0, not decrease and end at len(values)")
        if values.ndim != 1:
            raise ValueError(f"values must be one-dimensional, got shape {values.shape}")
        offsets.flags.writeable = False
        values.flags.writeable = False
        self.offsets = offsets
        self.values = values

    @classmethod
    def from_rows(cls, rows: Iterable[Iterable[Any]]) -> "Ragged":
        builder = RaggedBuilder()
        builder.add(list(rows))
        return builder.finish()

    @property
    def lengths(self) -> np.ndarray:
        """Number of items in each row (int64)."""
        return np.diff(self.offsets)

    def row_of_values(self) -> np.ndarray:
        """The row of each value (int64, len(values))."""
        return np.repeat(np.arange(len(self), dtype=np.int64), self.lengths)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i):
        if isinstance(i, slice):
            start, stop, step = i.indices(len(self))
            if step != 1:
                return [self[j] for j in range(start, stop, step)]
            stop = max(start, stop)
            lo = self.offsets[start]
            return Ragged(self.offsets[start:stop + 1] - lo, self.values[lo:self.offsets[stop]])
        i = operator.index(i)
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError("row index out of range")
        return tuple(self.values[self.offsets[i]:self.offsets[i + 1]].tolist())

    def __iter__(self) -> Iterator[tuple]:
        offsets, values = self.offsets, self.values
        for start in range(0, len(self), _ITER_BLOCK):
            bounds = offsets[start:start + _ITER_BLOCK + 1].tolist()
            base = bounds[0]
            block = values[base:bounds[-1]].tolist()
            for lo, hi in zip(bounds, bounds[1:]):
                yield tuple(block[lo - base:hi - base])

    def tolist(self) -> list[list]:
        """The rows as a list of lists of Python values."""
        return [list(row) for row in self]

    def __eq__(self, other) -> bool:
        if isinstance(other, Ragged):
            return bool(np.array_equal(self.offsets, other.offsets)) and self.values.tolist() == other.values.tolist()
        if isinstance(other, Sequence) and not isinstance(other, (str, bytes)):
            return len(self) == len(other) and all(a == tuple(b) for a, b in zip(self, other))
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"Ragged({len(self)} rows, {len(self.values)} {self.values.dtype} values)"


class RaggedBuilder:
    """Fills a `Ragged` batch by batch: `add(rows)` for each batch, then `finish()`.

    The batches' values stay int64 chunks while every item is a plain int (no bool) within int64;
    from the first item that is not, the column's values are objects (the ints as Python ints).
    """

    def __init__(self) -> None:
        self._lengths: list[np.ndarray] = []
        self._chunks: list[np.ndarray] = []
        self._objects = False

    def add(self, rows: list) -> None:
        """Append rows; each must be a sized iterable of items (a list or tuple of ids)."""
        self._lengths.append(np.fromiter(map(len, rows), np.int64, len(rows)))
        flat = list(itertools.chain.from_iterable(rows))
        chunk = None if self._objects else _ints(flat)
        if chunk is None:
            if not self._objects:
                self._chunks = [_objects(c.tolist()) for c in self._chunks]
                self._objects = True
            chunk = _objects(flat)
        self._chunks.append(chunk)

    def finish(self) -> Ragged:
        offsets = np.zeros(sum(map(len, self._lengths)) + 1, dtype=np.int64)
        at = 1
        while self._lengths:  # each batch's lengths are freed once they are offsets
            lengths = self._lengths.pop(0)
            np.cumsum(lengths, out=offsets[at:at + len(lengths)])
            offsets[at:at + len(lengths)] += offsets[at - 1]
            at += len(lengths)
        values = concatenate_chunks(self._chunks, object if self._objects else np.int64)
        return Ragged(offsets, values)


def concatenate_chunks(chunks: list[np.ndarray], dtype) -> np.ndarray:
    """`np.concatenate(chunks)`, emptying the list: the chunks are freed as they are copied, so that
    when columns are finished one after another only one column is ever held twice."""
    if len(chunks) == 1:
        return chunks.pop()
    out = np.empty(sum(map(len, chunks)), dtype=chunks[0].dtype if chunks else dtype)
    at = 0
    while chunks:
        chunk = chunks.pop(0)
        out[at:at + len(chunk)] = chunk
        at += len(chunk)
    return out


def _ints(flat: list) -> np.ndarray | None:
    """The items as int64 when every one is a plain int that fits, else None."""
    if not set(map(type, flat)) <= {int}:
        return None
    try:
        return np.array(flat, dtype=np.int64)
    except OverflowError:
        return None


def _objects(flat: list) -> np.ndarray:
    """An object array of exactly these items (never broadcast: an item may itself be a list)."""
    return np.fromiter(flat, dtype=object, count=len(flat))


def _array(values: list) -> np.ndarray:
    ints = _ints(values)
    return ints if ints is not None else _objects(values)
