"""Depth and mask decoders: round trips, every rejection, and fuzzing with random bytes."""

from __future__ import annotations

import base64
import contextlib
import io
import struct
import warnings
import zlib
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from service.codecs import depth as codec
from service.errors import (
    DecodeError,
    GraspServiceError,
    InvalidFieldError,
    PayloadTooLargeError,
)

MAX_PIXELS = 64 * 64
FUZZ_EXAMPLES = 150


def _depth_mm(height: int = 6, width: int = 8) -> np.ndarray:
    return (np.arange(height * width, dtype=np.uint16).reshape(height, width) * 7 + 400)


def _png(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def _tiff(array: np.ndarray, compression: str | None = None) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="TIFF", compression=compression)
    return buffer.getvalue()


def _npy(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


def _png_claiming(width: int, height: int, bit_depth: int = 16, colour_type: int = 0) -> bytes:
    """A tiny, valid-looking PNG whose IHDR claims ``width`` x ``height`` pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    chunk += struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    idat = zlib.compress(b"\x00" * 1024)
    chunk += struct.pack(">I", len(idat)) + b"IDAT" + idat
    chunk += struct.pack(">I", zlib.crc32(b"IDAT" + idat))
    return codec.PNG_SIGNATURE + chunk


# --------------------------------------------------------------------------- base64


def test_base64_round_trip_ignores_whitespace() -> None:
    payload = b"\x00\x01depth"
    text = base64.b64encode(payload).decode()
    assert codec.decode_base64(text[:4] + "\n" + text[4:], field="depth.data") == payload


def test_base64_rejects_bad_alphabet_naming_field() -> None:
    with pytest.raises(DecodeError, match=r"^depth\.data: is not valid base64"):
        codec.decode_base64("not*base64!", field="depth.data")


def test_base64_rejects_empty() -> None:
    with pytest.raises(DecodeError, match="empty"):
        codec.decode_base64("   ", field="depth.data")


# --------------------------------------------------------------------------- PNG


def test_png16_round_trip() -> None:
    depth = _depth_mm()
    decoded = codec.decode_png_depth(_png(depth), max_pixels=MAX_PIXELS)
    assert decoded.dtype == np.uint16
    np.testing.assert_array_equal(decoded, depth)


def test_png_8bit_is_rejected_naming_bit_depth() -> None:
    with pytest.raises(InvalidFieldError, match="16-bit grayscale, got 8-bit grayscale") as info:
        codec.decode_png_depth(_png(np.zeros((4, 4), np.uint8)), max_pixels=MAX_PIXELS)
    assert info.value.field == "depth.data"


def test_png_rgb_is_rejected_naming_colour_type() -> None:
    with pytest.raises(InvalidFieldError, match="8-bit RGB"):
        codec.decode_png_depth(_png(np.zeros((4, 4, 3), np.uint8)), max_pixels=MAX_PIXELS)


def test_png_decompression_bomb_is_rejected_from_header() -> None:
    bomb = _png_claiming(100_000, 100_000)
    assert len(bomb) < 200
    with pytest.raises(PayloadTooLargeError, match="100000x100000"):
        codec.decode_png_depth(bomb, max_pixels=4096 * 4096)


def test_png_over_pixel_limit_is_413() -> None:
    with pytest.raises(PayloadTooLargeError):
        codec.decode_png_depth(_png(_depth_mm(10, 10)), max_pixels=99)


def test_png_truncated_is_400() -> None:
    data = _png(np.random.default_rng(0).integers(0, 60000, (32, 32), dtype=np.uint16))
    with pytest.raises(DecodeError, match="truncated or corrupt"):
        codec.decode_png_depth(data[: len(data) // 2], max_pixels=MAX_PIXELS)


def test_png_truncated_inside_header_is_400() -> None:
    with pytest.raises(DecodeError, match="truncated before its header"):
        codec.decode_png_depth(_png(_depth_mm())[:20], max_pixels=MAX_PIXELS)


def test_png_bad_signature_is_400() -> None:
    with pytest.raises(DecodeError, match="not a PNG"):
        codec.decode_png_depth(b"GIF89a" + b"\x00" * 40, max_pixels=MAX_PIXELS)


def test_pillow_bomb_guard_is_mapped_to_413(monkeypatch: pytest.MonkeyPatch) -> None:
    # Our limit above Pillow's: Pillow's own guard fires and must become a 413, not a 500
    # (a mask PNG and a depth TIFF are decoded by Pillow).
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 10)
    with pytest.raises(PayloadTooLargeError, match="too large to decode"):
        codec.decode_mask(_png(np.ones((8, 8), np.uint8)), (8, 8), max_pixels=MAX_PIXELS)
    with pytest.raises(PayloadTooLargeError, match="too large to decode"):
        codec.decode_tiff_depth(_tiff(_depth_mm(8, 8)), max_pixels=MAX_PIXELS)


def test_pillow_bomb_warning_as_error_is_413(monkeypatch: pytest.MonkeyPatch) -> None:
    # Between Pillow's limit and twice it Pillow only warns; where warnings are errors
    # (this suite) the warning is raised and must still become a 413.
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 40)
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        with pytest.raises(PayloadTooLargeError):
            codec.decode_mask(_png(np.ones((8, 8), np.uint8)), (8, 8), max_pixels=MAX_PIXELS)


def test_pillow_bomb_warning_ignored_still_decodes(monkeypatch: pytest.MonkeyPatch) -> None:
    # Where warnings are only logged, our own limit (here above Pillow's) decides.
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 40)
    depth = _depth_mm(8, 8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        decoded = codec.decode_png_depth(_png(depth), max_pixels=MAX_PIXELS)
    np.testing.assert_array_equal(decoded, depth)


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return (struct.pack(">I", len(payload)) + kind + payload
            + struct.pack(">I", zlib.crc32(kind + payload)))


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _png16_filtered(depth: np.ndarray, filters: list[int], interlace: int = 0,
                    idat_parts: int = 1) -> bytes:
    """A 16-bit grayscale PNG of ``depth`` whose row i uses scanline filter
    ``filters[i % len(filters)]`` (0 None, 1 Sub, 2 Up, 3 Average, 4 Paeth), its image
    data split over ``idat_parts`` IDAT chunks: an encoder independent of Pillow's."""
    height, width = depth.shape
    rows = depth.astype(">u2").view(np.uint8).reshape(height, 2 * width).astype(int)
    raw = bytearray()
    prior = [0] * (2 * width)
    for i, row in enumerate(rows.tolist()):
        kind = filters[i % len(filters)]
        line = []
        for j, x in enumerate(row):
            a = row[j - 2] if j >= 2 else 0
            b = prior[j]
            c = prior[j - 2] if j >= 2 else 0
            predictor = (0, a, b, (a + b) // 2, _paeth(a, b, c))[kind]
            line.append((x - predictor) % 256)
        raw.append(kind)
        raw.extend(line)
        prior = row
    data = zlib.compress(bytes(raw))
    step = len(data) // idat_parts + 1
    out = codec.PNG_SIGNATURE + _chunk(
        b"IHDR", struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, interlace))
    out += _chunk(b"tEXt", b"Comment\x00depth in millimetres")
    for start in range(0, len(data), step):
        out += _chunk(b"IDAT", data[start:start + step])
    return out + _chunk(b"IEND", b"")


@pytest.mark.parametrize("filters", [[0], [1], [2], [3], [4], [0, 1, 2, 3, 4]])
def test_the_direct_png_reader_undoes_every_scanline_filter(filters: list[int]) -> None:
    depth = np.random.default_rng(len(filters) * 7 + filters[0]).integers(
        0, 65536, (9, 13)).astype(np.uint16)
    depth[3:6, 4:9] = 700  # a flat patch: small filtered values
    data = _png16_filtered(depth, filters, idat_parts=3)
    decoded = codec.decode_png_depth(data, max_pixels=MAX_PIXELS)
    assert decoded.dtype == np.uint16 and decoded.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(decoded, depth)
    np.testing.assert_array_equal(np.array(Image.open(io.BytesIO(data))), depth)


def test_the_direct_png_reader_reads_pillows_own_files() -> None:
    depth = np.random.default_rng(3).integers(0, 65536, (48, 40)).astype(np.uint16)
    np.testing.assert_array_equal(codec.decode_png_depth(_png(depth), max_pixels=MAX_PIXELS),
                                  depth)


def test_a_png_chunk_with_a_bad_crc_is_400() -> None:
    data = bytearray(_png16_filtered(_depth_mm(), [1]))
    data[-30] ^= 0xFF  # inside the last IDAT's payload
    with pytest.raises(DecodeError, match="bad CRC") as info:
        codec.decode_png_depth(bytes(data), max_pixels=MAX_PIXELS)
    assert info.value.field == "depth.data"


def test_png_image_data_short_of_its_header_is_400() -> None:
    data = _png16_filtered(_depth_mm(6, 8), [0])
    ihdr = struct.pack(">IIBBBBB", 8, 7, 16, 0, 0, 0, 0)  # one row more than it holds
    lying = codec.PNG_SIGNATURE + _chunk(b"IHDR", ihdr) + data[8 + 25:]
    with pytest.raises(DecodeError, match="short"):
        codec.decode_png_depth(lying, max_pixels=MAX_PIXELS)


def test_an_unknown_scanline_filter_is_400() -> None:
    good = _png16_filtered(_depth_mm(2, 3), [0])
    raw = bytes([7]) + bytes(6) + bytes([0]) + bytes(6)
    bad = good[:8 + 25] + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b"")
    with pytest.raises(DecodeError, match="scanline filter"):
        codec.decode_png_depth(bad, max_pixels=MAX_PIXELS)


def test_an_interlaced_png_is_left_to_pillow(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.codecs.png16 import read_png_gray16

    data = _png16_filtered(_depth_mm(), [0], interlace=1)
    assert read_png_gray16(data, 8, 6, field="depth.data") is None
    calls = []
    real = codec._open_with_pillow

    def spy(*args, **kwargs):
        calls.append(args[1])
        return real(*args, **kwargs)

    monkeypatch.setattr(codec, "_open_with_pillow", spy)
    with contextlib.suppress(DecodeError):  # the bytes are not really Adam7-ordered
        codec.decode_png_depth(data, max_pixels=MAX_PIXELS)
    assert calls == ["PNG"]


# --------------------------------------------------------------------------- TIFF


@pytest.mark.parametrize("compression", [None, "tiff_deflate"])
def test_tiff16_round_trip(compression: str | None) -> None:
    depth = _depth_mm()
    decoded = codec.decode_tiff_depth(_tiff(depth, compression), max_pixels=MAX_PIXELS)
    assert decoded.dtype == np.uint16
    np.testing.assert_array_equal(decoded, depth)


def test_tiff_float32_metres_round_trip() -> None:
    depth_m = _depth_mm().astype(np.float32) / 1000
    decoded = codec.decode_tiff_depth(_tiff(depth_m), max_pixels=MAX_PIXELS)
    assert decoded.dtype == np.float32
    np.testing.assert_array_equal(decoded, depth_m)


def test_tiff_8bit_is_rejected() -> None:
    with pytest.raises(InvalidFieldError, match="got mode L"):
        codec.decode_tiff_depth(_tiff(np.zeros((4, 4), np.uint8)), max_pixels=MAX_PIXELS)


def test_tiff_over_pixel_limit_is_413_before_decoding() -> None:
    with pytest.raises(PayloadTooLargeError):
        codec.decode_tiff_depth(_tiff(_depth_mm(10, 10)), max_pixels=99)


def test_tiff_truncated_is_400() -> None:
    data = _tiff(np.random.default_rng(1).integers(0, 60000, (32, 32), dtype=np.uint16))
    with pytest.raises(DecodeError):
        codec.decode_tiff_depth(data[: len(data) // 3], max_pixels=MAX_PIXELS)


# --------------------------------------------------------------------------- NPY


@pytest.mark.parametrize("dtype", ["<u2", ">u2", "<f4", ">f4"])
def test_npy_round_trip_any_byte_order(dtype: str) -> None:
    depth = _depth_mm().astype(dtype)
    decoded = codec.decode_npy_depth(_npy(depth), max_pixels=MAX_PIXELS)
    assert decoded.dtype.isnative
    np.testing.assert_array_equal(decoded, depth)


def test_npy_fortran_order_round_trip() -> None:
    depth = np.asfortranarray(_depth_mm())
    np.testing.assert_array_equal(codec.decode_npy_depth(_npy(depth), max_pixels=MAX_PIXELS),
                                  depth)


def test_npy_object_dtype_is_400_and_never_unpickled() -> None:
    data = _npy(np.array([[object()]], dtype=object), allow_pickle=True)
    with pytest.raises(DecodeError, match="Python objects"):
        codec.decode_npy_depth(data, max_pixels=MAX_PIXELS)


@pytest.mark.parametrize("dtype", [np.float64, np.int32, np.uint8, np.bool_])
def test_npy_wrong_dtype_is_422(dtype: type) -> None:
    with pytest.raises(InvalidFieldError, match="dtype must be uint16 or float32"):
        codec.decode_npy_depth(_npy(np.zeros((4, 4), dtype)), max_pixels=MAX_PIXELS)


def test_npy_3d_is_422() -> None:
    with pytest.raises(InvalidFieldError, match="2-D"):
        codec.decode_npy_depth(_npy(np.zeros((2, 4, 4), np.uint16)), max_pixels=MAX_PIXELS)


def test_npy_truncated_is_400() -> None:
    data = _npy(_depth_mm())
    with pytest.raises(DecodeError, match="header needs"):
        codec.decode_npy_depth(data[:-3], max_pixels=MAX_PIXELS)


def test_npy_huge_claimed_shape_is_413_without_allocating() -> None:
    header = _npy(np.zeros((1, 1), np.uint16))
    forged = header.replace(b"(1, 1)", b"(99999, 99999)")
    with pytest.raises(PayloadTooLargeError):
        codec.decode_npy_depth(forged, max_pixels=MAX_PIXELS)


# --------------------------------------------------------------------------- raw


def test_raw_uint16_round_trip() -> None:
    depth = _depth_mm()
    decoded = codec.decode_raw_depth(depth.astype("<u2").tobytes(), dtype="uint16",
                                     width=8, height=6, max_pixels=MAX_PIXELS)
    np.testing.assert_array_equal(decoded, depth)


def test_raw_length_mismatch_is_400() -> None:
    with pytest.raises(DecodeError, match="needs 96"):
        codec.decode_raw_depth(b"\x00" * 95, dtype="uint16", width=8, height=6,
                               max_pixels=MAX_PIXELS)


def test_raw_over_pixel_limit_is_413() -> None:
    with pytest.raises(PayloadTooLargeError):
        codec.decode_raw_depth(b"", dtype="float32", width=100, height=100, max_pixels=99)


# --------------------------------------------------------------------------- dispatch


def test_sniff_encoding_by_magic() -> None:
    depth = _depth_mm()
    assert codec.sniff_encoding(_png(depth)) == "png"
    assert codec.sniff_encoding(_npy(depth)) == "npy"
    assert codec.sniff_encoding(_tiff(depth)) == "tiff"
    assert codec.sniff_encoding(b"BM....") is None


def test_size_must_match_intrinsics_width() -> None:
    with pytest.raises(InvalidFieldError) as info:
        codec.check_matches_intrinsics((6, 8), width=640, height=6)
    assert info.value.field == "intrinsics.width"


def test_size_must_match_intrinsics_height() -> None:
    with pytest.raises(InvalidFieldError) as info:
        codec.check_matches_intrinsics((6, 8), width=8, height=480)
    assert info.value.field == "intrinsics.height"


def test_depth_to_metres_scales_uint16_and_marks_zero_invalid() -> None:
    depth_m = codec.depth_to_metres(np.array([[0, 1000, 2500]], np.uint16), 0.001)
    assert depth_m.dtype == np.float32
    assert np.isnan(depth_m[0, 0])
    np.testing.assert_allclose(depth_m[0, 1:], [1.0, 2.5], rtol=1e-6)


def test_depth_to_metres_marks_nonfinite_float_invalid() -> None:
    depth = np.array([[np.nan, np.inf, -np.inf, 0.0, -1.0, 0.75]], np.float32)
    depth_m = codec.depth_to_metres(depth, 0.001)
    assert np.isnan(depth_m[0, :5]).all()
    assert depth_m[0, 5] == pytest.approx(0.75)


# --------------------------------------------------------------------------- mask


def test_mask_png_nonzero_is_true() -> None:
    mask = np.zeros((6, 8), np.uint8)
    mask[2:4, 3:5] = 255
    decoded = codec.decode_mask(_png(mask), (6, 8), max_pixels=MAX_PIXELS)
    assert decoded.dtype == np.bool_
    np.testing.assert_array_equal(decoded, mask > 0)


def test_mask_npy_bool_round_trip() -> None:
    mask = np.eye(6, 8, dtype=bool)
    np.testing.assert_array_equal(codec.decode_mask(_npy(mask), (6, 8), max_pixels=MAX_PIXELS),
                                  mask)


def test_mask_of_other_size_is_422_naming_mask() -> None:
    with pytest.raises(InvalidFieldError, match=r"^mask: size 4x4 does not match"):
        codec.decode_mask(_png(np.ones((4, 4), np.uint8)), (6, 8), max_pixels=MAX_PIXELS)


def test_mask_rgb_is_422() -> None:
    with pytest.raises(InvalidFieldError, match="single-channel"):
        codec.decode_mask(_png(np.ones((6, 8, 3), np.uint8)), (6, 8), max_pixels=MAX_PIXELS)


def test_mask_unknown_format_is_400() -> None:
    with pytest.raises(DecodeError, match="neither a PNG nor an NPY"):
        codec.decode_mask(b"hello", (6, 8), max_pixels=MAX_PIXELS)


# --------------------------------------------------------------------------- fuzzing

_fuzz = settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow])


def _assert_domain_only(call: Callable[[], object]) -> None:
    """Run a decoder: a domain error is an answer; anything else fails the test."""
    with contextlib.suppress(GraspServiceError):
        call()


@st.composite
def _mutated(draw: st.DrawFn, seed: bytes) -> bytes:
    buf = bytearray(seed)
    for _ in range(draw(st.integers(1, 8))):
        index = draw(st.integers(0, len(buf) - 1))
        buf[index] = draw(st.integers(0, 255))
    cut = draw(st.integers(0, len(buf)))
    return bytes(buf[:cut]) + draw(st.binary(max_size=16))


def _mutations(seed: bytes) -> st.SearchStrategy[bytes]:
    """Random bytes, and valid files with random bytes changed, cut short or appended."""
    return st.one_of(st.binary(max_size=512), _mutated(seed))


_SEED_DEPTH = _depth_mm(16, 16)


@_fuzz
@given(_mutations(_png(_SEED_DEPTH)))
def test_fuzz_png_raises_only_domain_errors(data: bytes) -> None:
    _assert_domain_only(lambda: codec.decode_png_depth(data, max_pixels=MAX_PIXELS))


@_fuzz
@given(_mutations(_tiff(_SEED_DEPTH)))
def test_fuzz_tiff_raises_only_domain_errors(data: bytes) -> None:
    _assert_domain_only(lambda: codec.decode_tiff_depth(data, max_pixels=MAX_PIXELS))


@_fuzz
@given(_mutations(_npy(_SEED_DEPTH)))
def test_fuzz_npy_raises_only_domain_errors(data: bytes) -> None:
    _assert_domain_only(lambda: codec.decode_npy_depth(data, max_pixels=MAX_PIXELS))


@_fuzz
@given(st.binary(max_size=2048), st.sampled_from(["uint16", "float32"]),
       st.integers(1, 64), st.integers(1, 64))
def test_fuzz_raw_raises_only_domain_errors(data: bytes, dtype: str, width: int,
                                            height: int) -> None:
    _assert_domain_only(lambda: codec.decode_raw_depth(
        data, dtype=dtype, width=width, height=height, max_pixels=MAX_PIXELS))  # type: ignore[arg-type]


@_fuzz
@given(st.one_of(_mutations(_png(_SEED_DEPTH > 500)), _mutations(_npy(_SEED_DEPTH > 500))))
def test_fuzz_mask_raises_only_domain_errors(data: bytes) -> None:
    _assert_domain_only(lambda: codec.decode_mask(data, (16, 16), max_pixels=MAX_PIXELS))


@_fuzz
@given(st.text(max_size=64))
def test_fuzz_base64_raises_only_domain_errors(text: str) -> None:
    _assert_domain_only(lambda: codec.decode_base64(text, field="depth.data"))
