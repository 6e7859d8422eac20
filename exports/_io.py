"""Deterministic, streaming JSON writing and a bounded-memory sort.

Dataset files must be byte-identical for the same inputs, yet a 10^6-vote export must not need
every record in memory: records are sorted in chunks spilled to temporary files and merged, and
arrays are written one record per line as they come.
"""
from __future__ import annotations

import hashlib
import heapq
import json
import os
import pickle
import re
import tempfile
from contextlib import contextmanager
from operator import itemgetter
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Iterable, Iterator, cast

DEFAULT_CHUNK = 100_000  # records per sort chunk at most
DEFAULT_CHUNK_BYTES = 32 << 20  # estimated bytes per sort chunk at most
ITEM_OVERHEAD = 400  # bytes a sorted item costs in memory besides its text (tuples, key, headers)
SPILL_BATCH = 1_000  # items per pickle in a spill file at most
SPILL_BATCH_BYTES = 256 << 10  # estimated bytes per pickle in a spill file at most


_orjson: ModuleType | None
try:
    import orjson as _orjson
except ImportError:  # pragma: no cover - orjson is a pinned dependency
    _orjson = None
_LONG_DIGITS = re.compile(r"\d{19}").search  # an integer orjson might read as a float (past 64 bits)


def loads(text: str | bytes) -> Any:
    """`json.loads(text)`, through orjson where that gives the same value (about twice as fast on
    answers): orjson refuses NaN and lone surrogates, and reads integers past 64 bits as floats, so
    a text it refuses or with a long run of digits goes to `json.loads`."""
    if _orjson is not None and not _LONG_DIGITS(
            text if type(text) is str else cast(bytes, text).decode("utf-8", "replace")):
        try:
            return _orjson.loads(text)
        except _orjson.JSONDecodeError:
            pass
    return json.loads(text)


def dumps(value: Any) -> str:
    """Canonical JSON: sorted keys, no NaN/Infinity, UTF-8 text."""
    return json.dumps(value, sort_keys=True, ensure_ascii=False, allow_nan=False, separators=(", ", ": "))


class Stream:
    """Marks a value of `write_json` as an array to be written record by record."""

    def __init__(self, records: Iterable[Any]):
        self.records = records


def _write_value(fh, value: Any) -> None:
    if isinstance(value, Stream):
        fh.write("[")
        first = True
        for record in value.records:
            fh.write("\n" if first else ",\n")
            fh.write(dumps(record))
            first = False
        fh.write("\n]" if not first else "]")
    elif isinstance(value, dict) and any(isinstance(v, (Stream, dict)) for v in value.values()):
        fh.write("{")
        for i, key in enumerate(sorted(value)):
            fh.write(", " if i else "")
            fh.write(json.dumps(str(key), ensure_ascii=False) + ": ")
            _write_value(fh, value[key])
        fh.write("}")
    else:
        fh.write(dumps(value))


def write_json(path: Path, value: Any) -> None:
    """Write `value` (dicts, plain values, `Stream`s of records) atomically: a failure half-way
    (a bad record) leaves no half-written file behind."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            _write_value(fh, value)
            fh.write("\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def sort_tag(value: Any) -> list:
    """A JSON-round-trippable sort key element that orders None < numbers < strings."""
    if value is None:
        return [0, 0]
    if isinstance(value, bool):
        return [1, int(value)]
    if isinstance(value, (int, float)):
        return [1, value]
    return [2, str(value)]


class SortedItems:
    """Items in key order (`item[0]`), from memory or merged lazily from the spilled chunks;
    iterable several times while the context is open."""

    def __init__(self, in_memory: list | None, spills: list[Path], count: int):
        self._items = in_memory
        self._spills = spills
        self.count = count

    def __iter__(self) -> Iterator[tuple]:
        if self._items is not None:
            return iter(self._items)
        return heapq.merge(*(_read_spill(p) for p in self._spills), key=itemgetter(0))


def _read_spill(path: Path) -> Iterator[tuple]:
    with open(path, "rb") as fh:
        while True:
            try:
                batch = pickle.load(fh)
            except EOFError:
                return
            yield from batch


@contextmanager
def sorted_items(
    items: Iterable[tuple], chunk_size: int | None = DEFAULT_CHUNK, chunk_bytes: int = DEFAULT_CHUNK_BYTES
) -> Iterator[SortedItems]:
    """Sort `(key, text, ...)` tuples by key with bounded memory: a chunk is spilled once it holds
    `chunk_size` items or its estimated size (`len(text)` plus a fixed overhead per item) reaches
    `chunk_bytes`, so that a few large records (whole images) cost as much as many small ones."""
    with tempfile.TemporaryDirectory(prefix="crowdset-sort-") as tmp:
        tmpdir = Path(tmp)
        chunk: list[tuple] = []
        spills: list[Path] = []
        count = size = 0
        limit = chunk_size if chunk_size is not None else -1
        by_key = itemgetter(0)

        def spill() -> None:
            chunk.sort(key=by_key)
            path = tmpdir / f"chunk{len(spills):05d}.pickle"
            with open(path, "wb") as fh:
                # One dump per small batch: a single Pickler would memoise (keep) every item of the
                # chunk, and the merge holds one batch of every spill at a time.
                batch: list[tuple] = []
                batch_size = 0
                for item in chunk:
                    batch.append(item)
                    batch_size += len(item[1]) + ITEM_OVERHEAD
                    if batch_size >= SPILL_BATCH_BYTES or len(batch) == SPILL_BATCH:
                        pickle.dump(batch, fh, pickle.HIGHEST_PROTOCOL)
                        batch, batch_size = [], 0
                if batch:
                    pickle.dump(batch, fh, pickle.HIGHEST_PROTOCOL)
            spills.append(path)
            chunk.clear()

        for item in items:
            chunk.append(item)
            count += 1
            size += len(item[1]) + ITEM_OVERHEAD
            if size >= chunk_bytes or len(chunk) == limit:
                spill()
                size = 0
        if not spills:
            chunk.sort(key=by_key)
            yield SortedItems(chunk, [], count)
            return
        if chunk:
            spill()
        yield SortedItems(None, spills, count)


class SortedRecords:
    """Records sorted by `key(record) + [canonical JSON]` (a total order, so equal inputs in any
    order give equal outputs); iterable several times. Records are read back from their canonical
    JSON, so what is sorted (and yielded) is what a JSON file of them holds."""

    def __init__(self, items: SortedItems):
        self._items = items
        self.count = items.count

    def __iter__(self) -> Iterator[Any]:
        loads = json.loads
        for item in self._items:
            yield loads(item[1])


@contextmanager
def sorted_records(
    records: Iterable[Any],
    key: Callable[[Any], list],
    chunk_size: int | None = DEFAULT_CHUNK,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
) -> Iterator[SortedRecords]:
    def keyed() -> Iterator[tuple]:
        loads = json.loads
        for record in records:
            line = dumps(record)
            # The key is computed on the record as read back, so that what is sorted is what is yielded.
            yield (*key(loads(line)), line), line

    with sorted_items(keyed(), chunk_size, chunk_bytes) as items:
        yield SortedRecords(items)


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def sha256_source(path: Path) -> str:
    """A file's sha256, or a folder's: of its files' relative names and sha256s in name order (so it
    does not depend on where the folder lies or on the file system's listing order)."""
    path = Path(path)
    if path.is_file():
        return sha256_file(path)
    digest = hashlib.sha256()
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        digest.update(f"{p.relative_to(path).as_posix()}\0{sha256_file(p)}\n".encode())
    return digest.hexdigest()
