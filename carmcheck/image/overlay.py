"""Draw detections, their phantom ids and the rejected blobs on the image (``--overlay``).

:func:`draw_overlay` is pure (arrays in, an RGB array out); :func:`write_overlay` writes a PNG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from carmcheck.image.detect import DetectionResult
from carmcheck.errors import InputError

__all__ = ["draw_overlay", "write_overlay"]

# BGR (OpenCV order)
_MATCHED = (80, 220, 60)
_UNMATCHED = (0, 210, 255)
_REJECTED = (60, 60, 255)
_FIELD = (255, 170, 40)

_SHORT = {
    "outside field": "out",
    "at field edge": "edge",
    "did not converge": "nc",
    "saturated": "sat",
    "low contrast": "low",
    "wrong size": "size",
    "elongated": "elong",
    "touching another blob": "touch",
    "irregular": "irreg",
}


def draw_overlay(
    pixels: np.ndarray, result: DetectionResult, ids: list[str | None] | None = None
) -> np.ndarray:
    """The image (windowed to its field) with every detection circled and labelled.

    Parameters
    ----------
    pixels : (H, W) ndarray
    result : DetectionResult
    ids : list of (str or None), optional
        Phantom id of each detection in ``result.bbs`` (None: unmatched).

    Returns
    -------
    (H, W, 3) uint8 ndarray, BGR
        Matched BBs green with their id, unmatched detections yellow ("?"), rejected blobs a red
        cross with a short reason, the field edge blue.
    """
    import cv2

    img = np.asarray(pixels, dtype=np.float64)
    inside = result.field.mask(img.shape)
    vals = img[inside] if inside.any() else img.ravel()
    lo, hi = np.percentile(vals, [0.5, 99.5])
    if hi <= lo:
        hi = lo + 1.0
    grey = np.clip((img - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    out = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    h, w = img.shape
    scale = max(0.4, min(h, w) / 1600.0)
    thick = max(1, int(round(min(h, w) / 700)))
    f = result.field
    if f.kind == "circle" and f.centre_xy is not None and f.radius_px is not None:
        cv2.circle(out, (int(round(f.centre_xy[0])), int(round(f.centre_xy[1]))), int(round(f.radius_px)),
                   _FIELD, thick, cv2.LINE_AA)
    elif f.kind == "polygon" and f.vertices_xy:
        pts = np.round(np.asarray(f.vertices_xy)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, _FIELD, thick, cv2.LINE_AA)
    for k, b in enumerate(result.bbs):
        bid = ids[k] if ids is not None and k < len(ids) else None
        colour = _MATCHED if bid is not None else _UNMATCHED
        c = (int(round(b.x)), int(round(b.y)))
        cv2.circle(out, c, max(2, int(round(b.diameter_px / 2 + 3))), colour, thick, cv2.LINE_AA)
        cv2.drawMarker(out, c, colour, cv2.MARKER_CROSS, 6, 1)
        label = bid if bid is not None else ("?" if ids is not None else str(k))
        cv2.putText(out, label, (c[0] + int(b.diameter_px / 2) + 4, c[1] - int(b.diameter_px / 2) - 2),
                    cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)
    for r in result.rejected:
        c = (int(round(r.x)), int(round(r.y)))
        cv2.drawMarker(out, c, _REJECTED, cv2.MARKER_TILTED_CROSS, 12, thick)
        cv2.putText(out, _SHORT.get(r.reason, r.reason), (c[0] + 8, c[1] + 14), cv2.FONT_HERSHEY_SIMPLEX,
                    scale * 0.8, _REJECTED, thick, cv2.LINE_AA)
    return out


def write_overlay(
    path: str | Path, pixels: np.ndarray, result: DetectionResult, ids: list[str | None] | None = None
) -> Path:
    """Write :func:`draw_overlay` as a PNG; :class:`InputError` when the file cannot be written."""
    import cv2

    p = Path(path)
    img = draw_overlay(pixels, result, ids)
    try:
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise OSError("PNG encoding failed")
        p.write_bytes(buf.tobytes())
    except OSError as exc:
        raise InputError(
            f"cannot write overlay {p}: {getattr(exc, 'strerror', None) or exc}",
            hint="check the directory exists and is writable",
        ) from exc
    return p
