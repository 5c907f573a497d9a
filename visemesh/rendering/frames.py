"""Rendered frames as PNG or EXR bytes, encoded on a pool of threads while the next frames render.

PNGs are compressed by OpenImageIO (which releases the GIL) with zlib level 1 and the "up"
filter; the bytes come back in frame order, so they do not depend on the threads.
"""

from __future__ import annotations

import os
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from visemesh.rendering import gl
from visemesh.rendering.scene import iter_frames
from visemesh.texture.images import write_image

PNG_FILTER_UP = 0x20  # libpng's PNG_FILTER_UP, OIIO's "png:filter"
ENCODE_THREADS = 0  # frame-encoding threads per process; 0 = one per CPU


def encode_frame(image: np.ndarray, frame_format: str) -> bytes:
    """A frame as PNG (8-bit sRGB, lossless) or EXR (half, linear) bytes, by OpenImageIO."""
    import OpenImageIO as oiio

    h, w, c = image.shape
    # OIIO writes files, not memory; a per-thread scratch file keeps workers independent.
    path = (
        Path(tempfile.gettempdir())
        / f"visemesh-frame-{os.getpid()}-{threading.get_ident()}.{frame_format}"
    )
    if frame_format == "png":
        spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
        spec.attribute("oiio:ColorSpace", "sRGB")
        # Speed over size (frames are intermediates): zlib level 1 with libpng's "up" filter
        # alone is ~3x faster than level 1 with adaptive filtering, and the files are smaller
        # (smooth skin predicts well from the row above).
        spec.attribute("png:compressionLevel", 1)
        spec.attribute("png:filter", PNG_FILTER_UP)
    else:
        spec = oiio.ImageSpec(w, h, c, oiio.HALF)
        spec.attribute("compression", "zip")
        spec.attribute("DateTime", "")  # else OpenEXR stamps the time: not reproducible
    write_image(path, np.ascontiguousarray(image), spec)
    try:
        return path.read_bytes()
    finally:
        path.unlink(missing_ok=True)


_encoders: ThreadPoolExecutor | None = None
_encoders_lock = threading.Lock()


def encoder_pool() -> ThreadPoolExecutor:
    """The process's frame-encoding threads (OpenImageIO releases the GIL while it compresses)."""
    global _encoders
    with _encoders_lock:
        if _encoders is None:
            _encoders = ThreadPoolExecutor(
                max_workers=ENCODE_THREADS or os.cpu_count() or 2,
                thread_name_prefix="visemesh-encode",
            )
        return _encoders


def render_encode_chunk(work: dict[str, Any]) -> dict[str, Any]:
    """`iter_frames`, each frame encoded (`encode_frame`) on the encoder threads while the
    next ones render; bytes in frame order, so the result does not depend on the threads.

    Returns {"frames": [bytes, ...], "renderer": the GL renderer's name}.
    """
    fmt = work["scene"]["frame_format"]
    pool = encoder_pool()
    pending = [
        pool.submit(encode_frame, f, fmt) for f in iter_frames(work["scene"], work["weights"])
    ]
    return {"frames": [p.result() for p in pending], "renderer": gl.renderer_name()}
