"""The demo session and the ``visemesh demo [DIR]`` command.

`build_session(dir)` writes a complete capture session of the synthetic subject:
session.toml, photos/{viseme}.tif (16-bit, srgb_display, from the simulated camera),
camera.json, landmarks/{viseme}.json (iBUG-68 as if picked by hand: ground truth plus 0.5 mm
noise), speech.wav + speech.txt + speech.TextGrid: a few English sentences (8.5 s) spoken by
eSpeak NG (`visemesh.speech.espeak.speak`) with its own phoneme events as exact labels (tiers "phones",
ARPAbet with "" for silence, and "words"), so segment reads the labels rather than aligning.
The scans are not files: the demo attaches the emulated range finder on a pty and the capture
stage reads them over the serial protocol. The same DIR content every time: the [capture] port
line names the pty only while a run lasts.

``visemesh demo [DIR]`` (default <workspace>/demo): builds the session if it is absent, starts
the emulator, writes its pty as [capture] port, runs the pipeline through every stage that
exists (pipeline.cli.main), stops the emulator and prints where the outputs are
(<workspace>/out/demo/video.mp4, animation.glb, frames/, meshes/, textures/).
"""

from __future__ import annotations

import argparse
import logging
import re
import wave
from pathlib import Path

import numpy as np

from pipeline.children import process_pool
from visemesh.formats import write_json
from visemesh.speech.labels import write_textgrid
from visemesh.speech.visemes import INVENTORIES

log = logging.getLogger(__name__)

# About 8.5 s at 150 words a minute, every one of the 15 visemes at least once; longer speech
# means more frames to render.
SPEECH_TEXT = (
    "Hello there! Watch my lips move as I speak. Every sound has a shape, from a "
    "soft pop to a wide yawn. Thank you."
)
VISEMES = INVENTORIES["mpeg4"]
LANDMARK_NOISE_M = 0.0005
PLACEHOLDER_PORT = "/dev/ttyUSB0"
# What `visemesh demo` points at when it is done, under <workspace>/out/demo/.
OUTPUTS = (
    ("index.html", "player page"),
    ("video.mp4", "video"),
    ("animation.glb", "glTF animation"),
    ("frames/", "frames"),
    ("meshes/", "fitted meshes"),
    ("textures/", "textures"),
)


def session_toml(port: str = PLACEHOLDER_PORT, chart_corners=None, speech: bool = True) -> str:
    """The demo's session.toml text."""
    corners = ""
    if chart_corners is not None:
        corners = (
            "chart_corners_px = ["
            + ", ".join(f"[{x:.2f}, {y:.2f}]" for x, y in chart_corners)
            + "]\n"
        )
    text = (
        "# The visemesh demo: a synthetic subject in the virtual studio (studio/).\n"
        "[session]\n"
        'name = "demo"\n'
        'visemes = "mpeg4"\n\n'
        "[capture]\n"
        'source = "serial"\n'
        f'port = "{port}"\n'
        'landmarks = "landmarks/{viseme}.json"\n\n'
        "[camera]\n"
        'photos = "photos/{viseme}.tif"\n'
        'encoding = "srgb_display"\n'
        'calibration = "camera.json"\n'
        'chart = "ColorChecker24 - After November 2014"\n'
        f"{corners}\n"
    )
    if speech:
        text += (
            "[speech]\n"
            'audio = "speech.wav"\n'
            'transcript = "speech.txt"\n'
            'labels = "speech.TextGrid"\n\n'
        )
    text += '[render]\nfps = 30\nsize = [512, 512]\ntexture_px = 512\ninterpolation = "sine"\n'
    return text


def _write_photo(job: tuple[str, str]) -> str:
    from studio import camera

    viseme, path = job
    camera.write_photo(path, camera.photo(viseme))
    return path


def _speech():
    """The demo speech (`visemesh.speech.espeak.Speech`), or None where eSpeak NG is not installed."""
    try:
        from visemesh.speech.espeak import speak
    except ImportError:
        return None
    return speak(SPEECH_TEXT)


def speech_tiers(phones: list[dict], words: list[dict]) -> list[tuple[str, list[tuple]]]:
    """The TextGrid tiers of the speech labels (`visemesh.speech.labels.write_textgrid`): "words", then
    "phones".

    phones : contiguous ``{"start_s", "end_s", "phone"}``, "sil" for silence (left out, so it is
             written as a blank interval, as Praat and MFA do). words : ``{"start_s", "end_s",
             "word"}``.
    """
    return [
        (name, [(r["start_s"], r["end_s"], r[key]) for r in rows if r[key] and r[key] != "sil"])
        for name, rows, key in (("words", words, "word"), ("phones", phones, "phone"))
    ]


def write_wav(path: Path, samples: np.ndarray, rate: int) -> None:
    """16-bit mono PCM WAV (the wave module writes no timestamps)."""
    with wave.open(str(path), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(int(rate))
        out.writeframes(np.asarray(samples, "<i2").tobytes())


def build_session(folder: Path, workers: int = 2) -> Path:
    """Write the demo session into ``folder``; returns the session.toml path."""
    from studio import camera, landmarks
    from visemesh.texture.chart import CORNER_PATCHES

    folder = Path(folder)
    (folder / "photos").mkdir(parents=True, exist_ok=True)
    (folder / "landmarks").mkdir(exist_ok=True)
    cal = camera.calibration()
    write_json(folder / "camera.json", cal.to_json())
    for v in VISEMES:
        write_json(
            folder / "landmarks" / f"{v}.json",
            landmarks.landmarks_json(v, noise_m=LANDMARK_NOISE_M, seed=7),
        )
    jobs = [(v, str(folder / "photos" / f"{v}.tif")) for v in VISEMES]
    # Speech is synthesised in a worker process too: eSpeak NG's output depends on what the
    # engine said before in the same process, and a fresh process gives the same bytes.
    with process_pool(workers) as pool:
        voice = pool.submit(_speech)
        list(pool.map(_write_photo, jobs))
        spoken = voice.result()
    speech = spoken is not None
    if speech:
        write_wav(folder / "speech.wav", spoken.samples, spoken.rate)
        (folder / "speech.txt").write_text(SPEECH_TEXT + "\n", encoding="utf-8")
        write_textgrid(
            folder / "speech.TextGrid", speech_tiers(spoken.phones, spoken.words), spoken.duration_s
        )
    else:
        log.warning("visemesh.speech.espeak is not available: the demo session has no speech")
    pix = camera.chart_patch_pixels(cal)
    corners = [pix[k - 1] for k in CORNER_PATCHES]  # patch numbers are 1-based
    toml = folder / "session.toml"
    toml.write_text(session_toml(chart_corners=corners, speech=speech), encoding="utf-8")
    return toml


def set_port(toml: Path, port: str) -> None:
    """Rewrite the [capture] port line of a session.toml, atomically: a demo killed meanwhile
    leaves the file whole, naming one port or the other."""
    from pipeline.workspace import write_atomic

    text = toml.read_text(encoding="utf-8")
    new, n = re.subn(r'(?m)^port = ".*"$', f'port = "{port}"', text, count=1)
    if n != 1:
        raise ValueError(f"{toml}: no [capture] port line to set")
    write_atomic(toml, new.encode("utf-8"))


def run_demo(args: argparse.Namespace) -> int:
    from pipeline.cli import main
    from studio.emulator import Emulator

    workspace = Path(getattr(args, "workspace", None) or "workspace")
    folder = Path(args.dir) if args.dir else workspace / "demo"
    toml = folder / "session.toml"
    if not toml.exists():
        print(f"building the demo session in {folder} ...")
        build_session(folder)
    with Emulator(baudrate=921600) as emu:
        port = emu.start_pty()
        set_port(toml, port)
        print(f"emulated range finder on {port}")
        argv = ["run", str(folder), "--workspace", str(workspace)]
        for override in getattr(args, "overrides", None) or []:
            argv += ["--set", override]
        if getattr(args, "verbose", 0):
            argv.insert(0, "-" + "v" * int(args.verbose))
        try:
            code = main(argv)
        finally:
            # The pty dies with the emulator; leave the session as it was built.
            set_port(toml, PLACEHOLDER_PORT)
    print(f"session: {folder}")
    out = workspace / "out" / "demo"
    print(f"outputs: {out}")
    for name, what in OUTPUTS:
        path = out / name
        state = "" if path.exists() else "  (not made: see the errors above)"
        print(f"  {what:18s} {path}{state}")
    return code


def register_demo(subparsers) -> None:
    """The ``visemesh demo [DIR]`` command (entry point group visemesh.commands)."""
    p = subparsers.add_parser("demo", help="build the virtual studio session and run it end to end")
    p.add_argument(
        "dir", nargs="?", default=None, help="session folder (default: <workspace>/demo)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        metavar="STAGE.PARAM=VALUE",
        help="override a stage parameter, as for run (repeatable)",
    )
    p.set_defaults(handler=run_demo)
