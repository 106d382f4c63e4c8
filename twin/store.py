"""Chunked stores of a run's arrays on disk (Zarr v3), written in time chunks as the run goes.

A long run cannot hold its ground truth in memory (the default phantom's skin is ~10 MB per
simulated second at 50 Hz), so the runner writes the ground truth (`gt.zarr`) and, with
--save-obs, each sensor's observations (`obs/<sensor>.zarr`) here, a chunk at a time; the
run's memory then holds one chunk per array, whatever its length.

Layout: one Zarr v3 group per store, one array per name, the same names, shapes and dtypes
as the .npz the store stands for. Time runs along one axis of each series (axis 0, or 1
behind a leading camera axis) and only time is chunked: a chunk holds about `chunk_bytes`
(CHUNK_BYTES) of one series, so reading a time slice reads only the chunks it spans. Arrays
are appended as they are filled: a store of a run that stopped early holds the frames taken
before the stop. String arrays, which have no Zarr v3 data type, live in the group's
attributes (`strings`); `attrs["complete"]` is true once the writer was closed.

`write_npz` turns any such mapping (Zarr or NumPy arrays) into an .npz without holding an
array in memory; the .npz reads back with numpy.load as np.savez_compressed's does.
"""

from __future__ import annotations

import shutil
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import zarr

CHUNK_BYTES = 8 << 20
"""Target size of one chunk of one series, bytes (uncompressed): also what the writer buffers
per series. 8 MiB is ~40 frames of the default skin (17k vertices, float32)."""

FLUSH_ROWS = 1024
"""A series with small rows (a timestamp, a pose) is still written every this many rows, so
that a stopped run's store holds its time axes (one chunk then takes several writes)."""

NPZ_BUDGET_BYTES = 1 << 30
"""The largest store (uncompressed bytes of all its arrays) that a run also writes as .npz.
An .npz is read whole into memory (numpy.load, twin.groundtruth.load_gt), so this is what a
reader needs; 1 GiB also keeps the run itself well under the 4 GB a long run must fit in.
It holds ~100 s of the default phantom at gt_rate_hz = 50, or 10 min with gt_skin_rate_hz = 5."""


def _chunk_rows(row_bytes: int, chunk_bytes: int) -> int:
    return max(1, chunk_bytes // max(row_bytes, 1))


class Series:
    """One array of a store, appended along its time axis. Shape (*lead, T, *frame): `lead` is
    a leading axis such as a camera whose rows are appended separately (`append(value, lead)`);
    rows are written when every lead has `flush_rows` of them buffered."""

    def __init__(self, array: zarr.Array, lead_shape: tuple[int, ...], frame_shape: tuple[int, ...],
                 chunk_rows: int, fill):
        self.array = array
        self._time_axis = len(lead_shape)
        self._lead_shape, self._frame_shape = lead_shape, frame_shape
        self._flush_rows = min(chunk_rows, FLUSH_ROWS)
        self._fill = fill
        self._buffers: dict[tuple[int, ...], list[np.ndarray]] = {i: [] for i in np.ndindex(*lead_shape)}

    def append(self, value, lead: tuple[int, ...] = ()) -> None:
        row = np.asarray(value, dtype=self.array.dtype)
        if row.shape != self._frame_shape:
            raise ValueError(f"{self.array.basename}: a row of shape {row.shape}, the store holds {self._frame_shape}")
        self._buffers[lead].append(row)
        if len(self._buffers[lead]) >= self._flush_rows and \
                min(len(b) for b in self._buffers.values()) >= self._flush_rows:
            self._write(self._flush_rows)

    def _write(self, rows: int) -> None:
        block = np.full((*self._lead_shape, rows, *self._frame_shape), self._fill, self.array.dtype)
        for lead, buffer in self._buffers.items():
            n = min(rows, len(buffer))
            if n:
                block[lead][:n] = np.stack(buffer[:n])
            del buffer[:n]
        self.array.append(block, axis=self._time_axis)

    def flush(self) -> None:
        """Write the rows every lead has (all that is buffered when there is no lead)."""
        rows = min(len(b) for b in self._buffers.values())
        if rows:
            self._write(rows)

    def close(self) -> None:
        """Write everything buffered; a lead with fewer rows than the others is padded with the fill."""
        rows = max(len(b) for b in self._buffers.values())
        if rows:
            self._write(rows)


class ChunkedWriter:
    """A store being written (see the module docstring). `series` declares an array filled
    along time; `put` writes an array that does not change; `close` flushes everything."""

    def __init__(self, path: Path, chunk_bytes: int = CHUNK_BYTES):
        self.path = Path(path)
        self.chunk_bytes = chunk_bytes
        if self.path.exists():
            shutil.rmtree(self.path)
        self.group = zarr.open_group(self.path, mode="w")
        self.group.attrs.update({"complete": False, "strings": {}})
        self._series: dict[str, Series] = {}

    def series(self, name: str, frame_shape: tuple[int, ...], dtype, lead_shape: tuple[int, ...] = (),
               fill=None) -> Series:
        """Declare array `name` of shape (*lead_shape, T, *frame_shape), T growing as rows come."""
        dtype = np.dtype(dtype)
        if fill is None:
            fill = np.nan if dtype.kind == "f" else 0
        frame_shape = tuple(int(n) for n in frame_shape)
        rows = _chunk_rows(int(np.prod(frame_shape)) * dtype.itemsize, self.chunk_bytes)
        array = self.group.create_array(
            name, shape=(*lead_shape, 0, *frame_shape), dtype=dtype, fill_value=fill,
            chunks=(*(1 for _ in lead_shape), rows, *(max(n, 1) for n in frame_shape)))
        self._series[name] = Series(array, tuple(lead_shape), frame_shape, rows, fill)
        return self._series[name]

    def put(self, name: str, value) -> None:
        """Write an array that does not change during the run (faces, poses, scalars)."""
        value = np.asarray(value)
        if value.dtype.kind == "U":
            self.group.attrs["strings"] = {**self.group.attrs["strings"], name: value.tolist()}
            return
        array = self.group.create_array(name, shape=value.shape, dtype=value.dtype,
                                        chunks=tuple(max(n, 1) for n in value.shape))
        array[...] = value

    def flush(self) -> None:
        for series in self._series.values():
            series.flush()

    def close(self) -> None:
        """Write every series out and mark the store complete (also for a run that failed: what it took)."""
        for series in self._series.values():
            series.close()
        self.group.attrs["complete"] = True


class StoreError(ValueError):
    """A folder that is not a readable store."""


def open_store(path: Path) -> dict[str, zarr.Array | np.ndarray]:
    """A store's arrays by name: Zarr arrays, read when sliced (string arrays as NumPy)."""
    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise StoreError(f"{path}: not a chunked store (no zarr.json)")
    group = zarr.open_group(path, mode="r")
    arrays: dict[str, zarr.Array | np.ndarray] = {name: group[name] for name in sorted(group.array_keys())}
    for name, values in group.attrs.get("strings", {}).items():
        arrays[name] = np.array(values)
    return arrays


def read_all(arrays: Mapping[str, object]) -> dict[str, np.ndarray]:
    """Every array read into memory (a scalar array as a NumPy scalar, as np.load gives it)."""
    out = {}
    for name, array in arrays.items():
        value = array[()] if isinstance(array, zarr.Array) and array.ndim == 0 else np.asarray(array[...])
        out[name] = value
    return out


def nbytes(arrays: Mapping[str, object]) -> int:
    """Uncompressed bytes of all arrays: what reading them whole takes in memory."""
    return int(sum(np.dtype(a.dtype).itemsize * int(np.prod(a.shape)) for a in arrays.values()))


def _blocks(shape: tuple[int, ...], itemsize: int, max_bytes: int):
    """Index tuples that cut an array of `shape` into consecutive C-order blocks of at most
    max_bytes (or one row of the innermost cut axis)."""
    if not shape:
        yield ()
        return
    tail = [int(np.prod(shape[d + 1:])) * itemsize for d in range(len(shape))]
    axis = next((d for d in range(len(shape)) if tail[d] <= max_bytes), len(shape) - 1)
    step = max(1, max_bytes // max(tail[axis], 1))
    for outer in np.ndindex(*shape[:axis]):
        for start in range(0, shape[axis], step):
            yield (*outer, slice(start, min(start + step, shape[axis])))


def write_npz(path: Path, arrays: Mapping[str, object], block_bytes: int = CHUNK_BYTES) -> None:
    """Write arrays (NumPy or Zarr) as a compressed .npz, one block of at most block_bytes read
    at a time. Written to a temporary name and renamed, so a reader never sees half a file.
    Deflate level 1: the ground truth is float data that any level shrinks by about a quarter
    (the default 20 s run's 76.8 MB: 55.9 MB at level 1, 55.6 MB at numpy's level 6), and level 1
    takes 1.9 s of CPU where level 6 takes 2.6 s (experiments/results/notes/run_speed.md)."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    with zipfile.ZipFile(partial, mode="w", compression=zipfile.ZIP_DEFLATED, compresslevel=1,
                         allowZip64=True) as archive:
        for name, array in arrays.items():
            dtype, shape = np.dtype(array.dtype), tuple(int(n) for n in array.shape)
            header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
            with archive.open(f"{name}.npy", mode="w", force_zip64=True) as member:
                np.lib.format.write_array_header_1_0(member, header)
                for index in _blocks(shape, dtype.itemsize, block_bytes):
                    member.write(np.ascontiguousarray(np.asarray(array[index], dtype=dtype)).tobytes())
    partial.replace(path)
