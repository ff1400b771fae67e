"""File-backed image cubes read a block of integrations at a time (memory flat in NINTS).

A *cube* here is any object with ``shape`` (nints, ny, nx), ``dtype``, ``ndim`` and
``cube[i0:i1]`` giving a native-byte-order numpy array of those integrations (and
``section(i0, i1, rows, cols)``, a window of them); ami3's
science functions accept such a cube wherever they take an ``(nints, ny, nx)`` array
(``ami3.core.cubes``). Two kinds live here:

- :class:`RawCube`: the data unit of a FITS image HDU (a calints SCI/ERR/DQ, or a product
  being written), read with ``pread`` a few frames at a time into a small buffer and
  converted from there (no memory map: mapped file pages would count in the resident
  size);
- :class:`SpillCube`: a temporary file a step appends its output chunks to (FITS-encoded,
  so saving it is a byte copy, and with the running FITS DATASUM);
- :class:`PatchedCube`: a step's output that differs from its input at a few pixels,
  read as the input cube with the patches (held in memory) applied: no file at all.

``columns(p0, p1)`` reads pixels ``p0:p1`` of the flattened frame of every integration,
for per-pixel statistics over a whole exposure (medians, means) in bounded memory.
"""

from __future__ import annotations

import fnmatch
import os
import tempfile
from pathlib import Path

import numpy as np

from ami3.errors import os_error

#: Bytes read per ``columns`` call and integration block (the block is re-read per band).
_BLOCK_BYTES = 1 << 20
#: Bytes of frames read at a time by :meth:`RawCube.section` (a buffer that stays in cache).
_READ_BYTES = 1 << 18


class FitsCodec:
    """Native array <-> FITS data bytes for one BITPIX (uint via BZERO = 2**(bits-1))."""

    def __init__(self, dtype: np.dtype | type) -> None:
        self.dtype = np.dtype(dtype).newbyteorder("=")
        kind, size = self.dtype.kind, self.dtype.itemsize
        if kind == "f":
            self.raw, self.offset = np.dtype(f">f{size}"), None
        elif kind == "u" and size > 1:
            self.raw, self.offset = np.dtype(f">i{size}"), np.uint64(1) << np.uint64(8 * size - 1)
        elif kind in "iu":
            self.raw, self.offset = np.dtype(f">{kind}{size}"), None
        elif kind == "b":
            self.raw, self.offset = np.dtype("u1"), None
        else:
            raise TypeError(f"no FITS encoding for {self.dtype}")

    def encode(self, arr: np.ndarray, consume: bool = False) -> np.ndarray:
        """FITS bytes (big-endian) of ``arr``: a new array, or ``arr``'s own buffer
        converted in place when ``consume`` (and it is a writable native array)."""
        inplace = (consume and isinstance(arr, np.ndarray) and arr.dtype == self.dtype
                   and arr.flags.c_contiguous and arr.flags.writeable)
        if not inplace:
            arr = np.array(arr, dtype=self.dtype)
        if self.offset is not None:  # v - 2**(b-1) as a signed int == flip the top bit
            arr ^= self.dtype.type(self.offset)
        signed = arr.view(self.raw.newbyteorder("="))
        return signed.byteswap(inplace=True).view(self.raw)

    def decode(self, raw: np.ndarray) -> np.ndarray:
        """Native array of FITS bytes ``raw`` (a buffer of dtype ``self.raw``; reused)."""
        native = raw.byteswap(inplace=True).view(self.raw.newbyteorder("="))
        if self.offset is not None:
            out = native.view(self.dtype)
            out ^= self.dtype.type(self.offset)
            return out
        return native.view(self.dtype) if native.dtype == self.dtype else native


class IntegrationCube:
    """Base of the file-backed cubes: ``shape`` (nints, ny, nx) and ``dtype``, read by
    slices of integrations through the subclass's ``_read(i0, i1)``."""

    ndim = 3
    shape: tuple[int, int, int]

    def _read(self, i0: int, i1: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def nints(self) -> int:
        """Number of integrations (``shape[0]``)."""
        return self.shape[0]

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key):
        """``cube[i0:i1]`` (a step-1 slice of integrations), or any numpy index after it."""
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        if isinstance(first, (int, np.integer)):
            i = int(first) + (self.shape[0] if first < 0 else 0)
            if not 0 <= i < self.shape[0]:
                raise IndexError(f"integration {first} out of range for {self.shape[0]}")
            out = self._read(i, i + 1)[0]
        elif isinstance(first, slice) and first.step in (None, 1):
            i0, i1, _ = first.indices(self.shape[0])
            out = self._read(i0, max(i0, i1))
        else:
            raise TypeError("a file-backed cube is read by slices of integrations "
                            "(cube[i0:i1])")
        return out[rest] if rest else out

    def section(self, i0: int, i1: int, rows: slice, cols: slice) -> np.ndarray:
        """``cube[i0:i1, rows, cols]`` as a new C-contiguous native array (subclasses read
        only what it needs)."""
        return np.ascontiguousarray(self._read(i0, max(i0, i1))[:, rows, cols])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        """The whole cube in memory (what the streaming path avoids; for small cubes)."""
        out = self[:]
        return out if dtype is None else out.astype(dtype)

    def band_major(self, bands: list[tuple[int, int]]) -> "BandMajor":
        """A band-major temporary copy, for many ``columns`` calls (close it)."""
        return BandMajor(self, bands)


class RawCube(IntegrationCube):
    """A (nints, ny, nx) array stored as FITS data bytes at ``offset`` of ``path``."""

    def __init__(self, path: str | os.PathLike, offset: int, shape: tuple[int, int, int],
                 dtype: np.dtype | type) -> None:
        self.path, self.offset = Path(path), int(offset)
        self.shape = tuple(int(s) for s in shape)
        self.codec = FitsCodec(dtype)
        self.dtype = self.codec.dtype

    @property
    def frame_bytes(self) -> int:
        """Bytes of one stored integration (ny * nx * item size in the file)."""
        return self.shape[1] * self.shape[2] * self.codec.raw.itemsize

    def _read(self, i0: int, i1: int) -> np.ndarray:
        return self.section(i0, i1, slice(None), slice(None))

    def section(self, i0: int, i1: int, rows: slice, cols: slice) -> np.ndarray:
        """``cube[i0:i1, rows, cols]`` as a new C-contiguous native array.

        Whole frames are read ``_READ_BYTES`` at a time into one small buffer and only
        the window is byte-swapped from there into the result (then BZERO applied): one
        pass over the data, in cache, however many integrations are asked for.
        """
        n = max(i1 - i0, 0)
        ys, xs = range(*rows.indices(self.shape[1])), range(*cols.indices(self.shape[2]))
        out = np.empty((n, len(ys), len(xs)), dtype=self.dtype)
        if n == 0:
            return out
        # the raw integer/float type in native order: a byte-swapping copy is exact
        dest = out.view(self.codec.raw.newbyteorder("="))
        step = max(1, min(n, _READ_BYTES // max(self.frame_bytes, 1)))
        buf = np.empty((step,) + self.shape[1:], dtype=self.codec.raw)
        fd = os.open(self.path, os.O_RDONLY)
        try:
            for k0 in range(0, n, step):
                k1 = min(n, k0 + step)
                raw = buf[:k1 - k0]
                got = os.preadv(fd, [memoryview(raw).cast("B")],
                                self.offset + (i0 + k0) * self.frame_bytes)
                if got != raw.nbytes:
                    raise OSError(f"{self.path}: truncated FITS file (the data end early)")
                np.copyto(dest[k0:k1], raw[:, rows, cols])
        finally:
            os.close(fd)
        if self.codec.offset is not None:
            out ^= self.dtype.type(self.codec.offset)
        return out

    def columns(self, p0: int, p1: int) -> np.ndarray:
        """Pixels ``p0:p1`` of the flattened frames, (nints, p1 - p0) native array."""
        n, npix = self.shape[0], self.shape[1] * self.shape[2]
        item = self.codec.raw.itemsize
        out = np.empty((n, p1 - p0), dtype=self.codec.raw)
        block = max(1, _BLOCK_BYTES // max(self.frame_bytes, 1))
        with open(self.path, "rb") as fh:
            buf = np.empty((block, npix), dtype=self.codec.raw)
            for i0 in range(0, n, block):
                i1 = min(n, i0 + block)
                # read only the span covering p0:p1 of every frame of the block
                span = (i1 - i0 - 1) * npix + (p1 - p0)
                fh.seek(self.offset + (i0 * npix + p0) * item)
                flat = buf.reshape(-1)[:span]
                if fh.readinto(memoryview(flat).cast("B")) != flat.nbytes:
                    raise OSError(f"{self.path}: truncated FITS file (the data end early)")
                rows = np.lib.stride_tricks.as_strided(
                    flat, shape=(i1 - i0, p1 - p0), strides=(npix * item, item))
                out[i0:i1] = rows
        return self.codec.decode(out)


class BandMajor:
    """A temporary band-major copy of a cube: pixels ``p0:p1`` of every integration lie
    together, so each band of :meth:`columns` is one read (made with one pass over the
    cube by blocks of integrations; the file is in the system's temporary folder)."""

    def __init__(self, cube, bands: list[tuple[int, int]], block_bytes: int = _BLOCK_BYTES
                 ) -> None:
        n, npix = cube.shape[0], cube.shape[1] * cube.shape[2]
        self.dtype, self.n = np.dtype(cube.dtype), n
        item = self.dtype.itemsize
        self.offsets, off = {}, 0
        for p0, p1 in bands:
            self.offsets[(p0, p1)] = off
            off += n * (p1 - p0) * item
        self._fh = tempfile.TemporaryFile(prefix=".ami3_bands_")  # noqa: SIM115 (close())
        block = max(1, block_bytes // max(1, npix * item))
        for i0 in range(0, n, block):
            flat = np.asarray(cube[i0:i0 + block]).reshape(-1, npix)
            for (p0, p1), start in self.offsets.items():
                part = np.ascontiguousarray(flat[:, p0:p1], dtype=self.dtype)
                os.pwrite(self._fh.fileno(), memoryview(part).cast("B"),
                          start + i0 * (p1 - p0) * item)

    def columns(self, p0: int, p1: int) -> np.ndarray:
        """Pixels ``p0:p1`` (one of the bands) of every flattened frame, (nints, p1 - p0) array."""
        out = np.empty((self.n, p1 - p0), self.dtype)
        got = os.preadv(self._fh.fileno(), [memoryview(out).cast("B")], self.offsets[(p0, p1)])
        if got != out.nbytes:  # pragma: no cover
            raise OSError("short read of a temporary band file")
        return out

    def close(self) -> None:
        """Close (and so delete) the temporary band file."""
        self._fh.close()


class WindowCube(IntegrationCube):
    """The window ``rows, cols`` (step-1 slices) of every integration of a cube, read
    through the cube's ``section`` (only the window is converted)."""

    def __init__(self, cube, rows: slice, cols: slice) -> None:
        self.cube, self.rows, self.cols, self.dtype = cube, rows, cols, np.dtype(cube.dtype)
        ny = len(range(*rows.indices(cube.shape[1])))
        nx = len(range(*cols.indices(cube.shape[2])))
        self.shape = (cube.shape[0], ny, nx)

    def _read(self, i0: int, i1: int) -> np.ndarray:
        return self.cube.section(i0, max(i0, i1), self.rows, self.cols)


class PatchedCube(IntegrationCube):
    """A cube equal to a ``base`` cube except at a few pixels, kept in memory as patches.

    Patches are added block by block, in order (:meth:`add`): per integration, pixels of
    the flattened frame and their values, set (``mode="set"``) or OR-ed into the base's
    (``mode="or"``, integer cubes); and integrations whose every pixel is set to (or
    OR-ed with) ``whole_value``, after the pixel patches. A read is the base's read with
    the patches applied, so the data are those of a cube written out, without the file;
    memory grows with the number of patched pixels (a few bytes each), not the cube.
    """

    def __init__(self, base, mode: str, whole_value) -> None:
        if mode not in ("set", "or"):
            raise ValueError(f"mode must be 'set' or 'or', got {mode!r}")
        self.base, self.mode, self.shape = base, mode, tuple(base.shape)
        self.dtype = np.dtype(base.dtype)
        self.whole_value = self.dtype.type(whole_value)
        self.written = 0
        self.n_patched = 0
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._whole = np.zeros(self.shape[0], bool)
        self._offsets: np.ndarray | None = None

    def add(self, counts: np.ndarray, pos: np.ndarray, vals: np.ndarray,
            whole: np.ndarray) -> None:
        """Patch the next ``len(counts)`` integrations: ``counts[k]`` pixels of
        integration k, their flat frame indices ``pos`` and values ``vals`` (integration
        by integration), and ``whole`` (len(counts),) bool, the integrations wholly
        replaced by (or OR-ed with) ``whole_value``."""
        n = len(counts)
        if self.written + n > self.shape[0]:
            raise ValueError(f"patches beyond the {self.shape[0]} integrations of the cube")
        self._parts.append((np.asarray(counts, np.int64),
                            np.asarray(pos, np.int32 if self.shape[1] * self.shape[2] >= 1 << 16
                                       else np.uint16),
                            np.asarray(vals, self.dtype)))
        self._whole[self.written:self.written + n] = whole
        self.written += n
        self.n_patched += len(pos)
        self._offsets = None

    def _joined(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._offsets is None:
            counts = [c for c, _, _ in self._parts] or [np.zeros(0, np.int64)]
            self._offsets = np.concatenate([[0], np.cumsum(np.concatenate(counts))])
            self._pos = np.concatenate([p for _, p, _ in self._parts]) if self._parts \
                else np.zeros(0, np.int32)
            self._vals = np.concatenate([v for _, _, v in self._parts]) if self._parts \
                else np.zeros(0, self.dtype)
        return self._offsets, self._pos, self._vals

    def _patch(self, out: np.ndarray, i0: int, i1: int, rows: slice, cols: slice) -> None:
        """Apply the patches of integrations ``i0:i1`` to ``out``, their ``rows, cols``."""
        if i1 > self.written:
            raise IndexError(f"integrations {i0}:{i1} not patched yet ({self.written})")
        off, pos, vals = self._joined()
        a, b = int(off[i0]), int(off[i1])
        if b > a:
            nx = self.shape[2]
            y0, y1, _ = rows.indices(self.shape[1])
            x0, x1, _ = cols.indices(self.shape[2])
            k = np.repeat(np.arange(i1 - i0), np.diff(off[i0:i1 + 1]))
            y, x = np.divmod(pos[a:b].astype(np.int64), nx)
            inside = (y >= y0) & (y < y1) & (x >= x0) & (x < x1)
            k, y, x, v = k[inside], y[inside] - y0, x[inside] - x0, vals[a:b][inside]
            if self.mode == "set":
                out[k, y, x] = v
            else:
                np.bitwise_or.at(out, (k, y, x), v)
        whole = self._whole[i0:i1]
        if whole.any():
            if self.mode == "set":
                out[whole] = self.whole_value
            else:
                out[whole] |= self.whole_value

    def _read(self, i0: int, i1: int) -> np.ndarray:
        return self.section(i0, i1, slice(None), slice(None))

    def section(self, i0: int, i1: int, rows: slice, cols: slice) -> np.ndarray:
        """``cube[i0:i1, rows, cols]`` (step-1 slices) as a new C-contiguous native array:
        the base's, patched."""
        if rows.step not in (None, 1) or cols.step not in (None, 1):
            return np.ascontiguousarray(self._read(i0, i1)[:, rows, cols])
        i1 = max(i0, i1)
        if hasattr(self.base, "section"):
            out = np.array(self.base.section(i0, i1, rows, cols), dtype=self.dtype)
        else:
            out = np.array(self.base[i0:i1][:, rows, cols], dtype=self.dtype)
        self._patch(out, i0, i1, rows, cols)
        return out

    def columns(self, p0: int, p1: int) -> np.ndarray:
        """Pixels ``p0:p1`` of the flattened frames, (nints, p1 - p0), read by blocks."""
        n, npix = self.shape[0], self.shape[1] * self.shape[2]
        block = max(1, _BLOCK_BYTES // max(1, npix * self.dtype.itemsize))
        return np.concatenate([self[i:min(n, i + block)].reshape(-1, npix)[:, p0:p1]
                               for i in range(0, n, block)])


#: The names of :class:`SpillCube` files (what a run's start sweeps from its output folder).
SPILL_GLOB = ".ami3_*.raw"


class SpillCube(RawCube):
    """A cube written chunk by chunk (in order) to a temporary file, then read back.

    The bytes are FITS-encoded and the running ones-complement sum (FITS DATASUM) is
    kept, so a FITS product of the cube is a header plus a byte copy. The file is removed
    by :meth:`close` (or when the object is collected).
    """

    def __init__(self, shape: tuple[int, int, int], dtype: np.dtype | type,
                 folder: str | os.PathLike | None = None, prefix: str = ".ami3_spill_") -> None:
        if not fnmatch.fnmatchcase(f"{prefix}x.raw", SPILL_GLOB):
            raise ValueError(f"spill prefix {prefix!r} must start with .ami3_ (so that "
                             f"{SPILL_GLOB} finds what a killed run left)")
        try:
            fd, name = tempfile.mkstemp(prefix=prefix, suffix=".raw", dir=folder)
            os.close(fd)
        except OSError as exc:
            raise os_error(exc, folder or tempfile.gettempdir(),
                           "create a scratch file") from None
        super().__init__(name, 0, shape, dtype)
        self.written = 0
        self.datasum = 0
        self._fh = open(name, "r+b")  # noqa: SIM115 (closed by close())

    def append(self, chunk: np.ndarray, consume: bool = False) -> None:
        """Write the next integrations (m, ny, nx); ``consume``: ``chunk`` may be
        overwritten (encoded in place, no copy)."""
        if tuple(chunk.shape[1:]) != self.shape[1:] or self.written + len(chunk) > self.shape[0]:
            raise ValueError(f"chunk {chunk.shape} does not continue a {self.shape} cube at "
                             f"{self.written}")
        raw = self.codec.encode(chunk, consume)
        self.datasum = fits_sum(raw, self.datasum)
        try:
            self._fh.write(memoryview(raw).cast("B"))
        except OSError as exc:
            raise os_error(exc, self.path, "write a scratch file") from None
        self.written += len(chunk)

    def section(self, i0: int, i1: int, rows: slice, cols: slice) -> np.ndarray:
        """``cube[i0:i1, rows, cols]`` of the integrations written so far (IndexError beyond)."""
        if i1 > self.written:
            raise IndexError(f"integrations {i0}:{i1} not written yet ({self.written})")
        self._fh.flush()
        return super().section(i0, i1, rows, cols)

    def columns(self, p0: int, p1: int) -> np.ndarray:
        """Pixels ``p0:p1`` of the flattened frames, (nints, p1 - p0) array (after a flush)."""
        self._fh.flush()
        return super().columns(p0, p1)

    def copy_to(self, fh) -> None:
        """Append the whole cube's bytes to the open binary file ``fh``."""
        if self.written != self.shape[0]:
            raise ValueError(f"cube incomplete: {self.written} of {self.shape[0]} written")
        self._fh.flush()
        fh.flush()
        with open(self.path, "rb") as src:
            size, done = os.fstat(src.fileno()).st_size, 0
            while done < size:
                sent = os.sendfile(fh.fileno(), src.fileno(), done, size - done)
                if sent == 0:
                    raise OSError(f"{self.path}: short copy")
                done += sent
        fh.seek(0, os.SEEK_END)

    def close(self) -> None:
        """Close and delete the temporary file."""
        if not self._fh.closed:
            self._fh.close()
        if self.path.exists():
            self.path.unlink()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def fits_sum(raw: np.ndarray, sum32: int = 0) -> int:
    """Ones-complement 32-bit sum (FITS DATASUM) of FITS bytes ``raw``, continuing ``sum32``.

    ``raw`` must hold a multiple of 4 bytes (whole 32-bit words), as every 32- and 64-bit
    image chunk does.
    """
    words = np.ascontiguousarray(raw).reshape(-1).view(">u4")
    s = int(np.uint32(sum32)) + int(words.sum(dtype="u8"))
    while s >> 32:
        s = (s & 0xFFFFFFFF) + (s >> 32)
    return s


def is_lazy(arr) -> bool:
    """True for a file-backed cube (anything not a numpy array)."""
    return arr is not None and not isinstance(arr, np.ndarray)
