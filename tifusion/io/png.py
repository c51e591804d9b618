"""PNG reading that refuses truncated and corrupt files instead of returning half an image.

``cv2.imread`` returns None for garbage and, for some damaged files, a partly decoded image with
only a libpng message on stderr. So every file is checked before it is decoded: the signature,
then each chunk in turn — its length must fit in the file and its CRC-32 must match — up to the
closing IEND chunk. A file cut anywhere (even at a chunk boundary) lacks IEND; a flipped byte
fails a CRC. The check costs a CRC pass over the bytes (about 0.1 ms for a 640x480 depth image,
against about 5 ms to decode it); re-inflating the zlib stream as well would double the decode
cost and catches nothing the CRCs miss short of a faulty encoder. Decoding is then
``cv2.imdecode`` on the bytes already read, so each file is read from disk once.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import DepthFormatError, ImageReadError

__all__ = ["PngHeader", "read_png", "read_depth_png", "read_color_png", "read_mask_png",
           "encode_png", "PNG_COMPRESSION"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

#: zlib level of every PNG the writer encodes: fixed, so the same image gives the same bytes.
PNG_COMPRESSION = 3

_COLOR_TYPES = {0: ("grayscale", 1), 2: ("RGB", 3), 3: ("palette", 3), 4: ("grayscale+alpha", 2),
                6: ("RGBA", 4)}


@dataclass(frozen=True)
class PngHeader:
    """The IHDR chunk: size in pixels, bits per sample and PNG colour type."""

    width: int
    height: int
    bit_depth: int
    color_type: int

    @property
    def channels(self) -> int:
        """Samples per pixel once decoded (a palette image decodes to 3)."""
        return _COLOR_TYPES.get(self.color_type, ("?", 0))[1]

    def describe(self) -> str:
        """E.g. ``"8-bit grayscale"`` or ``"16-bit RGB"``."""
        name = _COLOR_TYPES.get(self.color_type, (f"colour type {self.color_type}", 0))[0]
        return f"{self.bit_depth}-bit {name}"


def read_png(path, *, index: int | None = None) -> tuple[bytes, PngHeader]:
    """Read a PNG file whole and check its structure; returns (bytes, header).

    Raises ImageReadError naming the file when it cannot be read, is not a PNG, is truncated
    (no IEND chunk, or a chunk running past the end) or has a chunk whose CRC does not match.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImageReadError(path, "no such image file", index=index) from None
    except OSError as exc:
        raise ImageReadError(path, f"cannot read the file ({exc.strerror or exc})",
                             index=index) from None
    return data, _check_png(path, data, index)


def _check_png(path, data: bytes, index) -> PngHeader:
    n = len(data)
    if n == 0:
        raise ImageReadError(path, "empty file (0 bytes), not a PNG image", index=index)
    if not data.startswith(PNG_SIGNATURE):
        raise ImageReadError(path, f"not a PNG image (the file starts with {data[:8]!r}, not the "
                                   "PNG signature)", index=index)
    view = memoryview(data)
    pos = len(PNG_SIGNATURE)
    header = None
    has_idat = False
    while True:
        if pos + 8 > n:
            raise ImageReadError(path, f"truncated PNG: the file ends after {n} bytes, before the "
                                       "IEND chunk that closes every PNG", index=index)
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if end > n:
            raise ImageReadError(path, f"truncated PNG: a {kind.decode('latin-1')!r} chunk of "
                                       f"{length} bytes at byte {pos} runs past the end of the "
                                       f"file ({n} bytes)", index=index)
        if zlib.crc32(view[pos + 4:end - 4]) != int.from_bytes(data[end - 4:end], "big"):
            raise ImageReadError(path, f"corrupt PNG: CRC mismatch in the "
                                       f"{kind.decode('latin-1')!r} chunk at byte {pos}",
                                 index=index)
        if header is None:
            if kind != b"IHDR" or length != 13:
                raise ImageReadError(path, "corrupt PNG: the first chunk is not IHDR", index=index)
            header = PngHeader(width=int.from_bytes(data[pos + 8:pos + 12], "big"),
                               height=int.from_bytes(data[pos + 12:pos + 16], "big"),
                               bit_depth=data[pos + 16], color_type=data[pos + 17])
        elif kind == b"IDAT":
            has_idat = True
        elif kind == b"IEND":
            break
        pos = end
    if not has_idat:
        raise ImageReadError(path, "corrupt PNG: no image data (IDAT chunk)", index=index)
    if header.width == 0 or header.height == 0:
        raise ImageReadError(path, f"corrupt PNG: image size {header.width}x{header.height}",
                             index=index)
    return header


def _decode(path, data: bytes, flags: int, index) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None:
        raise ImageReadError(path, "corrupt PNG: the image data cannot be decoded", index=index)
    return img


def read_depth_png(path, *, index: int | None = None) -> np.ndarray:
    """A 16-bit single-channel depth PNG as an (H, W) uint16 array of raw depth units.

    Raises ImageReadError (see :func:`read_png`) and DepthFormatError for any other kind of PNG
    (8-bit, colour, with alpha, palette): such a file cannot hold raw depth.
    """
    data, header = read_png(path, index=index)
    if header.color_type != 0 or header.bit_depth != 16:
        hint = ""
        if header.bit_depth <= 8 and header.color_type == 0:
            hint = " (an 8-bit image holds at most 255 depth steps: a preview, not depth)"
        elif header.channels > 1:
            hint = f" (a {header.channels}-channel image: a colour image in the depth folder?)"
        raise DepthFormatError(path, f"{header.describe()} PNG; depth must be a single-channel "
                                     f"16-bit PNG{hint}", index=index)
    raw = _decode(path, data, cv2.IMREAD_UNCHANGED, index)
    if raw.dtype != np.uint16 or raw.shape != (header.height, header.width):
        raise DepthFormatError(path, f"decoded to a {raw.dtype} image of shape {raw.shape}; "
                                     "expected single-channel 16-bit depth", index=index)
    return raw


def read_color_png(path, *, index: int | None = None) -> np.ndarray:
    """A colour PNG as an (H, W, 3) uint8 RGB array.

    Grayscale, palette and 16-bit images are converted (16-bit keeps its high byte); an alpha
    channel is dropped. Raises ImageReadError (see :func:`read_png`).
    """
    data, _ = read_png(path, index=index)
    bgr = _decode(path, data, cv2.IMREAD_COLOR, index)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_mask_png(path, *, index: int | None = None) -> np.ndarray:
    """A person-mask PNG as an (H, W) bool array: True where the (gray) value is non-zero.

    Non-zero rather than a mid threshold, so both 0/1 and 0/255 masks read correctly.
    Raises ImageReadError (see :func:`read_png`).
    """
    data, _ = read_png(path, index=index)
    return _decode(path, data, cv2.IMREAD_GRAYSCALE, index) > 0


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 or uint16 image (gray (H, W) or BGR (H, W, 3)) at the fixed
    :data:`PNG_COMPRESSION` level: the same array always gives the same bytes."""
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:  # pragma: no cover - cv2 raises rather than returning False for bad input
        raise ValueError(f"cv2.imencode could not encode a {image.dtype} image of shape "
                         f"{image.shape} as PNG")
    return buf.tobytes()
