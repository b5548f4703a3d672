"""A small PNG encoder (stdlib zlib) and the dashboard's image rendering."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np

CLUSTER_RGB = (0, 220, 255)
"""Tint of the cluster pixels (above threshold inside the cluster's box)."""


def encode_png(rgb: np.ndarray, level: int = 3) -> bytes:
    """An 8-bit RGB (H×W×3) or grey (H×W) array as PNG bytes."""
    a = np.ascontiguousarray(rgb, dtype=np.uint8)
    if a.ndim == 2:
        colour, channels = 0, 1
    elif a.ndim == 3 and a.shape[2] == 3:
        colour, channels = 2, 3
    else:
        raise ValueError(f"expected H×W or H×W×3, got shape {a.shape}")
    h, w = a.shape[:2]
    rows = a.reshape(h, w * channels)
    raw = np.empty((h, w * channels + 1), np.uint8)
    raw[:, 0] = 0  # filter: none
    raw[:, 1:] = rows

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + chunk(b"IEND", b""))


def render_frame(image: np.ndarray, bbox: tuple[int, int, int, int] | None = None,
                 threshold: float = math.nan) -> np.ndarray:
    """A camera frame as 8-bit RGB: grey levels stretched between the 1st and 99.9th
    percentile; pixels above ``threshold`` inside ``bbox`` (x0, y0, w, h) tinted as the
    cluster."""
    img = np.asarray(image, dtype=np.float32)
    if img.size == 0:
        return np.zeros((1, 1, 3), np.uint8)
    lo, hi = np.percentile(img, (1.0, 99.9))
    if not hi > lo:
        hi = lo + 1.0
    grey = np.clip((img - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    rgb = np.repeat(grey[:, :, None], 3, axis=2)
    if bbox is not None and math.isfinite(threshold):
        x0, y0, w, h = (int(v) for v in bbox)
        x0, y0 = max(x0, 0), max(y0, 0)
        sub = img[y0:y0 + h, x0:x0 + w]
        mask = sub > threshold
        region = rgb[y0:y0 + h, x0:x0 + w]
        tint = np.array(CLUSTER_RGB, np.float32)
        region[mask] = (0.45 * region[mask] + 0.55 * tint).astype(np.uint8)
    return rgb
