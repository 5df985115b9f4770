"""The plant's per-tick trace, streamed to disk in chunks: a run of any length holds one chunk.

Each tick the node and its bench write one row into the current chunk (``buf[column][i]``);
:meth:`commit` ends the row, and a full chunk is appended to one raw float64 file per column
under ``<rundir>/trace.parts/``. :meth:`close` turns those files into ``trace.npz`` (one
``.npy`` per column, streamed into the zip, never loaded whole) and removes them. Without a
directory the chunks stay in memory (tests and tools: :meth:`arrays`).
"""

from __future__ import annotations

import shutil
import zipfile
from collections.abc import Sequence
from pathlib import Path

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

    def close(self, npz: Path) -> None:
        """Write ``npz`` from the streamed columns (no column is held whole) and clean up."""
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
                    shutil.copyfileobj(src, out, _COPY_BYTES)
        tmp.replace(npz)
        shutil.rmtree(self.dir, ignore_errors=True)
