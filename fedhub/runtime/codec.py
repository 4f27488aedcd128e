"""msgpack codec: a metadata frame plus raw zero-copy frames for numpy arrays and torch tensors.

`encode(obj)` returns `(header, buffers)`: `header` is msgpack bytes in which every array is an
ext record `(frame index, dtype, shape)`, `buffers` are the arrays' memory, to be sent as
their own frames with `copy=False`. Putting a 4 MiB array inside msgpack costs ~6-10 ms of page
faults; a raw frame costs a pointer. Never pickle: only the types below can be encoded.

Supported: None, bool, int (64-bit), float, str, bytes, list/tuple (decoded as list), dict
(any encodable keys), numpy arrays (every dtype except object/void; non-contiguous arrays are
copied to C order) and numpy scalars, CPU torch tensors (detached; torch is imported only when
a tensor is seen), and actor handles.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Sequence

import msgpack
import numpy as np

from fedhub.runtime.errors import CodecError

# Receive limits, tied to the configured maximum message size (see `limits`).
MAX_FRAMES = 4096            # array frames of one message
MIN_HEADER_BYTES = 1 << 16   # the header limit never drops below this
# A msgpack byte can become ~64 bytes of Python objects (`\x80`: an empty dict); a header
# limited to max/64 therefore decodes into at most about the maximum message size.
HEADER_AMPLIFICATION = 64

EXT_NDARRAY = 1
EXT_TENSOR = 2
EXT_HANDLE = 3
EXT_NPSCALAR = 4

# Decoders for handle records are registered by the handle module (avoids an import cycle).
_handle_type: type | None = None
_handle_from_wire = None


def register_handle(cls: type, from_wire) -> None:
    """Let the codec encode `cls` instances (via `.to_wire()`) and decode them with `from_wire`."""
    global _handle_type, _handle_from_wire
    _handle_type, _handle_from_wire = cls, from_wire


def _array_record(arr: np.ndarray, buffers: list, pack) -> bytes:
    """The ext record of `arr` (its frame index, dtype, shape), packed by `pack` (the calling
    encoder's record Packer); its memory goes to `buffers`."""
    if arr.dtype.kind in "OV":
        raise CodecError(
            f"cannot encode a numpy array of dtype {arr.dtype}: object and structured dtypes "
            "are not supported (use plain numeric arrays or a dict of columns)"
        )
    if not arr.flags.c_contiguous:
        arr = np.ascontiguousarray(arr)  # made contiguous (a copy); ndim >= 1 is fine here
    # A flat uint8 view works for every dtype, incl. datetime64 and 0-d arrays.
    flat = arr.reshape(-1).view(np.uint8)
    buffers.append(flat)
    return pack((len(buffers) - 1, arr.dtype.str, list(arr.shape)))


def _tensor_record(t, buffers: list) -> bytes:
    if t.device.type != "cpu":
        raise CodecError(f"cannot encode a torch tensor on {t.device}; call .cpu() first")
    torch = sys.modules["torch"]
    t = t.detach()
    if not t.is_contiguous():
        t = t.contiguous()
    shape = list(t.shape)
    name = str(t.dtype).removeprefix("torch.")
    flat = t.reshape(-1)
    raw = flat.view(torch.uint8).numpy() if flat.numel() else np.empty(0, np.uint8)
    buffers.append(raw)
    return msgpack.packb((len(buffers) - 1, name, shape), use_bin_type=True)


class _Encoder:
    """A reusable msgpack Packer (one per thread: Packers are not thread-safe) whose `default`
    hook moves arrays out into `buffers`. Reusing it saves a Packer allocation per message."""

    def __init__(self):
        self.buffers: list = []
        self.packer = msgpack.Packer(default=self.default, use_bin_type=True, autoreset=True)
        # The arrays' records, packed apart (inside `default`, while `packer` is busy): one
        # Packer for all of them instead of a `packb` (and its Packer) per array.
        self.pack_record = msgpack.Packer(use_bin_type=True, autoreset=True).pack

    def default(self, obj):
        buffers = self.buffers
        if isinstance(obj, np.ndarray):
            return msgpack.ExtType(EXT_NDARRAY, _array_record(obj, buffers, self.pack_record))
        if isinstance(obj, np.generic):
            if obj.dtype.kind in "OV":
                raise CodecError(f"cannot encode numpy scalar of dtype {obj.dtype}")
            return msgpack.ExtType(
                EXT_NPSCALAR, msgpack.packb((obj.dtype.str, obj.tobytes()), use_bin_type=True)
            )
        torch = sys.modules.get("torch")
        if torch is not None and isinstance(obj, torch.Tensor):
            return msgpack.ExtType(EXT_TENSOR, _tensor_record(obj, buffers))
        if _handle_type is not None and isinstance(obj, _handle_type):
            return msgpack.ExtType(EXT_HANDLE, msgpack.packb(obj.to_wire(), use_bin_type=True))
        raise CodecError(
            f"cannot encode a value of type {type(obj).__module__}.{type(obj).__qualname__}: "
            "the runtime sends None/bool/int/float/str/bytes/list/tuple/dict, numpy arrays and "
            "scalars, CPU torch tensors and actor handles (convert dataclasses with "
            "dataclasses.asdict or .to_dict())"
        )


_encoders: dict[int, _Encoder] = {}


def encode(obj) -> tuple[bytes, list]:
    """Encode `obj` into a msgpack header and a list of raw buffers (not copied)."""
    tid = threading.get_ident()
    enc = _encoders.get(tid)
    if enc is None or enc.buffers:  # (non-empty: re-entered from a hook; use a fresh one)
        enc = _encoders[tid] = _Encoder()
    try:
        header = enc.packer.pack(obj)
    except CodecError:
        enc.packer.reset()
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        enc.packer.reset()
        raise CodecError(f"cannot encode value: {exc}") from None
    finally:
        buffers, enc.buffers = enc.buffers, []
    return header, buffers


def _torch_dtype(name: str):
    import torch  # lazy: only a process that receives a tensor pays for importing torch

    dt = getattr(torch, name, None)
    if not isinstance(dt, torch.dtype):
        raise CodecError(f"unknown torch dtype {name!r}")
    return torch, dt


def _buffer(frames: Sequence, index) -> memoryview:
    if not isinstance(index, int) or not 0 <= index < len(frames):
        raise CodecError(f"array record points to frame {index!r}, but {len(frames)} arrived")
    f = frames[index]
    return f.buffer if hasattr(f, "buffer") else memoryview(f)


def _shape(shape) -> tuple[tuple[int, ...], int]:
    """The record's shape, checked, and its element count."""
    if not isinstance(shape, list):
        raise CodecError(f"bad array shape {shape!r}")
    n = 1
    for s in shape:
        if not isinstance(s, int) or s < 0:
            raise CodecError(f"bad array shape {shape!r}")
        n *= s
    return tuple(shape), n


# The numpy dtypes of received records, by their string (`np.dtype(str)` costs about what the
# rest of a record's decoding does). Only accepted dtypes enter; bounded, as senders choose
# the strings.
DTYPE_MEMO: dict[str, np.dtype] = {}
DTYPE_MEMO_MAX = 256


def _numpy_dtype(name) -> np.dtype:
    dt = DTYPE_MEMO.get(name) if isinstance(name, str) else None
    if dt is not None:
        return dt
    try:
        dt = np.dtype(name)
    except TypeError:
        raise CodecError(f"unknown numpy dtype {name!r}") from None
    if dt.kind in "OV":
        raise CodecError(f"refusing numpy dtype {name!r}")
    if isinstance(name, str) and len(DTYPE_MEMO) < DTYPE_MEMO_MAX:
        DTYPE_MEMO[name] = dt
    return dt


def _ext_hook(frames: Sequence):
    def hook(code: int, data: bytes):
        if code == EXT_HANDLE:
            if _handle_from_wire is None:
                raise CodecError("actor handles cannot be decoded: runtime not imported")
            return _handle_from_wire(msgpack.unpackb(data, raw=False))
        try:
            rec = msgpack.unpackb(data, raw=False)
        except Exception as exc:
            raise CodecError(f"bad ext record: {exc}") from None
        if code == EXT_NPSCALAR:
            dtype, raw = rec
            return np.frombuffer(raw, dtype=np.dtype(dtype))[0]
        if code not in (EXT_NDARRAY, EXT_TENSOR) or not isinstance(rec, list) or len(rec) != 3:
            raise CodecError(f"unknown ext record type {code}")
        index, dtype, shape = rec
        shape, n = _shape(shape)
        buf = _buffer(frames, index)
        if code == EXT_NDARRAY:
            dt = _numpy_dtype(dtype)
            if len(buf) != n * dt.itemsize:
                raise CodecError(
                    f"frame {index} has {len(buf)} bytes, array {dtype}{list(shape)} needs "
                    f"{n * dt.itemsize}"
                )
            arr = np.frombuffer(buf, dtype=dt).reshape(shape)
            # ZeroMQ frames carry no alignment guarantee. A misaligned array computes
            # differently (numpy's matmul skips BLAS for it: 1-ulp differences that flipped
            # a near-tied greedy action and broke local/process determinism), so copy it.
            return arr if arr.flags.aligned else arr.copy()
        torch, dt = _torch_dtype(dtype)
        itemsize = torch.empty((), dtype=dt).element_size()
        if len(buf) != n * itemsize:
            raise CodecError(f"frame {index} has {len(buf)} bytes, tensor needs {n * itemsize}")
        if n == 0:
            return torch.empty(shape, dtype=dt)
        if buf.readonly:  # torch has no read-only tensors; zmq frames are writable, bytes not
            buf = bytearray(buf)
        return torch.frombuffer(buf, dtype=dt).reshape(shape)

    return hook


_NO_FRAMES_HOOK = _ext_hook(())  # the common case: a message without array frames


def header_limit(max_message_bytes: int) -> int:
    """The largest msgpack header accepted with messages of at most `max_message_bytes`."""
    return max(MIN_HEADER_BYTES, max_message_bytes // HEADER_AMPLIFICATION)


def decode(header, frames: Sequence = ()):
    """Decode a header produced by `encode`; `frames` are the raw buffers (bytes or zmq.Frame).

    Arrays are views on the received frames (zero-copy, writable when the frame is). Every
    declared length is bounded by the header's own size (msgpack's defaults for `unpackb`:
    a container cannot claim more elements than it has bytes), nesting by msgpack's stack
    (1024 levels); anything else that fails is a `CodecError`. Receivers check the header's
    size (`header_limit`) and the frame count (`MAX_FRAMES`) before calling this."""
    try:
        return msgpack.unpackb(
            header, ext_hook=_ext_hook(frames) if frames else _NO_FRAMES_HOOK, raw=False,
            strict_map_key=False,
        )
    except CodecError:
        raise
    except Exception as exc:  # msgpack raises several types on garbage
        raise CodecError(f"cannot decode message: {type(exc).__name__}: {exc}") from None


def roundtrip(obj):
    """Encode and decode `obj` with private copies of every buffer (local mode's "wire")."""
    header, buffers = encode(obj)
    return decode(header, [bytearray(memoryview(b).cast("B")) for b in buffers])
