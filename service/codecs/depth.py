"""Decode depth images and ROI masks from untrusted bytes.

Nothing here trusts its input: every size is checked against a pixel limit from the
file's header BEFORE any pixel data is inflated (a 1 kB PNG may claim 100000x100000
pixels), NPY files are parsed without ``np.load`` so nothing is ever unpickled, and
every failure is a ``service.errors`` exception naming the request field at fault:

- ``DecodeError`` (400): not base64, not the claimed format, truncated, object dtype;
- ``InvalidFieldError`` (422): decodable, but the wrong kind (8-bit or RGB PNG,
  float64 NPY, 3-D array, size that disagrees with the intrinsics);
- ``PayloadTooLargeError`` (413): more pixels than the configured limit.

Decoded depth is a 2-D ``uint16`` (units of ``scale`` metres) or ``float32`` (metres)
array; ``depth_to_metres`` turns either into float32 metres with NaN for no reading.
Pillow's own ``Image.MAX_IMAGE_PIXELS`` is only a second guard behind these checks;
its ``DecompressionBombWarning``/``Error`` are turned into 413s as well, so neither can
surface as a server error.
"""

from __future__ import annotations

import base64
import binascii
import io
import logging
import math
import struct
from typing import Literal

import numpy as np
from PIL import Image

from service.codecs.png16 import read_png_gray16
from service.errors import DecodeError, InvalidFieldError, PayloadTooLargeError

logger = logging.getLogger(__name__)

DepthEncoding = Literal["png", "npy", "raw", "tiff"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NPY_MAGIC = b"\x93NUMPY"
TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")

# PNG IHDR: signature, chunk length + type, then 13 bytes of header fields.
_PNG_IHDR_LENGTH = 13
_PNG_IHDR_END = len(PNG_SIGNATURE) + 8 + _PNG_IHDR_LENGTH
_PNG_COLOUR_TYPES = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale+alpha", 6: "RGBA"}
_PNG_GRAYSCALE = 0
_DEPTH_BIT_DEPTH = 16

# Largest NPY header accepted (numpy's own default limit).
_NPY_MAX_HEADER_BYTES = 10_000

# Pillow modes of 16-bit unsigned grayscale and of 32-bit float images.
_PIL_UINT16_MODES = frozenset({"I;16", "I;16L", "I;16B", "I;16N"})
_PIL_FLOAT_MODE = "F"
# Pillow modes a mask may have: anything single-channel.
_PIL_MASK_MODES = frozenset({"1", "L", "P", "I", "F"}) | _PIL_UINT16_MODES

# Third-party parsers (Pillow, numpy's header reader) raise almost any exception type on
# hostile bytes (OSError, SyntaxError, tokenize.TokenError, struct.error, and Pillow's
# corruption UserWarnings wherever warnings are errors). Around those calls only, every
# Exception means "undecodable"; our own checks raise domain errors and pass through.
_PARSE_ERRORS = (Exception,)


# --------------------------------------------------------------------------- base64


def decode_base64(data: str, *, field: str) -> bytes:
    """Decode standard-alphabet base64 (whitespace ignored); errors name ``field``."""
    compact = "".join(data.split())
    if not compact:
        raise DecodeError("is empty", field=field)
    try:
        decoded = base64.b64decode(compact, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise DecodeError(f"is not valid base64 ({exc})", field=field) from exc
    if not decoded:
        raise DecodeError("is empty", field=field)
    return decoded


# --------------------------------------------------------------------------- helpers


def sniff_encoding(data: bytes) -> Literal["png", "npy", "tiff"] | None:
    """The image format given by the file's magic bytes, or ``None`` when unknown."""
    if data.startswith(PNG_SIGNATURE):
        return "png"
    if data.startswith(NPY_MAGIC):
        return "npy"
    if data[:4] in TIFF_MAGICS:
        return "tiff"
    return None


def _check_pixels(width: int, height: int, max_pixels: int, *, field: str) -> None:
    if width <= 0 or height <= 0:
        raise DecodeError(f"image claims an empty size {width}x{height}", field=field)
    if width * height > max_pixels:
        raise PayloadTooLargeError(
            f"image of {width}x{height} pixels exceeds the limit of {max_pixels} pixels",
            field=field,
        )


def _png_header(data: bytes, *, field: str) -> tuple[int, int, int, int]:
    """``(width, height, bit_depth, colour_type)`` from the IHDR chunk, no decoding."""
    if not data.startswith(PNG_SIGNATURE):
        raise DecodeError("is not a PNG file (bad signature)", field=field)
    if len(data) < _PNG_IHDR_END:
        raise DecodeError("PNG is truncated before its header", field=field)
    length, chunk_type = struct.unpack(">I4s", data[8:16])
    if chunk_type != b"IHDR" or length != _PNG_IHDR_LENGTH:
        raise DecodeError("PNG does not start with a valid IHDR chunk", field=field)
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", data[16:26])
    return width, height, bit_depth, colour_type


def _open_with_pillow(
    data: bytes, fmt: str, max_pixels: int, *, field: str
) -> tuple[np.ndarray, str]:
    """Decode with Pillow after checking the size it read from the header.

    ``Image.open`` is lazy: it parses the header (and TIFF directory) only, so the
    pixel check runs before ``load`` inflates anything.
    """
    try:
        with Image.open(io.BytesIO(data), formats=[fmt]) as image:
            width, height = image.size
            _check_pixels(width, height, max_pixels, field=field)
            image.load()
            mode = image.mode
            array = np.array(image)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        # Reached only if max_pixels is above Pillow's own limit.
        raise PayloadTooLargeError(f"{fmt} image is too large to decode ({exc})", field=field) \
            from exc
    except (PayloadTooLargeError, DecodeError):
        raise
    except Image.UnidentifiedImageError as exc:
        raise DecodeError(f"is not a readable {fmt} file", field=field) from exc
    except _PARSE_ERRORS as exc:
        logger.debug("%s decode failed: %r", fmt, exc)
        raise DecodeError(f"{fmt} data is truncated or corrupt ({type(exc).__name__})",
                          field=field) from exc
    return array, mode


def _native(array: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """C-contiguous copy in native byte order (inputs may be big-endian or Fortran)."""
    return np.ascontiguousarray(array, dtype=dtype)


# --------------------------------------------------------------------------- depth


def decode_png_depth(data: bytes, *, max_pixels: int, field: str = "depth.data") -> np.ndarray:
    """16-bit grayscale PNG bytes → (H, W) uint16 array (``service.codecs.png16``; Pillow
    for an interlaced file)."""
    width, height, bit_depth, colour_type = _png_header(data, field=field)
    _check_pixels(width, height, max_pixels, field=field)
    if bit_depth != _DEPTH_BIT_DEPTH or colour_type != _PNG_GRAYSCALE:
        kind = _PNG_COLOUR_TYPES.get(colour_type, f"colour type {colour_type}")
        raise InvalidFieldError(
            f"depth PNG must be 16-bit grayscale, got {bit_depth}-bit {kind}", field=field
        )
    direct = read_png_gray16(data, width, height, field=field)
    if direct is not None:
        return direct
    array, mode = _open_with_pillow(data, "PNG", max_pixels, field=field)
    if mode not in _PIL_UINT16_MODES or array.ndim != 2:
        raise InvalidFieldError(f"depth PNG must be 16-bit grayscale, got mode {mode}",
                                field=field)
    return _native(array, np.dtype(np.uint16))


def warm_up() -> None:
    """Decode a tiny 16-bit PNG: the compiled PNG reader is compiled (or loaded from its
    cache) at start-up instead of in the first request that sends one."""
    buffer = io.BytesIO()
    Image.fromarray(np.arange(4, dtype=np.uint16).reshape(2, 2)).save(buffer, format="PNG")
    decode_png_depth(buffer.getvalue(), max_pixels=4)


def decode_tiff_depth(data: bytes, *, max_pixels: int, field: str = "depth") -> np.ndarray:
    """16-bit grayscale (or 32-bit float, metres) TIFF bytes → (H, W) uint16 / float32."""
    if data[:4] not in TIFF_MAGICS:
        raise DecodeError("is not a TIFF file (bad byte-order mark)", field=field)
    array, mode = _open_with_pillow(data, "TIFF", max_pixels, field=field)
    if array.ndim != 2:
        raise InvalidFieldError(f"depth TIFF must be single-channel, got mode {mode}",
                                field=field)
    if mode in _PIL_UINT16_MODES:
        return _native(array, np.dtype(np.uint16))
    if mode == _PIL_FLOAT_MODE:
        return _native(array, np.dtype(np.float32))
    raise InvalidFieldError(
        f"depth TIFF must be 16-bit grayscale or 32-bit float, got mode {mode}", field=field
    )


def _npy_header(data: bytes, *, field: str) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """``(shape, fortran_order, dtype, data_offset)`` of an NPY file, no array read."""
    buffer = io.BytesIO(data)
    fmt = np.lib.format
    try:
        version = fmt.read_magic(buffer)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(
                buffer, max_header_size=_NPY_MAX_HEADER_BYTES
            )
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(
                buffer, max_header_size=_NPY_MAX_HEADER_BYTES
            )
        else:
            raise DecodeError(f"NPY version {version} is not supported", field=field)
    except DecodeError:
        raise
    except _PARSE_ERRORS as exc:
        logger.debug("NPY header parse failed: %r", exc)
        raise DecodeError(f"is not a valid NPY file ({type(exc).__name__})", field=field) \
            from exc
    return tuple(int(n) for n in shape), bool(fortran), dtype, buffer.tell()


def _npy_array(
    data: bytes, *, max_pixels: int, field: str, allowed: str, check_dtype: bool
) -> np.ndarray:
    shape, fortran, dtype, offset = _npy_header(data, field=field)
    if dtype.hasobject:
        raise DecodeError("NPY holds Python objects; only plain numeric arrays are accepted "
                          "(nothing is unpickled)", field=field)
    if len(shape) != 2:
        raise InvalidFieldError(f"NPY must be a 2-D array, got shape {shape}", field=field)
    height, width = shape
    _check_pixels(width, height, max_pixels, field=field)
    if check_dtype and not _is_depth_dtype(dtype):
        raise InvalidFieldError(f"NPY dtype must be {allowed}, got {dtype}", field=field)
    if dtype.kind not in "biuf" or dtype.fields is not None or dtype.subdtype is not None:
        raise InvalidFieldError(f"NPY dtype must be {allowed}, got {dtype}", field=field)
    expected = math.prod(shape) * dtype.itemsize
    available = len(data) - offset
    if available != expected:
        raise DecodeError(
            f"NPY data holds {available} bytes, its header needs {expected}", field=field
        )
    flat = np.frombuffer(data, dtype=dtype, count=math.prod(shape), offset=offset)
    return flat.reshape(shape, order="F" if fortran else "C")


def _is_depth_dtype(dtype: np.dtype) -> bool:
    return (dtype.kind == "u" and dtype.itemsize == 2) or (
        dtype.kind == "f" and dtype.itemsize == 4
    )


def decode_npy_depth(data: bytes, *, max_pixels: int, field: str = "depth.data") -> np.ndarray:
    """NPY bytes of a 2-D uint16 or float32 array → that array (native, C order)."""
    array = _npy_array(data, max_pixels=max_pixels, field=field,
                       allowed="uint16 or float32", check_dtype=True)
    target = np.dtype(np.uint16) if array.dtype.kind == "u" else np.dtype(np.float32)
    return _native(array, target)


def decode_raw_depth(
    data: bytes,
    *,
    dtype: Literal["uint16", "float32"],
    width: int,
    height: int,
    max_pixels: int,
    field: str = "depth.data",
) -> np.ndarray:
    """Little-endian raw bytes of a ``height`` x ``width`` image → (H, W) array."""
    _check_pixels(width, height, max_pixels, field=field)
    element = np.dtype(dtype).newbyteorder("<")
    expected = width * height * element.itemsize
    if len(data) != expected:
        raise DecodeError(
            f"raw data holds {len(data)} bytes, {width}x{height} {dtype} needs {expected}",
            field=field,
        )
    flat = np.frombuffer(data, dtype=element)
    return _native(flat.reshape(height, width), np.dtype(dtype))


def decode_depth(
    data: bytes,
    encoding: DepthEncoding,
    *,
    max_pixels: int,
    dtype: Literal["uint16", "float32"] | None = None,
    width: int | None = None,
    height: int | None = None,
    field: str = "depth.data",
) -> np.ndarray:
    """Decode depth bytes in ``encoding`` → (H, W) uint16 (units) or float32 (metres)."""
    if encoding == "png":
        return decode_png_depth(data, max_pixels=max_pixels, field=field)
    if encoding == "npy":
        return decode_npy_depth(data, max_pixels=max_pixels, field=field)
    if encoding == "tiff":
        return decode_tiff_depth(data, max_pixels=max_pixels, field=field)
    if encoding == "raw":
        if dtype is None or width is None or height is None:
            raise InvalidFieldError("encoding 'raw' needs dtype, width and height",
                                    field="depth")
        return decode_raw_depth(data, dtype=dtype, width=width, height=height,
                                max_pixels=max_pixels, field=field)
    raise InvalidFieldError(f"unknown encoding {encoding!r}", field="depth.encoding")


def check_matches_intrinsics(shape: tuple[int, ...], width: int, height: int) -> None:
    """Raise 422 naming ``intrinsics.width``/``.height`` when the image size disagrees."""
    image_height, image_width = shape
    if image_width != width:
        raise InvalidFieldError(
            f"{width} does not match the image width {image_width}", field="intrinsics.width"
        )
    if image_height != height:
        raise InvalidFieldError(
            f"{height} does not match the image height {image_height}",
            field="intrinsics.height",
        )


def depth_to_metres(depth: np.ndarray, scale_m: float) -> np.ndarray:
    """(H, W) uint16 units or float32 metres → (H, W) float32 metres, NaN = no reading.

    0, NaN, ±inf and negative values are no reading. ``scale_m`` (metres per unit)
    applies to uint16 only; float32 depth is already metres.
    """
    if depth.dtype == np.uint16:
        depth_m = depth.astype(np.float32) * np.float32(scale_m)
        depth_m[depth == 0] = np.nan
        return depth_m
    depth_m = depth.astype(np.float32, copy=True)
    with np.errstate(invalid="ignore"):
        depth_m[~np.isfinite(depth_m) | (depth_m <= 0.0)] = np.nan
    return depth_m


# --------------------------------------------------------------------------- mask


def decode_mask(
    data: bytes, shape: tuple[int, int], *, max_pixels: int, field: str = "mask"
) -> np.ndarray:
    """PNG or NPY mask bytes → (H, W) bool, True where nonzero (may be grasped).

    Any single-channel PNG or 2-D numeric NPY is accepted; it must have ``shape``
    (the depth image's (H, W)).
    """
    kind = sniff_encoding(data)
    if kind == "png":
        width, height, _, colour_type = _png_header(data, field=field)
        _check_pixels(width, height, max_pixels, field=field)
        if colour_type != _PNG_GRAYSCALE:
            name = _PNG_COLOUR_TYPES.get(colour_type, f"colour type {colour_type}")
            raise InvalidFieldError(f"mask PNG must be single-channel, got {name}", field=field)
        array, mode = _open_with_pillow(data, "PNG", max_pixels, field=field)
        if mode not in _PIL_MASK_MODES or array.ndim != 2:
            raise InvalidFieldError(f"mask PNG must be single-channel, got mode {mode}",
                                    field=field)
    elif kind == "npy":
        array = _npy_array(data, max_pixels=max_pixels, field=field,
                           allowed="bool, integer or float", check_dtype=False)
    else:
        raise DecodeError("is neither a PNG nor an NPY file", field=field)
    if array.shape != tuple(shape):
        raise InvalidFieldError(
            f"size {array.shape[1]}x{array.shape[0]} does not match the depth image "
            f"{shape[1]}x{shape[0]}",
            field=field,
        )
    if array.dtype.kind == "f":
        with np.errstate(invalid="ignore"):
            return np.isfinite(array) & (array != 0)
    return np.ascontiguousarray(array != 0)
