"""Wire protocol of the bench: array samples and JSON messages.

Pure module (no zenoh, no clock besides the default publish stamp): a node
encodes an array into ``(payload, attachment)`` and hands both to the bus; a
receiver decodes them back into a :class:`Sample` and rejects anything
malformed with a :class:`WireError` naming the reason.

* payload: raw little-endian, C-order array bytes;
* attachment: a fixed 64-byte header, ``struct`` format :data:`HEADER_FORMAT`:

  ========  =====  ==============================================
  field     type   meaning
  ========  =====  ==============================================
  magic     4s     ``b"GHST"``
  version   u16    :data:`PROTOCOL_VERSION`
  dtype     u8     code from :data:`DTYPE_CODES`
  ndim      u8     0..4
  shape     4 u32  unused trailing dimensions are 0
  frame     u64    frame counter of the source
  t_exp     i64    start of exposure, ns since the Unix epoch
  t_read    i64    end of detector readout, ns
  t_pub     i64    publication, ns
  t_aux     i64    spare stamp (e.g. RTC compute end), ns, 0 if unused
  ========  =====  ==============================================

A *batch* carries several samples of one stream in one message: the
attachment is their headers one after the other (a multiple of 64 bytes),
the payload their payloads in the same order (:func:`encode_batch`,
:func:`split`). A message of one sample is the one-sample batch, so every
receiver reads both the same way (:func:`decode_all`).

Control, configuration, state and event messages are JSON
(:func:`encode_json` / :func:`decode_json`) and carry no attachment.
"""

from __future__ import annotations

import enum
import json
import math
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

PROTOCOL_VERSION = 1
MAGIC = b"GHST"
MAX_NDIM = 4
HEADER_FORMAT = "<4sHBB4IQqqqq"
HEADER_SIZE = struct.calcsize(HEADER_FORMAT)
_HEADER = struct.Struct(HEADER_FORMAT)
_IDENTITY = struct.Struct("<Q16xq")  # frame (offset 24) and t_pub (offset 48) of the header
_IDENTITY_OFFSET = 24

DTYPE_CODES: dict[np.dtype, int] = {
    np.dtype("<f4"): 1,
    np.dtype("<f8"): 2,
    np.dtype("<u2"): 3,
    np.dtype("<u4"): 4,
    np.dtype("<i4"): 5,
    np.dtype("u1"): 6,
    np.dtype("<c8"): 7,
}
CODE_DTYPES: dict[int, np.dtype] = {code: dt for dt, code in DTYPE_CODES.items()}


class Reason(str, enum.Enum):
    """Why a received message was rejected."""

    BAD_HEADER = "bad_header"
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"
    BAD_DTYPE = "bad_dtype"
    BAD_SIZE = "bad_size"
    DTYPE_MISMATCH = "dtype_mismatch"
    SHAPE_MISMATCH = "shape_mismatch"
    NONFINITE = "nonfinite"
    BAD_JSON = "bad_json"
    CALLBACK_ERROR = "callback_error"
    STALE = "stale"  # older than its consumer accepts (a DM command past the watchdog's age)


class WireError(ValueError):
    """A message that does not follow the wire protocol.

    Parameters
    ----------
    reason : Reason
        Machine-readable cause, used as the key of :class:`RejectCounter`.
    detail : str, optional
        Human-readable explanation.
    """

    def __init__(self, reason: Reason, detail: str = "") -> None:
        super().__init__(f"{reason.value}: {detail}" if detail else reason.value)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True, eq=False)
class Sample:
    """One decoded array sample with its frame counter and time stamps.

    Attributes
    ----------
    array : numpy.ndarray
        The array, read-only when decoded from immutable bytes.
    frame : int
        Frame counter assigned by the source.
    t_exposure_ns, t_readout_ns, t_publish_ns, t_aux_ns : int
        Time stamps in ns since the Unix epoch (``t_aux_ns`` = 0 if unused).
    key : str
        Key expression the sample arrived on ("" when decoded off the bus).
    """

    array: np.ndarray
    frame: int
    t_exposure_ns: int
    t_readout_ns: int
    t_publish_ns: int
    t_aux_ns: int = 0
    key: str = ""

    @property
    def dtype(self) -> np.dtype:
        """Data type of :attr:`array`."""
        return self.array.dtype

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of :attr:`array`."""
        return self.array.shape


def wire_dtype(dtype: npt.DTypeLike) -> np.dtype:
    """Little-endian wire dtype for ``dtype``, or raise ``WireError(BAD_DTYPE)``."""
    dt = np.dtype(dtype)
    dt = dt.newbyteorder("<") if dt.itemsize > 1 else dt
    if dt not in DTYPE_CODES:
        raise WireError(Reason.BAD_DTYPE, f"dtype {np.dtype(dtype)} is not on the wire")
    return dt


def encode(
    array: np.ndarray,
    frame: int,
    t_exposure_ns: int,
    t_readout_ns: int,
    t_publish_ns: int | None = None,
    t_aux_ns: int = 0,
) -> tuple[bytes, bytes]:
    """Encode an array sample into payload and attachment bytes.

    Parameters
    ----------
    array : numpy.ndarray
        At most 4 dimensions, dtype among :data:`DTYPE_CODES` (any byte order;
        converted to little-endian C order if needed).
    frame : int
        Frame counter, 0 <= frame < 2**64.
    t_exposure_ns, t_readout_ns : int
        Exposure start and readout end, ns since the Unix epoch.
    t_publish_ns : int, optional
        Publication stamp; ``time.time_ns()`` now when omitted.
    t_aux_ns : int, optional
        Spare stamp, 0 when unused.

    Returns
    -------
    payload : bytes
        Raw little-endian C-order array bytes.
    attachment : bytes
        The :data:`HEADER_SIZE`-byte header.

    Raises
    ------
    WireError
        ``BAD_DTYPE`` for an unsupported dtype, ``BAD_HEADER`` for more than
        4 dimensions.
    """
    arr = np.asarray(array)
    dt = wire_dtype(arr.dtype)
    if arr.ndim > MAX_NDIM:
        raise WireError(Reason.BAD_HEADER, f"ndim {arr.ndim} > {MAX_NDIM}")
    arr = np.asarray(arr, dtype=dt, order="C")
    shape = tuple(arr.shape) + (0,) * (MAX_NDIM - arr.ndim)
    if t_publish_ns is None:
        t_publish_ns = time.time_ns()
    attachment = _HEADER.pack(
        MAGIC, PROTOCOL_VERSION, DTYPE_CODES[dt], arr.ndim, *shape,
        frame, t_exposure_ns, t_readout_ns, t_publish_ns, t_aux_ns,
    )
    return arr.tobytes(), attachment


def decode(
    payload: bytes | bytearray | memoryview,
    attachment: bytes | None,
    expect: tuple[npt.DTypeLike, tuple[int, ...]] | None = None,
    key: str = "",
) -> Sample:
    """Decode payload and attachment bytes back into a :class:`Sample`.

    Parameters
    ----------
    payload : bytes-like
        Raw array bytes.
    attachment : bytes or None
        The header; ``None`` is rejected as ``BAD_HEADER``.
    expect : (dtype, shape), optional
        Reject unless the sample has exactly this dtype and shape.
    key : str, optional
        Key expression to record in the sample.

    Returns
    -------
    Sample
        The array is a zero-copy view of ``payload``.

    Raises
    ------
    WireError
        With reason ``BAD_HEADER``, ``BAD_MAGIC``, ``BAD_VERSION``,
        ``BAD_DTYPE``, ``BAD_SIZE``, ``DTYPE_MISMATCH`` or ``SHAPE_MISMATCH``.
    """
    if attachment is None or len(attachment) != HEADER_SIZE:
        size = None if attachment is None else len(attachment)
        raise WireError(Reason.BAD_HEADER, f"header of {size} bytes, expected {HEADER_SIZE}")
    magic, version, code, ndim, *rest = _HEADER.unpack(attachment)
    dims, (frame, t_exp, t_read, t_pub, t_aux) = rest[:MAX_NDIM], rest[MAX_NDIM:]
    if magic != MAGIC:
        raise WireError(Reason.BAD_MAGIC, f"magic {magic!r}")
    if version != PROTOCOL_VERSION:
        raise WireError(Reason.BAD_VERSION, f"version {version}, expected {PROTOCOL_VERSION}")
    if code not in CODE_DTYPES:
        raise WireError(Reason.BAD_DTYPE, f"dtype code {code}")
    if ndim > MAX_NDIM:
        raise WireError(Reason.BAD_HEADER, f"ndim {ndim} > {MAX_NDIM}")
    dt = CODE_DTYPES[code]
    shape = tuple(int(n) for n in dims[:ndim])
    expected_size = math.prod(shape) * dt.itemsize
    if len(payload) != expected_size:
        raise WireError(
            Reason.BAD_SIZE, f"payload {len(payload)} B, shape {shape} x {dt} needs {expected_size} B"
        )
    if expect is not None:
        want_dtype, want_shape = np.dtype(expect[0]), tuple(expect[1])
        if dt != want_dtype:
            raise WireError(Reason.DTYPE_MISMATCH, f"got {dt}, expected {want_dtype}")
        if shape != want_shape:
            raise WireError(Reason.SHAPE_MISMATCH, f"got {shape}, expected {want_shape}")
    array = np.frombuffer(payload, dtype=dt).reshape(shape)
    return Sample(array, frame, t_exp, t_read, t_pub, t_aux, key)


def encode_batch(items: list[tuple[bytes, bytes]]) -> tuple[bytes, bytes]:
    """One message of the encoded samples ``items`` (``(payload, attachment)`` pairs of one stream, in order)."""
    return b"".join(p for p, _ in items), b"".join(a for _, a in items)


def split(payload: bytes | bytearray | memoryview, attachment: bytes | None
          ) -> list[tuple[memoryview | bytes | bytearray, bytes | None]]:
    """The ``(payload, attachment)`` of each sample of a message (one sample, or a batch).

    A one-sample message comes back as it is (:func:`decode` checks it). A batch's
    headers must each name a wire dtype and at most 4 dimensions, and their
    payload sizes add up to the payload's: otherwise the whole batch is rejected.

    Raises
    ------
    WireError
        ``BAD_HEADER``, ``BAD_MAGIC``, ``BAD_DTYPE`` or ``BAD_SIZE`` for a malformed batch.
    """
    if attachment is None or len(attachment) <= HEADER_SIZE:
        return [(payload, attachment)]
    if len(attachment) % HEADER_SIZE:
        raise WireError(Reason.BAD_HEADER, f"batch header of {len(attachment)} bytes, not a multiple of {HEADER_SIZE}")
    view = memoryview(payload)
    parts: list[tuple[memoryview | bytes | bytearray, bytes | None]] = []
    offset = 0
    for h in range(0, len(attachment), HEADER_SIZE):
        header = attachment[h:h + HEADER_SIZE]
        magic, _version, code, ndim, *rest = _HEADER.unpack(header)
        if magic != MAGIC:
            raise WireError(Reason.BAD_MAGIC, f"magic {magic!r} in a batch")
        if code not in CODE_DTYPES or ndim > MAX_NDIM:
            raise WireError(Reason.BAD_DTYPE if code not in CODE_DTYPES else Reason.BAD_HEADER,
                            f"dtype code {code}, ndim {ndim} in a batch")
        size = math.prod(rest[:ndim]) * CODE_DTYPES[code].itemsize
        parts.append((view[offset:offset + size], header))
        offset += size
    if offset != len(view):
        raise WireError(Reason.BAD_SIZE, f"batch payload {len(view)} B, its headers need {offset} B")
    return parts


def decode_all(payload: bytes | bytearray | memoryview, attachment: bytes | None,
               expect: tuple[npt.DTypeLike, tuple[int, ...]] | None = None, key: str = "") -> list[Sample]:
    """Every sample of a message (:func:`split`, then :func:`decode`); one bad sample rejects the message."""
    return [decode(p, a, expect, key) for p, a in split(payload, attachment)]


def identity(attachment: bytes | None) -> tuple[int, int] | None:
    """``(frame, t_publish_ns)`` of a header, without decoding the sample; None if it has the wrong size.

    Two copies of one sample (e.g. its Zenoh and local-link copies) have the same identity.
    """
    if attachment is None or len(attachment) != HEADER_SIZE:
        return None
    return _IDENTITY.unpack_from(attachment, _IDENTITY_OFFSET)


def has_nonfinite(array: np.ndarray) -> bool:
    """True if a floating or complex array holds a NaN or an infinity.

    A real array is summed first: a sum of finite values is finite unless it
    overflows, and a NaN or an infinity makes it non-finite, so one reduction
    clears the usual case, twice as fast as the element-wise test, and only a
    non-finite sum is checked element by element.
    """
    arr = np.asarray(array)
    kind = arr.dtype.kind
    if kind == "f":
        with np.errstate(over="ignore", invalid="ignore"):  # bad data is counted, not warned about
            if math.isfinite(float(np.add.reduce(arr, axis=None))):
                return False
    if kind not in "fc":
        return False
    return not bool(np.isfinite(arr).all())


class RejectCounter:
    """Thread-safe count of rejected messages per reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def count(self, reason: Reason | str) -> None:
        """Add one rejection for ``reason``."""
        name = reason.value if isinstance(reason, Reason) else str(reason)
        with self._lock:
            self._counts[name] += 1

    @property
    def total(self) -> int:
        """Total number of rejections."""
        with self._lock:
            return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """Snapshot ``{reason: count}``."""
        with self._lock:
            return dict(self._counts)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, enum.Enum):
        return obj.value
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def encode_json(obj: Any) -> bytes:
    """Encode a control/config/state/event message as compact UTF-8 JSON.

    numpy scalars and arrays become numbers and lists. NaN and infinities are
    refused (``ValueError``) so that every reader, Foxglove included, can parse
    the message; sanitise telemetry before sending.
    """
    return json.dumps(obj, default=_json_default, allow_nan=False, separators=(",", ":")).encode()


def decode_json(data: bytes | bytearray | memoryview | None) -> Any:
    """Decode a JSON message; empty or ``None`` gives ``None``.

    Raises
    ------
    WireError
        ``BAD_JSON`` if the bytes are not UTF-8 JSON.
    """
    if data is None or len(data) == 0:
        return None
    try:
        return json.loads(bytes(data))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(Reason.BAD_JSON, str(exc)) from exc
