"""A face's thumbnail for the rescue console: a small JPEG that rides on the sighting (``Sighting.face_jpeg``).

A coordinator deciding whom to send a team to, or a medic looking for a person in rubble, is helped by
seeing the face the swarm saw. The database stores the latest one per survivor and shows it only to
responders and admins (faces are personal data). It must stay small: it travels in every face sighting
through the perception manager's outbox, and the database keeps one per survivor. So: the face with a
quarter of its side as margin, shrunk (never enlarged) to at most ``THUMB_SIDE`` px a side, JPEG quality
``THUMB_QUALITY``, and refused over ``codec.FACE_JPEG_MAX_BYTES``: 1.1-1.9 KB on zidane.jpg's faces, 0.03-0.3 ms
to write.

The same function serves the in-process chain (on the whole frame) and the bus's describe stage (on the
crop it was sent, which has ``stages.CROP_MARGIN`` = half a face of margin, more than this quarter): both
cut the same pixels, clipped at the frame's edges alike, so both give the same bytes.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from services.common import codec

THUMB_SIDE = 64  # px, at most, each side (codec.FACE_JPEG_MAX_SIDE)
THUMB_QUALITY = 80
THUMB_MARGIN = 0.25  # of the face's larger side, on each side; under stages.CROP_MARGIN (the describe crop's)


def face_jpeg(image: np.ndarray, face: Sequence[float]) -> bytes | None:
    """The thumbnail JPEG of the face ``face`` (x0, y0, x1, y1 px) in the BGR uint8 ``image``; None when the box
    is empty inside the image or the JPEG would be over the cap (it never is at 64 px, quality 80)."""
    x0, y0, x1, y1 = (int(round(v)) for v in face)
    m = int(round(THUMB_MARGIN * max(x1 - x0, y1 - y0)))
    h, w = image.shape[:2]
    cx0, cy0, cx1, cy1 = max(0, x0 - m), max(0, y0 - m), min(w, x1 + m), min(h, y1 + m)
    if cx1 <= cx0 or cy1 <= cy0:
        return None
    crop = image[cy0:cy1, cx0:cx1]
    scale = THUMB_SIDE / max(crop.shape[:2])
    if scale < 1:
        size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(crop), [cv2.IMWRITE_JPEG_QUALITY, THUMB_QUALITY])
    data = jpeg.tobytes() if ok else b""
    return data if data and codec.face_jpeg_problem(data) is None else None
