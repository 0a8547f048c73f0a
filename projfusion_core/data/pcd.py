"""Reader for PCL's PCD point-cloud files (``DATA ascii``, ``binary`` and ``binary_compressed``).

Only the file format is implemented here (header, the three data encodings and LZF); turning a
cloud into the project's N×4 ``[x, y, z, intensity]`` array is :func:`pcd_to_xyzi`.

Format summary (PCD v0.5–0.7):

* a text header of ``KEY value...`` lines (``#`` lines are comments) ending with the ``DATA`` line;
  ``FIELDS``, ``SIZE``, ``TYPE`` (``I`` signed int, ``U`` unsigned int, ``F`` float) and
  ``COUNT`` (elements per field, default 1) describe one point; ``WIDTH`` × ``HEIGHT`` =
  ``POINTS``;
* ``ascii``: one point per line, all elements of all fields, whitespace-separated;
* ``binary``: packed little-endian records, one per point (row-major, no padding);
* ``binary_compressed``: ``uint32`` compressed size, ``uint32`` uncompressed size, then an LZF
  block whose uncompressed content is column-major: all values of field 0, then field 1, ...

Every problem raises :class:`PCDError` (a ``ValueError``) whose message starts with the file name.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import struct

import numpy as np

__all__ = [
    "PCDError",
    "PCDHeader",
    "read_pcd",
    "read_pcd_header",
    "pcd_to_xyzi",
    "load_pcd_xyzi",
    "lzf_decompress",
]

_TYPE_KIND = {"I": "i", "U": "u", "F": "f"}
_VALID_SIZES = {"I": (1, 2, 4, 8), "U": (1, 2, 4, 8), "F": (2, 4, 8)}
_INTENSITY_NAMES = ("intensity", "reflectance", "remission", "i")


class PCDError(ValueError):
    """A PCD file that cannot be read; the message names the file and the problem."""


@dataclass
class PCDHeader:
    """The parsed header of a PCD file."""

    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    width: int
    height: int
    points: int
    data: str  # "ascii", "binary" or "binary_compressed"
    version: str = ""
    viewpoint: list[float] = field(default_factory=lambda: [0, 0, 0, 1, 0, 0, 0])
    data_offset: int = 0  # byte offset of the first data byte

    @property
    def point_step(self) -> int:
        return int(sum(s * c for s, c in zip(self.sizes, self.counts)))

    def dtype(self) -> np.dtype:
        """Packed little-endian structured dtype of one point.

        Fields with COUNT > 1 are sub-arrays.
        """
        names = _unique_names(self.fields)
        formats = []
        for t, s, c in zip(self.types, self.sizes, self.counts):
            base = np.dtype(f"<{_TYPE_KIND[t]}{s}")
            formats.append(base if c == 1 else (base, (c,)))
        return np.dtype({"names": names, "formats": formats})


def _unique_names(names: list[str]) -> list[str]:
    """PCL pads records with fields named ``_``; make every name unique for numpy."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        if n in seen:
            seen[n] += 1
            out.append(f"{n}_{seen[n]}")
        else:
            seen[n] = 0
            out.append(n)
    return out


# --------------------------------------------------------------------------------------------
# LZF
# --------------------------------------------------------------------------------------------
def _lzf_decompress_py(data: bytes, expected_size: int) -> bytes:
    """Pure-Python LZF decoder (liblzf format, no header).

    The stream is a sequence of chunks, each starting with a control byte ``c``:

    * ``c < 32``: a literal run; the next ``c + 1`` bytes are copied to the output.
    * otherwise a back-reference: length ``L = c >> 5`` (if ``L == 7`` the next byte is added),
      offset ``o = ((c & 31) << 8) + next byte + 1``; ``L + 2`` bytes are copied from ``o`` bytes
      before the current end of the output (the ranges may overlap, which repeats a pattern).
    """
    src = memoryview(data)
    n = len(src)
    out = bytearray()
    i = 0
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n:
                raise ValueError("literal run past the end of the compressed data")
            out += src[i:i + run]
            i += run
        else:
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise ValueError("truncated back-reference length")
                length += src[i]
                i += 1
            if i >= n:
                raise ValueError("truncated back-reference offset")
            offset = ((ctrl & 0x1F) << 8) + src[i] + 1
            i += 1
            length += 2
            start = len(out) - offset
            if start < 0:
                raise ValueError("back-reference before the start of the output")
            if offset >= length:
                out += out[start:start + length]
            else:  # overlapping copy: the pattern of `offset` bytes repeats
                pattern = out[start:]
                reps, rem = divmod(length, offset)
                out += pattern * reps + pattern[:rem]
        if len(out) > expected_size:
            raise ValueError(f"decompressed data exceed the declared {expected_size} bytes")
    if len(out) != expected_size:
        raise ValueError(f"decompressed {len(out)} bytes, header declares {expected_size}")
    return bytes(out)


def _native_lzf():
    """Return a callable ``(data, size) -> bytes`` backed by an installed LZF C binding, or None.

    Two PyPI distributions install a module named ``lzf``: python-lzf (``lzf.decompress``) and
    the CFFI stream binding ``lzf`` (``lzf.lib.lzf_decompress`` / ``lzf.ffi``); both are used.
    """
    try:
        import lzf  # type: ignore
    except ImportError:
        return None
    if callable(getattr(lzf, "decompress", None)):
        def _dec(data: bytes, size: int) -> bytes:
            out = lzf.decompress(data, size + 1)  # python-lzf returns None if it does not fit
            if out is None:
                raise ValueError("output does not fit the declared size")
            return out
        return _dec
    lib, ffi = getattr(lzf, "lib", None), getattr(lzf, "ffi", None)
    if lib is not None and ffi is not None and hasattr(lib, "lzf_decompress"):
        def _dec(data: bytes, size: int) -> bytes:
            buf = ffi.new("char[]", size + 1)
            n = lib.lzf_decompress(data, len(data), buf, size + 1)
            if n == 0:
                raise ValueError("liblzf reported corrupt data or an output overflow")
            return ffi.buffer(buf, n)[:]
        return _dec
    return None


def lzf_decompress(data: bytes, expected_size: int, *, use_native: bool = True) -> bytes:
    """Decompress an LZF block that must decompress to exactly ``expected_size`` bytes.

    Uses an installed LZF C binding when there is one (and ``use_native``), else a pure-Python
    decoder. Raises ``ValueError`` on corrupt input or a size mismatch.
    """
    data = bytes(data)
    if expected_size == 0:
        if data:
            raise ValueError("compressed data present but the declared size is 0")
        return b""
    native = _native_lzf() if use_native else None
    if native is None:
        return _lzf_decompress_py(data, expected_size)
    try:
        out = native(data, expected_size)
    except ValueError as exc:
        raise ValueError(f"corrupt LZF data ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - C bindings raise SystemError & co.
        raise ValueError(f"corrupt LZF data ({type(exc).__name__}: {exc})") from None
    if len(out) != expected_size:
        raise ValueError(f"decompressed {len(out)} bytes, header declares {expected_size}")
    return out


# --------------------------------------------------------------------------------------------
# header
# --------------------------------------------------------------------------------------------
def _parse_header(raw: bytes, path: str) -> PCDHeader:
    entries: dict[str, list[str]] = {}
    pos = 0
    data_offset = None
    max_header = min(len(raw), 1 << 16)
    while pos < max_header:
        end = raw.find(b"\n", pos)
        if end < 0:
            end = len(raw)
        line_b = raw[pos:end]
        pos = end + 1
        try:
            line = line_b.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PCDError(f"{path}: not a PCD file (non-text bytes in the header)") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        entries[key] = values
        if key == "DATA":
            data_offset = min(pos, len(raw))
            break
    if data_offset is None:
        raise PCDError(f"{path}: not a PCD file or truncated header (no DATA line found)")
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in entries:
            raise PCDError(f"{path}: header lacks the {key} line")
    fields = entries["FIELDS"]
    nf = len(fields)
    if nf == 0:
        raise PCDError(f"{path}: FIELDS line is empty")
    try:
        sizes = [int(v) for v in entries["SIZE"]]
        counts = [int(v) for v in entries.get("COUNT", ["1"] * nf)]
    except ValueError:
        raise PCDError(f"{path}: SIZE/COUNT values must be integers") from None
    types = [v.upper() for v in entries["TYPE"]]
    for key, vals in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(vals) != nf:
            raise PCDError(f"{path}: {key} has {len(vals)} entries but FIELDS has {nf}")
    for name, t, s, c in zip(fields, types, sizes, counts):
        if t not in _VALID_SIZES:
            raise PCDError(f"{path}: field {name!r} has unknown TYPE {t!r} (expected I, U or F)")
        if s not in _VALID_SIZES[t]:
            raise PCDError(f"{path}: field {name!r} has unsupported SIZE {s} for TYPE {t}")
        if c < 1:
            raise PCDError(f"{path}: field {name!r} has COUNT {c} < 1")
    try:
        width = int(entries["WIDTH"][0]) if "WIDTH" in entries else None
        height = int(entries["HEIGHT"][0]) if "HEIGHT" in entries else 1
        points = int(entries["POINTS"][0]) if "POINTS" in entries else None
    except (ValueError, IndexError):
        raise PCDError(f"{path}: WIDTH/HEIGHT/POINTS must be integers") from None
    if points is None:
        if width is None:
            raise PCDError(f"{path}: header has neither POINTS nor WIDTH")
        points = width * height
    if width is None:
        width, height = points, 1
    if width * height != points or points < 0:
        raise PCDError(f"{path}: WIDTH×HEIGHT = {width}×{height} does not match POINTS {points}")
    data_vals = entries["DATA"]
    data = data_vals[0].lower() if data_vals else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise PCDError(f"{path}: unsupported DATA encoding {data!r} "
                       "(expected ascii, binary or binary_compressed)")
    try:
        viewpoint = [float(v)
                     for v in entries.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])]
    except ValueError:
        raise PCDError(f"{path}: VIEWPOINT values must be numbers") from None
    version = entries.get("VERSION", [""])[0] if entries.get("VERSION") else ""
    return PCDHeader(fields=fields, sizes=sizes, types=types, counts=counts, width=width,
                     height=height, points=points, data=data, version=version,
                     viewpoint=viewpoint, data_offset=data_offset)


def read_pcd_header(path) -> PCDHeader:
    """Parse only the header of a PCD file."""
    path = str(path)
    with open(path, "rb") as f:
        raw = f.read(1 << 16)
    return _parse_header(raw, path)


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
def _decode_ascii(body: bytes, hdr: PCDHeader, path: str) -> np.ndarray:
    dtype = hdr.dtype()
    per_point = sum(hdr.counts)
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise PCDError(f"{path}: ASCII data contain non-text bytes") from None
    tokens = text.split()
    expected = hdr.points * per_point
    if len(tokens) < expected:
        raise PCDError(f"{path}: ASCII data hold {len(tokens)} values, expected "
                       f"{expected} ({hdr.points} points × {per_point}); file truncated?")
    if len(tokens) > expected:
        raise PCDError(f"{path}: ASCII data hold {len(tokens)} values, more than the "
                       f"{expected} declared ({hdr.points} points × {per_point})")
    out = np.zeros(hdr.points, dtype=dtype)
    if hdr.points == 0:
        return out
    table = np.asarray(tokens, dtype=object).reshape(hdr.points, per_point)
    col = 0
    for name, t, c in zip(dtype.names, hdr.types, hdr.counts):
        cols = table[:, col:col + c]
        col += c
        try:
            if t == "F":
                vals = cols.astype(np.float64)
            else:  # exact integers (uint64 does not survive a float64 round trip)
                vals = np.vectorize(int, otypes=[object])(cols) if cols.size else cols
                vals = np.asarray(vals, dtype=dtype[name].base)
        except (ValueError, OverflowError):
            raise PCDError(f"{path}: field {name!r} has a value that is not a valid "
                           f"{'number' if t == 'F' else 'integer'} for its type") from None
        out[name] = vals.reshape(out[name].shape).astype(dtype[name].base, copy=False)
    return out


def _decode_binary(body: bytes, hdr: PCDHeader, path: str) -> np.ndarray:
    dtype = hdr.dtype()
    need = hdr.points * dtype.itemsize
    if len(body) < need:
        raise PCDError(f"{path}: binary data are {len(body)} bytes, expected {need} "
                       f"({hdr.points} points × {dtype.itemsize} bytes); file truncated?")
    return np.frombuffer(body, dtype=dtype, count=hdr.points).copy()


def _decode_binary_compressed(body: bytes, hdr: PCDHeader, path: str) -> np.ndarray:
    dtype = hdr.dtype()
    if len(body) < 8:
        raise PCDError(f"{path}: binary_compressed data lack the 8-byte size prefix (truncated)")
    csize, usize = struct.unpack("<II", body[:8])
    need = hdr.points * dtype.itemsize
    if usize != need:
        raise PCDError(f"{path}: uncompressed size {usize} does not match {hdr.points} points × "
                       f"{dtype.itemsize} bytes = {need}")
    if len(body) - 8 < csize:
        raise PCDError(f"{path}: compressed block is {len(body) - 8} bytes, header declares "
                       f"{csize}; file truncated?")
    try:
        raw = lzf_decompress(body[8:8 + csize], usize)
    except ValueError as exc:
        raise PCDError(f"{path}: LZF decompression failed: {exc}") from None
    out = np.zeros(hdr.points, dtype=dtype)
    off = 0
    for name in dtype.names:
        fdt = dtype[name]
        nbytes = hdr.points * fdt.itemsize
        col = np.frombuffer(raw, dtype=fdt.base, count=nbytes // fdt.base.itemsize, offset=off)
        out[name] = col.reshape(out[name].shape)
        off += nbytes
    return out


def read_pcd(path) -> tuple[np.ndarray, PCDHeader]:
    """Read a PCD file into a structured array (one record per point) and its header.

    Raises :class:`PCDError` (a ``ValueError``) naming the file when the file is not a PCD file,
    is truncated, or its header is inconsistent.
    """
    path_s = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise PCDError(f"{path_s}: cannot read ({exc.strerror or exc})") from None
    hdr = _parse_header(raw, path_s)
    body = raw[hdr.data_offset:]
    if hdr.data == "ascii":
        cloud = _decode_ascii(body, hdr, path_s)
    elif hdr.data == "binary":
        cloud = _decode_binary(body, hdr, path_s)
    else:
        cloud = _decode_binary_compressed(body, hdr, path_s)
    return cloud, hdr


def _field_as_float(cloud: np.ndarray, name: str) -> np.ndarray:
    col = cloud[name]
    if col.ndim > 1:  # COUNT > 1: take the first element
        col = col[:, 0]
    return col.astype(np.float64)


def pcd_to_xyzi(cloud: np.ndarray, *, intensity_scale: float | str = "auto",
                remove_nan: bool = True, path: str = "<cloud>") -> tuple[np.ndarray, dict]:
    """Convert a structured cloud from :func:`read_pcd` to N×4 float32 ``[x, y, z, intensity]``.

    ``intensity`` is taken from a field named intensity / reflectance / remission / i (zeros if
    none). ``intensity_scale``: a divisor, or ``"auto"``: values already within [0, 1] are kept,
    values up to 255 are divided by 255, larger ones by their maximum; the result is clipped to
    [0, 1]. Points with a non-finite coordinate are dropped when ``remove_nan``.
    Returns ``(points, info)`` with ``info = {"intensity_field", "intensity_scale", "dropped"}``.
    """
    names = cloud.dtype.names or ()
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise PCDError(f"{path}: cloud has no {', '.join(missing)} field(s) "
                       f"(fields: {list(names)})")
    n = cloud.shape[0]
    pts = np.zeros((n, 4), dtype=np.float64)
    for j, c in enumerate(("x", "y", "z")):
        pts[:, j] = _field_as_float(cloud, c)
    ifield = next((f for f in _INTENSITY_NAMES if f in names), None)
    scale = 1.0
    if ifield is not None and n:
        inten = _field_as_float(cloud, ifield)
        if intensity_scale == "auto":
            finite = inten[np.isfinite(inten)]
            mx = float(finite.max()) if finite.size else 0.0
            scale = 1.0 if mx <= 1.0 else (255.0 if mx <= 255.0 else mx)
        else:
            scale = float(intensity_scale)
        pts[:, 3] = np.clip(np.nan_to_num(inten / scale, nan=0.0), 0.0, 1.0)
    dropped = 0
    if remove_nan:
        ok = np.isfinite(pts[:, :3]).all(axis=1)
        dropped = int(n - ok.sum())
        pts = pts[ok]
    return pts.astype(np.float32), {"intensity_field": ifield, "intensity_scale": scale,
                                    "dropped": dropped}


def load_pcd_xyzi(path, **kw) -> np.ndarray:
    """Read a PCD file straight to N×4 float32 ``[x, y, z, intensity ∈ [0, 1]]``."""
    cloud, _ = read_pcd(path)
    pts, _ = pcd_to_xyzi(cloud, path=str(path), **kw)
    return pts
