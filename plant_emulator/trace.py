"""The plant's per-tick trace, streamed to disk in chunks: a run of any length holds one chunk.

Each tick the node and its bench write one row into the current chunk (``buf[column][i]``);
:meth:`commit` ends the row, and a full chunk is appended to one raw float64 file per column
under ``<rundir>/trace.parts/``. :meth:`close` turns those files into ``trace.npz`` (one
``.npy`` per column, streamed into the zip, never loaded whole) and removes them. Without a
directory the chunks stay in memory (tests and tools: :meth:`arrays`).

Reading it back: :class:`TraceReader` gives ``trace.npz`` as aligned row chunks of the columns
asked for (:meth:`Trace.chunks`), each ``.npy`` member read through the zip a chunk at a time;
:class:`ArrayTrace` gives whole in-memory columns the same way. Code that must run in bounded
memory (the runner's metrics and plot) reads chunks only; ``trace[name]`` (a whole column) is
for tests and tools.
"""

from __future__ import annotations

import contextlib
import shutil
import zipfile
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO

import numpy as np

CHUNK_ROWS = 4096
_COPY_BYTES = 1 << 20


class TraceWriter:
    def __init__(self, columns: Sequence[str], directory: Path | None = None,
                 chunk: int = CHUNK_ROWS) -> None:
        self.columns = tuple(columns)
        self.chunk = chunk
        self.buf = {c: np.zeros(chunk, dtype=np.float64) for c in self.columns}
        self.i = 0  # the row being written, in the chunk
        self.n = 0  # rows committed
        self.dir = directory
        self._held: list[dict[str, np.ndarray]] = []
        self._files = {}
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
            self._files = {c: open(directory / f"{c}.f64", "wb") for c in self.columns}

    def commit(self) -> None:
        """End the current row."""
        self.i += 1
        self.n += 1
        if self.i == self.chunk:
            self._flush()

    def _flush(self) -> None:
        if self.i == 0:
            return
        if self.dir is None:
            self._held.append({c: a[: self.i].copy() for c, a in self.buf.items()})
        else:
            for c, f in self._files.items():
                f.write(self.buf[c][: self.i].tobytes())
        self.i = 0

    def arrays(self) -> dict[str, np.ndarray]:
        """Every committed row, as whole columns (in-memory traces only)."""
        if self.dir is not None:
            raise ValueError("a streamed trace is read from its trace.npz")
        parts = self._held + [{c: a[: self.i].copy() for c, a in self.buf.items()}]
        return {c: np.concatenate([p[c] for p in parts]) for c in self.columns}

    def close(self, npz: Path, alive: Callable[[], None] | None = None) -> None:
        """Write ``npz`` from the streamed columns (no column is held whole) and clean up.
        ``alive`` is called after every block copied: packing an hour's trace (half a GB)
        takes seconds, and a runner takes a plant silent for that long for a stuck one."""
        self._flush()
        if self.dir is None:
            np.savez(npz, **self.arrays())
            return
        for f in self._files.values():
            f.close()
        tmp = npz.with_suffix(".tmp.npz")
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for c in self.columns:
                raw = self.dir / f"{c}.f64"
                with zf.open(f"{c}.npy", "w", force_zip64=True) as out, raw.open("rb") as src:
                    np.lib.format.write_array_header_1_0(
                        out, {"descr": "<f8", "fortran_order": False, "shape": (self.n,)})
                    while block := src.read(_COPY_BYTES):
                        out.write(block)
                        if alive is not None:
                            alive()
        tmp.replace(npz)
        shutil.rmtree(self.dir, ignore_errors=True)


class Trace(ABC):
    """A per-tick trace: ``columns`` (names), ``len()`` rows, aligned row chunks."""

    columns: tuple[str, ...]

    @abstractmethod
    def __len__(self) -> int:
        """Rows (ticks)."""

    @abstractmethod
    def __getitem__(self, name: str) -> np.ndarray:
        """One whole column (tests and tools; bounded-memory code reads :meth:`chunks`)."""

    @abstractmethod
    def chunks(self, columns: Sequence[str],
               rows: int = CHUNK_ROWS) -> Iterator[dict[str, np.ndarray]]:
        """``{name: rows_chunk}`` for ``columns``, ``rows`` rows at a time (the last one
        shorter); raises KeyError naming a column the trace lacks."""

    def __contains__(self, name: object) -> bool:
        return name in self.columns

    def _known(self, columns: Sequence[str]) -> tuple[str, ...]:
        missing = [c for c in columns if c not in self.columns]
        if missing:
            raise KeyError(missing[0])
        return tuple(columns)


class ArrayTrace(Trace):
    """Whole in-memory columns (tests, tools, a short trace) behind the chunked interface."""

    def __init__(self, arrays: Mapping[str, np.ndarray]) -> None:
        self._arrays = {c: np.asarray(a) for c, a in arrays.items()}
        self.columns = tuple(self._arrays)
        self._rows = _common_rows({c: a.shape for c, a in self._arrays.items()})

    def __len__(self) -> int:
        return self._rows

    def __getitem__(self, name: str) -> np.ndarray:
        return self._arrays[name]

    def chunks(self, columns: Sequence[str],
               rows: int = CHUNK_ROWS) -> Iterator[dict[str, np.ndarray]]:
        cols = self._known(columns)
        for start in range(0, self._rows, rows):
            yield {c: self._arrays[c][start:start + rows] for c in cols}


class TraceReader(Trace):
    """``trace.npz`` (the writer's, or any ``np.savez`` of 1-D columns) read a chunk at a time:
    each column's ``.npy`` member is opened through the zip, its header parsed, and its data read
    ``rows`` at a time; a run of any length holds one chunk per column asked for. Raises
    ValueError for a file that is not such a trace (torn, other shapes) and OSError if unreadable.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            with zipfile.ZipFile(self.path) as zf:
                self._dtypes: dict[str, np.dtype] = {}
                shapes = {}
                for info in zf.infolist():
                    if info.filename.endswith(".npy"):
                        with zf.open(info) as f:
                            name = info.filename[: -len(".npy")]
                            shapes[name], self._dtypes[name] = _npy_header(f)
        except zipfile.BadZipFile as exc:
            raise ValueError(f"not a zip archive ({exc})") from None
        self.columns = tuple(self._dtypes)
        self._rows = _common_rows(shapes)

    def __len__(self) -> int:
        return self._rows

    def __getitem__(self, name: str) -> np.ndarray:
        with contextlib.closing(self.chunks([name], rows=max(self._rows, 1))) as whole:
            chunk = next(whole, None)
        return np.zeros(0, dtype=self._dtypes[name]) if chunk is None else chunk[name]

    def chunks(self, columns: Sequence[str],
               rows: int = CHUNK_ROWS) -> Iterator[dict[str, np.ndarray]]:
        cols = self._known(columns)
        # One zip handle, one open member per column: the members are read side by side, and
        # a consumer that stops early (the generator closed) closes them all.
        with zipfile.ZipFile(self.path) as zf, contextlib.ExitStack() as stack:
            files = {c: stack.enter_context(zf.open(f"{c}.npy")) for c in cols}
            for f in files.values():
                _npy_header(f)  # leaves the member at its first data byte
            for start in range(0, self._rows, rows):
                k = min(rows, self._rows - start)
                try:
                    chunk = {c: _read_rows(f, self._dtypes[c], k) for c, f in files.items()}
                except zipfile.BadZipFile as exc:  # a CRC that does not match: torn
                    raise ValueError(f"{self.path}: {exc}") from None
                yield chunk


def _npy_header(f: IO[bytes]) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of the ``.npy`` stream ``f``, which is left at its first data byte."""
    version = np.lib.format.read_magic(f)
    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
            else np.lib.format.read_array_header_2_0)
    shape, _fortran_order, dtype = read(f)  # 1-D: the order does not matter
    if dtype.hasobject:
        raise ValueError("a trace column holds objects")
    return shape, dtype


def _read_rows(f: IO[bytes], dtype: np.dtype, rows: int) -> np.ndarray:
    out = np.empty(rows, dtype=dtype)
    got = f.readinto(memoryview(out).cast("B"))
    if got != out.nbytes:
        raise ValueError(f"trace column ends early ({got} of {out.nbytes} bytes)")
    return out


def _common_rows(shapes: Mapping[str, tuple[int, ...]]) -> int:
    """The one row count of 1-D columns of equal length; ValueError naming a bad column."""
    if not shapes:
        return 0
    usual = Counter(shapes.values()).most_common(1)[0][0]  # a bad column is the odd one out
    bad = [c for c, s in shapes.items() if s != usual or len(s) != 1]
    if bad:
        raise ValueError(f"trace columns must be 1-D of equal length; bad: {', '.join(bad)}")
    return usual[0]
