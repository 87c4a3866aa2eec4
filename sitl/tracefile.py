"""Streamed traces: a run's true states written to disk in bounded chunks as it goes.

The format (a folder, ``DIR/trace/``) is plain numpy, opened without this package::

    trace/index.json        {"format": "swarm-trace-chunks", "version": 1, "ids", "n", "m",
                             "dt", "rows", "chunk_rows", "fills", "chunks": [{"file", "k0",
                             "rows"}], "complete", "steps_done"}
    trace/000000.npz        rows k0 .. k0 + rows - 1 of x, x_hat, y0, u, d, d_hat
    trace/000001.npz        ...

Row k is the sample at t_k = k dt (``sitl.simulator.Trace``). A chunk file is written
whole under a temporary name and renamed, then the index is rewritten the same way, so a
process killed at any instant leaves a folder whose index names only complete chunks: a
reader gets the run up to its last chunk. At a clean end the writer folds the chunks into
the one ``DIR/trace.npz`` every consumer already reads (streaming, array by array, so that
too is bounded) and removes the folder. ``load_trace`` reads either.

Memory is one chunk per array (and, while a chunk is being written, the one before it) plus
the metrics' RMS window (``sitl.metrics.MetricsStream``), whatever the run's duration.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import threading
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .metrics import MetricsStream

FORMAT = "swarm-trace-chunks"
FIELDS = ("x", "x_hat", "y0", "u", "d", "d_hat")
# What a row nobody wrote holds (as the in-memory trace always had it): no state is NaN,
# no input and no disturbance are 0.
DEFAULT_FILLS = {"x": np.nan, "x_hat": np.nan, "y0": 0.0, "u": 0.0, "d": 0.0, "d_hat": 0.0}
INDEX = "index.json"


def field_shapes(N: int, n: int, m: int) -> dict[str, tuple[int, ...]]:
    return {
        "x": (N, m * n),
        "x_hat": (N, m * n),
        "y0": (m * (n + 1),),
        "u": (N, m),
        "d": (N, m),
        "d_hat": (N, m),
    }


def _write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


class TraceWriter:
    """Rows of a trace in chunks of ``chunk_rows``: in memory (``folder`` None) or on disk.

    The caller writes row ``k`` into ``self.buf[name][k - self.k0]`` and calls ``flush``
    when the chunk's last row is complete (``full(k)``); ``close`` writes the partial last
    chunk. On disk the chunks go out on a writer thread (``threaded``), so a real-time loop
    only hands over a full buffer; ``metrics`` (a ``MetricsStream``) sees every chunk, and
    at ``close`` the unwritten rows up to ``rows`` (as their fills), so its figures are those
    of the whole padded trace.
    """

    def __init__(
        self,
        folder: str | Path | None,
        ids: Sequence[int],
        n: int,
        m: int,
        dt: float,
        rows: int,
        chunk_rows: int,
        metrics: MetricsStream | None = None,
        fills: Mapping[str, float] | None = None,
        threaded: bool = False,
    ) -> None:
        self.ids, self.n, self.m, self.dt = list(ids), n, m, dt
        self.rows = rows
        self.chunk = max(1, min(int(chunk_rows), rows))
        self.fills = dict(DEFAULT_FILLS, **(fills or {}))
        self.shapes = field_shapes(len(self.ids), n, m)
        self.metrics = metrics
        self.folder = Path(folder) if folder is not None else None
        self.k0 = 0
        self.chunks: list[dict[str, Any]] = []
        self.memory: list[dict[str, np.ndarray]] = []  # the chunks, when there is no folder
        self.steps_done = 0
        self.error: BaseException | None = None
        self.buf: dict[str, np.ndarray] = {}
        self._new_buffers()
        self._queue: queue.Queue[tuple[int, dict[str, np.ndarray]] | None] | None = None
        self._thread: threading.Thread | None = None
        if self.folder is not None:
            if self.folder.exists():
                shutil.rmtree(self.folder)
            self.folder.mkdir(parents=True)
            self._write_index(complete=False)
            if threaded:
                # Depth 2: the loop never waits unless the disk is two chunks behind.
                self._queue = queue.Queue(maxsize=2)
                self._thread = threading.Thread(target=self._drain, name="trace", daemon=True)
                self._thread.start()

    # -- the caller's side ------------------------------------------------------------------
    def _new_buffers(self) -> None:
        # np.full touches every page now: no page faults (or RSS steps) inside the loop.
        self.buf = {
            name: np.full((self.chunk, *shape), self.fills[name])
            for name, shape in self.shapes.items()
        }

    def full(self, k: int) -> bool:
        """Row ``k`` is the last of the current chunk."""
        return k - self.k0 == self.chunk - 1

    def flush(self, rows: int | None = None) -> None:
        """Hand over the current chunk (its first ``rows`` rows) and start the next."""
        rows = self.chunk if rows is None else rows
        if rows <= 0:
            return
        data = {name: a[:rows] for name, a in self.buf.items()}
        k0 = self.k0
        self.k0 += rows
        self._new_buffers()
        if self._queue is not None:
            self._queue.put((k0, data))
        else:
            self._take(k0, data)

    def close(self, last_row: int, steps_done: int) -> None:
        """Write rows up to ``last_row`` (inclusive) and mark the trace complete."""
        self.flush(last_row + 1 - self.k0)
        if self._queue is not None:
            self._queue.put(None)
            assert self._thread is not None
            self._thread.join()
        if self.error is not None:
            raise self.error
        self.steps_done = steps_done
        if self.metrics is not None:
            self._feed_padding()
        if self.folder is not None:
            self._write_index(complete=True)

    # -- the writer's side ------------------------------------------------------------------
    def _drain(self) -> None:
        assert self._queue is not None
        while (item := self._queue.get()) is not None:
            if self.error is None:
                try:
                    self._take(*item)
                except BaseException as exc:  # reported at close, never into the loop
                    self.error = exc

    def _take(self, k0: int, data: dict[str, np.ndarray]) -> None:
        rows = len(data["u"])
        if self.metrics is not None:
            self.metrics.feed(np.arange(k0, k0 + rows) * self.dt, data["x"], data["y0"], data["u"])
        if self.folder is None:
            self.memory.append(data)
            self.chunks.append({"file": None, "k0": k0, "rows": rows})
            return
        name = f"{len(self.chunks):06d}.npz"
        tmp = self.folder / (name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **data)
        os.replace(tmp, self.folder / name)
        self.chunks.append({"file": name, "k0": k0, "rows": rows})
        self._write_index(complete=False)

    def _feed_padding(self) -> None:
        assert self.metrics is not None
        k = self.k0
        while k < self.rows:
            rows = min(self.chunk, self.rows - k)
            pad = {
                name: np.full((rows, *self.shapes[name]), self.fills[name])
                for name in ("x", "y0", "u")
            }
            self.metrics.feed(np.arange(k, k + rows) * self.dt, pad["x"], pad["y0"], pad["u"])
            k += rows

    def _index(self, complete: bool) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": 1,
            "ids": self.ids,
            "n": self.n,
            "m": self.m,
            "dt": self.dt,
            "rows": self.rows,
            "chunk_rows": self.chunk,
            "fills": {k: (None if np.isnan(v) else v) for k, v in self.fills.items()},
            "chunks": list(self.chunks),
            "complete": complete,
            "steps_done": self.steps_done,
        }

    def _write_index(self, complete: bool) -> None:
        assert self.folder is not None
        _write_json_atomic(self.folder / INDEX, self._index(complete))

    # -- reading back ------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        """The whole padded trace in memory (from the in-memory chunks)."""
        out = {
            name: np.full((self.rows, *shape), self.fills[name])
            for name, shape in self.shapes.items()
        }
        for c, data in zip(self.chunks, self.memory, strict=True):
            for name in FIELDS:
                out[name][c["k0"] : c["k0"] + c["rows"]] = data[name]
        return out

    def consolidate(self, path: str | Path, remove: bool = True) -> Path:
        """Fold the chunks into one ``trace.npz`` (``Trace.load``'s), array by array."""
        assert self.folder is not None
        return consolidate(self.folder, path, remove=remove)


def read_index(folder: str | Path) -> dict[str, Any]:
    idx = json.loads((Path(folder) / INDEX).read_text())
    if idx.get("format") != FORMAT:
        raise ValueError(f"{folder}: not a {FORMAT} folder")
    idx["fills"] = {k: (np.nan if v is None else v) for k, v in idx["fills"].items()}
    return idx


def _steps_done(idx: Mapping[str, Any]) -> int:
    if idx["complete"]:
        return int(idx["steps_done"])
    # A run that died: the steps whose input rows reached the disk, as far as a state
    # follows them (the last written row's state has no next one to follow it).
    written = sum(int(c["rows"]) for c in idx["chunks"])
    return max(0, written - 1)


def _write_npy_entry(zf: zipfile.ZipFile, name: str, arr: np.ndarray) -> None:
    with zf.open(name + ".npy", "w", force_zip64=True) as f:
        np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)


def consolidate(folder: str | Path, path: str | Path, remove: bool = True) -> Path:
    """A chunk folder as ``np.savez_compressed`` would have written the whole trace."""
    folder, path = Path(folder), Path(path)
    idx = read_index(folder)
    ids, n, m, dt, rows = idx["ids"], idx["n"], idx["m"], idx["dt"], int(idx["rows"])
    shapes = field_shapes(len(ids), n, m)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        _write_npy_entry(zf, "ids", np.array(ids))
        _write_npy_entry(zf, "t", np.arange(rows) * dt)
        for name in FIELDS:
            shape = (rows, *shapes[name])
            header = {
                "descr": np.lib.format.dtype_to_descr(np.dtype(float)),
                "fortran_order": False,
                "shape": shape,
            }
            with zf.open(name + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array_header_1_0(f, header)
                k = 0
                for c in idx["chunks"]:
                    with np.load(folder / c["file"]) as z:
                        a = np.ascontiguousarray(z[name], dtype=float)
                    f.write(a.tobytes())
                    k += len(a)
                fill_row = np.full(shapes[name], idx["fills"][name]).tobytes()
                while k < rows:
                    f.write(fill_row * min(rows - k, 4096))
                    k += min(rows - k, 4096)
        _write_npy_entry(zf, "n", np.array(n))
        _write_npy_entry(zf, "m", np.array(m))
        _write_npy_entry(zf, "steps_done", np.array(_steps_done(idx)))
    os.replace(tmp, path)
    if remove:
        shutil.rmtree(folder)
    return path


def load_chunks(folder: str | Path) -> dict[str, Any]:
    """The arrays of a chunk folder (complete or not), as ``Trace.load`` needs them."""
    folder = Path(folder)
    idx = read_index(folder)
    ids, n, m, rows = idx["ids"], idx["n"], idx["m"], int(idx["rows"])
    out: dict[str, Any] = {
        name: np.full((rows, *shape), idx["fills"][name])
        for name, shape in field_shapes(len(ids), n, m).items()
    }
    for c in idx["chunks"]:
        with np.load(folder / c["file"]) as z:
            for name in FIELDS:
                out[name][c["k0"] : c["k0"] + c["rows"]] = z[name]
    out.update(
        ids=list(ids),
        t=np.arange(rows) * idx["dt"],
        n=n,
        m=m,
        steps_done=_steps_done(idx),
        complete=bool(idx["complete"]),
        rows_written=sum(int(c["rows"]) for c in idx["chunks"]),
    )
    return out
