"""A small lossless JPEG encoder (ISO 10918-1 process 14, selection value 1) for test data.

pydicom decodes DICOM's JPEG Lossless SV1 (1.2.840.10008.1.2.4.70) with pylibjpeg-libjpeg but
no installed package encodes it, and C-arms send it: the node tests need such files. One
component, predictor 1 (the left neighbour; the first row and column as the standard says), no
point transform, one Huffman table in which every difference category has a 5-bit code.
tests/test_node_spool.py checks that libjpeg decodes the output to the same pixels.
"""

from __future__ import annotations

import numpy as np

__all__ = ["encode_lossless_sv1"]

_CODE_BITS = 5  # 17 categories (0..16) in 32 codes of 5 bits: none is all ones


def _segment(marker: int, payload: bytes) -> bytes:
    return bytes([0xFF, marker]) + (len(payload) + 2).to_bytes(2, "big") + payload


def _differences(img: np.ndarray, precision: int) -> np.ndarray:
    x = img.astype(np.int64)
    pred = np.empty_like(x)
    pred[0, 0] = 1 << (precision - 1)
    pred[0, 1:] = x[0, :-1]
    pred[1:, 0] = x[:-1, 0]
    pred[1:, 1:] = x[1:, :-1]
    d = (x - pred) % 65536
    return np.where(d > 32768, d - 65536, d).ravel()  # -32767 .. 32768


def _bits(d: np.ndarray) -> np.ndarray:
    """The entropy-coded bits of the differences, MSB first, as a uint8 array of 0/1."""
    mag = np.abs(d)
    ssss = np.where(mag == 0, 0, np.floor(np.log2(np.maximum(mag, 1))).astype(np.int64) + 1)
    ssss = np.where(d == 32768, 16, ssss)
    extra_n = np.where(ssss == 16, 0, ssss)
    extra = np.where(d >= 0, d, d + (1 << extra_n) - 1) & ((1 << extra_n) - 1)
    value = (ssss << extra_n) | extra  # the category's code is the category itself
    length = _CODE_BITS + extra_n
    out = []
    width = _CODE_BITS + 15
    pos = np.arange(width)
    for start in range(0, len(d), 1 << 17):
        v, n = value[start:start + (1 << 17)], length[start:start + (1 << 17)]
        shift = n[:, None] - 1 - pos[None, :]
        bits = (v[:, None] >> np.clip(shift, 0, None)) & 1
        out.append(bits[shift >= 0].astype(np.uint8))
    return np.concatenate(out)


def encode_lossless_sv1(img: np.ndarray, precision: int = 16) -> bytes:
    """One JPEG lossless (SV1) codestream of a 2D unsigned image.

    Parameters
    ----------
    img : (H, W) ndarray of unsigned integers below ``2 ** precision``
    precision : int
        Sample precision in bits (2 to 16).
    """
    rows, cols = img.shape
    bits = _bits(_differences(img, precision))
    pad = (-len(bits)) % 8
    data = np.packbits(np.concatenate([bits, np.ones(pad, np.uint8)])).tobytes()
    data = data.replace(b"\xff", b"\xff\x00")  # byte stuffing
    counts = [0] * 16
    counts[_CODE_BITS - 1] = 17
    sof = bytes([precision]) + rows.to_bytes(2, "big") + cols.to_bytes(2, "big") + b"\x01\x01\x11\x00"
    dht = b"\x00" + bytes(counts) + bytes(range(17))
    sos = b"\x01\x01\x00" + b"\x01\x00\x00"  # one component, table 0; predictor 1, Se 0, Al 0
    return (b"\xff\xd8" + _segment(0xC3, sof) + _segment(0xC4, dht) + _segment(0xDA, sos)
            + data + b"\xff\xd9")
