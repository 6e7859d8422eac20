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
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

DEFAULT_CHUNK = 100_000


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


class SortedRecords:
    """Records sorted by `key(record) + [canonical JSON]` (a total order, so equal inputs in any
    order give equal outputs); iterable several times. Records must be JSON-native."""

    def __init__(self, directory: Path, in_memory: list | None, path: Path | None, count: int):
        self._dir = directory
        self._items = in_memory
        self._path = path
        self.count = count

    def __iter__(self) -> Iterator[Any]:
        if self._items is not None:
            yield from self._items
            return
        with open(self._path, encoding="utf-8") as fh:
            for line in fh:
                yield json.loads(line)


@contextmanager
def sorted_records(
    records: Iterable[Any], key: Callable[[Any], list], chunk_size: int = DEFAULT_CHUNK
) -> Iterator[SortedRecords]:
    with tempfile.TemporaryDirectory(prefix="crowdset-sort-") as tmp:
        tmpdir = Path(tmp)
        chunk: list[tuple[list, str]] = []
        spills: list[Path] = []
        count = 0

        def spill() -> None:
            chunk.sort()
            path = tmpdir / f"chunk{len(spills):05d}.jsonl"
            with open(path, "w", encoding="utf-8") as fh:
                for k, line in chunk:
                    fh.write(json.dumps([k, line]) + "\n")
            spills.append(path)
            chunk.clear()

        for record in records:
            line = dumps(record)
            # The record goes through JSON once so that what is sorted is what will be read back.
            chunk.append((key(json.loads(line)) + [line], line))
            count += 1
            if len(chunk) >= chunk_size:
                spill()
        if not spills:
            chunk.sort()
            yield SortedRecords(tmpdir, [json.loads(line) for _, line in chunk], None, count)
            return
        if chunk:
            spill()

        def read(path: Path) -> Iterator[tuple[list, str]]:
            with open(path, encoding="utf-8") as fh:
                for row in fh:
                    k, line = json.loads(row)
                    yield k, line

        merged = tmpdir / "merged.jsonl"
        with open(merged, "w", encoding="utf-8") as out:
            for _, line in heapq.merge(*(read(p) for p in spills)):
                out.write(line + "\n")
        for p in spills:
            p.unlink()
        yield SortedRecords(tmpdir, None, merged, count)


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
