"""The C3D binary layout both the reader and the writer use: blocks, processor types and float encodings."""

from __future__ import annotations

import numpy as np

from ...errors import FaceLBSError

BLOCK = 512
KEY = 0x50
PROCESSORS = {84: "intel", 85: "dec", 86: "sgi"}


def dec_to_ieee(raw) -> np.ndarray:
    """float32 values of DEC (VAX F) floats given as their raw bytes or little-endian uint32 words.

    A VAX F-float is the IEEE float32 bit pattern with its two 16-bit words swapped
    and an exponent bias larger by 2 (value = IEEE reading / 4).
    """
    u = np.frombuffer(raw, dtype="<u4") if isinstance(raw, (bytes, bytearray, memoryview)) else raw
    bits = ((u << np.uint32(16)) | (u >> np.uint32(16))).astype(np.uint32, copy=False)
    exp = (bits >> np.uint32(23)) & np.uint32(0xFF)
    # Subtracting 2 from the exponent is exact where the result stays normal; the few
    # tiny values below that are divided instead (exponent 0 is DEC's zero).
    shifted = (bits - np.uint32(2 << 23)).view(np.float32)
    tiny = bits.view(np.float32) * np.float32(0.25)
    out = np.where(exp >= 3, shifted, tiny)
    out[exp == 0] = 0.0
    return out


def ieee_to_dec(values) -> np.ndarray:
    """Raw little-endian uint32 words of DEC F-floats for float32 values (inverse of dec_to_ieee)."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    exp = (bits >> np.uint32(23)) & np.uint32(0xFF)
    if np.any(exp >= 254):
        raise FaceLBSError("a value is too large (or not finite) for a DEC float")
    dec = np.where(exp == 0, np.uint32(0), bits + np.uint32(2 << 23)).astype(np.uint32)
    return ((dec << np.uint32(16)) | (dec >> np.uint32(16))).astype("<u4")


class Format:
    """Byte order and float encoding of one processor type."""

    def __init__(self, code: int):
        self.code = code
        self.name = PROCESSORS[code]
        self.endian = ">" if code == 86 else "<"
        self.i2 = np.dtype(self.endian + "i2")
        self.f4 = np.dtype(self.endian + "f4")

    def floats(self, raw: bytes) -> np.ndarray:
        n = len(raw) // 4
        if self.code == 85:
            return dec_to_ieee(raw[: 4 * n])
        return np.frombuffer(raw, dtype=self.f4, count=n)

    def float_at(self, raw: bytes, offset: int) -> float:
        return float(self.floats(raw[offset : offset + 4])[0])
