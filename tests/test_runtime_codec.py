"""Codec round trips: nested containers, every project dtype, 0-d/empty/non-contiguous/large
arrays, torch tensors, and clear errors for what cannot travel."""

import msgpack
import numpy as np
import pytest

from fedhub.runtime import codec
from fedhub.runtime.errors import CodecError
from fedhub.runtime.handle import ActorHandle

DTYPES = ["float32", "float64", "float16", "int8", "int16", "int32", "int64", "uint8",
          "uint16", "uint32", "uint64", "bool", "complex64", ">f4", "datetime64[ms]", "U7"]


def wire(obj):
    """Encode, then decode from frames that are private bytes (as a receiver would see)."""
    header, buffers = codec.encode(obj)
    frames = [bytes(memoryview(b).cast("B")) for b in buffers]
    return codec.decode(header, frames), header, buffers


def test_nested_containers_and_scalars_round_trip():
    obj = {"a": [1, 2.5, "x", b"\x00\xff", None, True], "b": {"c": {"d": [[], {}]}}, 7: -3,
           "big": 2**63 - 1, "neg": -(2**63)}
    out, _, buffers = wire(obj)
    assert out == obj
    assert buffers == []


def test_tuples_become_lists():
    out, _, _ = wire({"t": (1, (2, 3))})
    assert out == {"t": [1, [2, 3]]}


@pytest.mark.parametrize("dtype", DTYPES)
def test_every_dtype_round_trips_as_a_raw_frame(dtype):
    rng = np.random.default_rng(0)
    a = (rng.standard_normal((3, 5)) * 100).astype(dtype)
    out, header, buffers = wire({"x": a})
    assert out["x"].dtype == a.dtype and out["x"].shape == a.shape
    np.testing.assert_array_equal(out["x"], a)
    assert len(buffers) == 1 and len(header) < 100  # the data is not inside msgpack


@pytest.mark.parametrize("a", [np.array(3.5, np.float32), np.zeros((0,), np.float32),
                               np.zeros((4, 0, 2), np.int64), np.array(True)],
                         ids=["0d", "empty", "empty3d", "0d-bool"])
def test_zero_d_and_empty_arrays(a):
    out, _, _ = wire([a])
    assert out[0].shape == a.shape and out[0].dtype == a.dtype
    np.testing.assert_array_equal(out[0], a)


def test_non_contiguous_arrays_are_made_contiguous():
    base = np.arange(60, dtype=np.float32).reshape(6, 10)
    views = [base[:, ::3], base.T, base[::2, 1:4]]
    out, _, _ = wire(views)
    for got, want in zip(out, views, strict=True):
        assert got.flags.c_contiguous
        np.testing.assert_array_equal(got, want)


def test_numpy_scalars_keep_their_dtype():
    vals = [np.float32(1.5), np.int64(-7), np.bool_(True), np.uint8(200)]
    out, _, _ = wire(vals)
    assert [type(v) for v in out] == [type(v) for v in vals]
    assert out == vals


def test_large_array_is_zero_copy_on_encode():
    a = np.ones(17 * 2**20 // 4 * 4, dtype=np.float32)  # 68 MiB
    header, buffers = codec.encode({"big": a})
    assert np.shares_memory(np.asarray(buffers[0]), a)
    out = codec.decode(header, buffers)
    assert out["big"].nbytes >= 64 * 2**20
    np.testing.assert_array_equal(out["big"][-3:], a[-3:])


def test_decoded_arrays_are_writable_private_copies_in_roundtrip():
    a = np.arange(5.0)
    out = codec.roundtrip(a)
    out[0] = 99
    assert a[0] == 0 and out.flags.writeable


def test_torch_tensors_round_trip():
    torch = pytest.importorskip("torch")
    ts = {"f": torch.randn(3, 4), "b": torch.ones(2, dtype=torch.bfloat16), "i": torch.arange(5),
          "bool": torch.tensor([True, False]), "0d": torch.tensor(2.0),
          "empty": torch.zeros(0, 3), "nc": torch.randn(4, 6).t(),
          "grad": torch.ones(2, requires_grad=True)}
    out, _, buffers = wire(ts)
    assert len(buffers) == len(ts)
    for k, t in ts.items():
        assert isinstance(out[k], torch.Tensor) and out[k].dtype == t.dtype
        assert out[k].shape == t.shape
        assert torch.equal(out[k], t.detach())


def test_handles_round_trip():
    h = ActorHandle("c0", "ipc:///tmp/x/c0", "pkg.mod:Cls")
    out, _, _ = wire({"peer": h, "peers": [h, h]})
    assert out["peer"] == h and isinstance(out["peers"][1], ActorHandle)


@pytest.mark.parametrize("bad", [{1, 2}, object(), np.array([object()]), 2**64,
                                 np.zeros(2, dtype=[("a", "f4")])],
                         ids=["set", "object", "object-array", "int-overflow", "structured"])
def test_unencodable_values_fail_with_a_clear_message(bad):
    with pytest.raises(CodecError, match="cannot encode"):
        codec.encode({"x": bad})


def test_decode_rejects_garbage_and_missing_frames():
    header, _ = codec.encode({"a": np.zeros(4, np.float32)})
    with pytest.raises(CodecError, match="frame"):
        codec.decode(header, [])          # the array's frame is missing
    with pytest.raises(CodecError, match="needs"):
        codec.decode(header, [b"\x00" * 3])  # wrong size
    with pytest.raises(CodecError):
        codec.decode(b"\xc1\xc1\xc1")  # reserved msgpack byte
    bad = msgpack.packb(msgpack.ExtType(codec.EXT_NDARRAY, msgpack.packb([0, "O", [1]])))
    with pytest.raises(CodecError, match="refusing"):
        codec.decode(bad, [b"12345678"])


def test_the_dtype_memo_stays_bounded_and_never_admits_a_refused_dtype():
    # A sender chooses the dtype strings: hundreds of distinct valid ones all decode, the memo
    # stops growing at its bound, and a refused dtype is refused every time it comes.
    for width in range(1, 400):
        rec = msgpack.packb(msgpack.ExtType(codec.EXT_NDARRAY, msgpack.packb([0, f"<U{width}", [1]])))
        out = codec.decode(rec, [np.array(["x"], f"<U{width}").view(np.uint8).tobytes()])
        assert out.dtype == np.dtype(f"<U{width}") and out[0] == "x"
    assert len(codec.DTYPE_MEMO) <= codec.DTYPE_MEMO_MAX
    for name in ("O", "|O", "V8", "<f4"):
        rec = msgpack.packb(msgpack.ExtType(codec.EXT_NDARRAY, msgpack.packb([0, name, [1]])))
        if name == "<f4":
            assert codec.decode(rec, [b"\x00" * 4]).dtype == np.float32
            continue
        for _ in range(2):
            with pytest.raises(CodecError, match="refusing"):
                codec.decode(rec, [b"\x00" * 8])
        assert name not in codec.DTYPE_MEMO


def test_arrays_from_misaligned_frames_decode_aligned():
    # Prepare: a frame whose payload starts at an odd address, as ZeroMQ frames may.
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    header, buffers = codec.encode(a)
    raw = bytearray(1 + a.nbytes)
    raw[1:] = bytes(memoryview(buffers[0]).cast("B"))
    misaligned = memoryview(raw)[1:]
    assert not np.frombuffer(misaligned, dtype=np.float32).flags.aligned
    # Execute
    out = codec.decode(header, [misaligned])
    # Assert: aligned (numpy computes on misaligned data without BLAS, with other rounding)
    assert out.flags.aligned and np.array_equal(out, a)
