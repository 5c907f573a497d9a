"""The player page: the session's talking face in a browser, and its report beside it.

The page's code is the project's own (`player_page/index.html`, `player_page/player.js`: WebGL2, no
library, nothing fetched); the stage `player` writes it beside the session's outputs with
`player_data.js`, which holds everything the page draws as one JavaScript object: the
animation.glb's bytes, the speech as 16-bit PCM WAV, the render stage's camera (its
clip-from-scanner matrix and frame size), the frame rate, a waveform for the scrubber and
the report's figures. A browser opening a page from disk refuses to fetch files beside it, but
runs the scripts it names, so the page works from disk and served alike.
"""

from __future__ import annotations

import base64
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from visemesh.speech.audio import pcm16_wav_bytes

PAGE_FILES = ("index.html", "player.js")
WAVEFORM_BINS = 1800  # min/max pairs across the scrubber


def page_file(name: str) -> bytes:
    """The bytes of one of the page's own files (PAGE_FILES)."""
    return (resources.files("visemesh.rendering") / "player_page" / name).read_bytes()


def _mono(samples: np.ndarray) -> np.ndarray:
    """(n,) float64 of samples (n,) or (n, channels), channels averaged."""
    mono = np.asarray(samples, np.float64)
    return mono.mean(axis=1) if mono.ndim == 2 else mono


def wav_bytes(samples: np.ndarray, rate: int) -> bytes:
    """Mono 16-bit PCM WAV of samples (n,) or (n, channels) in [-1, 1] (channels averaged)."""
    return pcm16_wav_bytes(np.round(np.clip(_mono(samples), -1.0, 1.0) * 32767), rate)


def waveform(samples: np.ndarray, bins: int = WAVEFORM_BINS) -> list[float]:
    """[min_0, max_0, min_1, max_1, ...] of the mono signal in `bins` equal spans, scaled so
    the loudest is 1 (rounded to 3 decimals: the scrubber's pixels)."""
    mono = _mono(samples)
    if len(mono) == 0:
        return [0.0, 0.0] * bins
    starts = np.linspace(0, len(mono), bins + 1).astype(int)[:-1]
    peak = max(float(np.abs(mono).max()), 1e-9)
    # each span from its start to the next (a span shorter than a sample: its first sample)
    lows, highs = np.minimum.reduceat(mono, starts), np.maximum.reduceat(mono, starts)
    return [round(float(x) / peak, 3) for pair in zip(lows, highs) for x in pair]


def _column_major(matrix: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(matrix, np.float64).T.ravel()]


def player_data(
    session: str,
    glb: bytes,
    wav: bytes,
    duration_s: float,
    fps: float,
    size: tuple[int, int],
    projection: np.ndarray,
    view: np.ndarray,
    background_linear: float,
    waveform_peaks: list[float],
    report: dict[str, Any],
) -> str:
    """player_data.js's text: `window.VISEMESH_DATA = {...};` (module docstring).

    projection, view : (4, 4) the render stage's camera (`framing.camera_matrices`, column
    vectors); the page takes their product, `mvp`, column-major as WebGL does, and a viewer
    with a camera of its own (three.js) the two apart.
    """
    data = {
        "session": session,
        "glb": base64.b64encode(glb).decode("ascii"),
        "audio": base64.b64encode(wav).decode("ascii"),
        "duration_s": round(float(duration_s), 6),
        "fps": float(fps),
        "size": [int(size[0]), int(size[1])],
        "mvp": _column_major(np.asarray(projection) @ np.asarray(view)),
        "projection": _column_major(projection),
        "view": _column_major(view),
        "background_linear": float(background_linear),
        "waveform": waveform_peaks,
        "report": report,
    }
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return "window.VISEMESH_DATA = " + text + ";\n"


def read_player_data(path: Path) -> dict:
    """player_data.js's object back (tests and benches)."""
    text = Path(path).read_text(encoding="utf-8")
    return json.loads(text.removeprefix("window.VISEMESH_DATA = ").rstrip().removesuffix(";"))


def pixels_in_frame(points: np.ndarray, data: dict) -> np.ndarray:
    """(n, 2) pixel columns and rows (row 0 at the top, (0, 0) the top-left pixel's centre)
    of scanner-frame points (n, 3) through the page's camera (`data`: player_data's)."""
    mvp = np.asarray(data["mvp"], np.float64).reshape(4, 4).T
    clip = np.c_[np.asarray(points, np.float64), np.ones(len(points))] @ mvp.T
    ndc = clip[:, :2] / clip[:, 3:]
    w, h = data["size"]
    return np.c_[(ndc[:, 0] + 1) / 2 * w - 0.5, (1 - ndc[:, 1]) / 2 * h - 0.5]
