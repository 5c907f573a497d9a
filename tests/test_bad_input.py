"""Bad input through the real CLI: every case exits 2 (bad input or usage) or 1 (a device that
does not answer), says so in exactly one stderr line ``visemesh: error: ...`` naming the file,
key or flag that is wrong, and, refused before anything runs, caches and publishes nothing.

Each case copies a small valid "files" session (tests/bad_input_cases.py: two visemes from a
user TOML inventory, tiny scans, photos, camera.json, a 1 s speech.wav with labels), changes
one thing, and runs ``visemesh --workspace WS run SESSION --only <the stage that reads it>``.
The cases run up front, two at a time, when the module's first case asks for its outcome (the
`outcomes` fixture); most in a child forked from a warm CLI process, a few (FRESH) in a new
``python -m pipeline``.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

from tests import bad_input_cases as bic

WORKERS = 2
LIMIT_S = 60.0
# Bake is the first reader of camera.json: refused up front it answers in a second; let
# through, the whole scan -> fit -> atlas -> colour chain runs first (35 s here).
BAKE_LIMIT_S = 20.0
ONE_LINE = "visemesh: error:"


@dataclass(frozen=True)
class Case:
    id: str
    mutate: Callable[[bic.Sandbox], list[str] | None] | None
    args: tuple[str, ...]
    names: tuple[str, ...]  # what the error line must name
    code: int = 2
    clean: bool = True  # refused before anything ran: no entry, no output
    limit_s: float = LIMIT_S
    fresh: bool = False  # run in a new `python -m pipeline`
    absent: Callable[[bic.Sandbox], Path] | None = None  # a path the run must not create


# -- mutations ----------------------------------------------------------------------------------


def setting(section: str, key: str, literal: str):
    def mutate(sb: bic.Sandbox) -> None:
        sb.set(section, key, literal)

    return mutate


def session_text(text: str):
    def mutate(sb: bic.Sandbox) -> None:
        sb.text = text

    return mutate


def append_toml(extra: str):
    def mutate(sb: bic.Sandbox) -> None:
        sb.text = bic.toml_text(sb.tables) + extra

    return mutate


def write_bytes(rel: str, data: bytes):
    def mutate(sb: bic.Sandbox) -> None:
        (sb.session / rel).write_bytes(data)

    return mutate


def garbage(n: int = 4096, seed: int = 1) -> bytes:
    import numpy as np

    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


SCAN = f"scans/{bic.CHANGED}.ply"
SCAN_NAME = f"{bic.CHANGED}.ply"
LANDMARKS = f"landmarks/{bic.CHANGED}.json"
LANDMARKS_NAME = f"{bic.CHANGED}.json"
PHOTO = f"photos/{bic.CHANGED}.tif"
PHOTO_NAME = f"{bic.CHANGED}.tif"


def ply_header(old: bytes, new: bytes):
    """Replace the header line matching the regex ``old`` with ``new``."""

    def mutate(sb: bic.Sandbox) -> None:
        path = sb.session / SCAN
        head, sep, body = path.read_bytes().partition(b"end_header\n")
        changed, n = re.subn(rb"(?m)^" + old + rb"$", new, head, count=1)
        assert n == 1, (old, head)
        path.write_bytes(changed + sep + body)

    return mutate


def ply_truncated(sb: bic.Sandbox) -> None:
    path = sb.session / SCAN
    head, sep, body = path.read_bytes().partition(b"end_header\n")
    path.write_bytes(head + sep + body[: len(body) // 2 + 5])


def ply_points(change: Callable):
    def mutate(sb: bic.Sandbox) -> None:
        from visemesh.formats import read_ply, write_ply

        path = sb.session / SCAN
        points = read_ply(path).points.astype("float64")
        write_ply(path, change(points).astype("float32"))

    return mutate


def with_nan(points):
    points = points.copy()
    points[[7, 100, 2000]] = float("nan")
    return points


def inventory(text: str):
    def mutate(sb: bic.Sandbox) -> None:
        (sb.session / "visemes.toml").write_text(text, encoding="utf-8")

    return mutate


def landmark_70(sb: bic.Sandbox) -> None:
    path = sb.session / LANDMARKS
    data = json.loads(path.read_text())
    data["points"]["70"] = data["points"].pop("48")
    path.write_text(json.dumps(data))


def grey_photo(sb: bic.Sandbox) -> None:
    import numpy as np
    import OpenImageIO as oiio

    from visemesh.texture.images import write_image

    cam = json.loads((sb.session / "camera.json").read_text())
    data = np.full((cam["height"], cam["width"], 1), 30000, np.uint16)
    spec = oiio.ImageSpec(cam["width"], cam["height"], 1, oiio.UINT16)
    path = sb.session / PHOTO
    path.unlink()
    write_image(path, data, spec)


def camera_missing_keys(sb: bic.Sandbox) -> None:
    path = sb.session / "camera.json"
    data = json.loads(path.read_text())
    del data["fx"], data["rotation"]
    path.write_text(json.dumps(data))


def empty_wav(sb: bic.Sandbox) -> None:
    bic.write_wav(sb.session / "speech.wav", [])


def labels_past_end(sb: bic.Sandbox) -> None:
    bic.write_labels(sb.session / "speech.TextGrid", end_s=3.0, duration_s=3.0)


def outside_copy(sb: bic.Sandbox) -> Path:
    """A valid copy of speech.wav beside the session folder, not in it."""
    (sb.root / "outside").mkdir(exist_ok=True)
    target = sb.root / "outside" / "speech.wav"
    shutil.copy(sb.session / "speech.wav", target)
    return target


def audio_absolute(sb: bic.Sandbox) -> None:
    sb.set("speech", "audio", json.dumps(str(outside_copy(sb))))


def audio_symlink(sb: bic.Sandbox) -> None:
    target = outside_copy(sb)
    (sb.session / "speech.wav").unlink()
    (sb.session / "speech.wav").symlink_to(target)


def scans_outside(sb: bic.Sandbox) -> None:
    shutil.copytree(sb.session / "scans", sb.root / "other")
    sb.set("capture", "scans", '"../other/{viseme}.ply"')


def name_absolute(sb: bic.Sandbox) -> None:
    sb.set("session", "name", json.dumps(str(sb.root / "elsewhere" / "folder")))


def missing_scan(sb: bic.Sandbox) -> None:
    (sb.session / SCAN).unlink()


def serial(port: Callable[[bic.Sandbox], str]):
    def mutate(sb: bic.Sandbox) -> None:
        shutil.rmtree(sb.session / "scans")  # nothing taken yet: capture asks the device
        sb.set("capture", "source", '"serial"')
        sb.set("capture", "port", json.dumps(port(sb)))

    return mutate


def no_device(sb: bic.Sandbox) -> str:
    return str(sb.root / "dev" / "ttyNOTHING")


def silent_pty(sb: bic.Sandbox) -> str:
    """A pty whose other end is held open by the test and never answers."""
    master, slave = os.openpty()
    sb.keep += [master, slave]
    return os.ttyname(slave)


# -- the cases ----------------------------------------------------------------------------------

SEG = ("--only", "segment")
CAP = ("--only", "capture")
TIM = ("--only", "timeline")
COL = ("--only", "colour")
BAKE = ("--only", "bake")

CASES = [
    # session.toml
    Case(
        "session-not-toml",
        session_text('[session\nname = "bad"\n'),
        SEG,
        ("session.toml",),
        fresh=True,
    ),
    Case("session-unknown-section", append_toml("[bogus]\nx = 1\n"), SEG, ("[bogus]",)),
    Case("session-unknown-key", setting("render", "fpss", "30"), SEG, ("fpss", "[render]")),
    Case("session-wrong-type", setting("render", "fps", '"thirty"'), TIM, ("[render] fps",)),
    Case("name-dotdot", setting("session", "name", '".."'), SEG, ("[session] name",)),
    Case(
        "name-absolute-folder",
        name_absolute,
        SEG,
        ("[session] name",),
        absent=lambda sb: sb.root / "elsewhere",
    ),
    Case("name-with-slash", setting("session", "name", '"a/b"'), SEG, ("[session] name",)),
    Case(
        "name-control-char",
        setting("session", "name", '"bad\\u0007name"'),
        SEG,
        ("[session] name",),
    ),
    Case("fps-0", setting("render", "fps", "0"), TIM, ("[render] fps",)),
    Case("fps-10000", setting("render", "fps", "10000"), TIM, ("[render] fps",)),
    Case("size-0x0", setting("render", "size", "[0, 0]"), SEG, ("[render] size",)),
    Case("size-one-number", setting("render", "size", "[512]"), SEG, ("[render] size",)),
    Case("size-100000", setting("render", "size", "[100000, 100000]"), SEG, ("[render] size",)),
    Case("size-odd-511", setting("render", "size", "[511, 512]"), SEG, ("[render] size",)),
    Case("texture-px-0", setting("render", "texture_px", "0"), SEG, ("[render] texture_px",)),
    Case(
        "interpolation-bogus",
        setting("render", "interpolation", '"bogus"'),
        TIM,
        ("[render] interpolation",),
    ),
    Case("source-usb", setting("capture", "source", '"usb"'), CAP, ("[capture] source",)),
    Case("units-inch", setting("capture", "units", '"inch"'), CAP, ("[capture] units",)),
    Case(
        "scanner-position-2-numbers",
        setting("capture", "scanner_position_m", "[0, 0]"),
        CAP,
        ("[capture] scanner_position_m",),
    ),
    Case(
        "chart-corners-3-pairs",
        setting("camera", "chart_corners_px", "[[10, 10], [50, 10], [50, 40]]"),
        COL,
        ("[camera] chart_corners_px",),
    ),
    Case("audio-absolute-outside", audio_absolute, SEG, ("[speech] audio",)),
    Case("scans-parent-folder", scans_outside, CAP, ("[capture] scans",)),
    Case("audio-symlink-outside", audio_symlink, SEG, ("speech.wav", "outside")),
    # the viseme inventory
    Case(
        "inventory-viseme-escapes",
        inventory('visemes = ["sil", "../../escape"]\n'),
        CAP,
        ("../../escape",),
        absent=lambda sb: sb.root / "escape.ply",
    ),
    Case(
        "inventory-viseme-twice",
        inventory('visemes = ["sil", "aa", "aa"]\n'),
        TIM,
        ("visemes.toml",),
    ),
    Case("inventory-not-toml", inventory("visemes = [sil, aa\n"), TIM, ("visemes.toml",)),
    Case("scan-missing", missing_scan, CAP, (SCAN_NAME,)),
    # the command line
    Case("jobs-negative", None, SEG + ("-j", "-3"), ("-j",)),
    Case("jobs-zero", None, SEG + ("-j", "0"), ("-j",)),
    Case("jobs-not-a-number", None, SEG + ("-j", "x"), ("-j",), fresh=True),
    Case("wait-negative", None, SEG + ("--wait", "-5"), ("--wait",)),
    Case("wait-nan", None, SEG + ("--wait", "nan"), ("--wait",)),
    Case("scheduler-bogus", None, SEG + ("--scheduler", "bogus"), ("--scheduler bogus",)),
    Case("only-no-such-stage", None, ("--only", "nosuchstage"), ("--only nosuchstage",)),
    Case("force-no-such-stage", None, SEG + ("--force", "nosuchstage"), ("--force nosuchstage",)),
    Case("set-unknown-param", None, SEG + ("--set", "fit.nosuch=1"), ("fit", "nosuch")),
    Case("set-bad-format", None, SEG + ("--set", "badformat"), ("--set", "badformat")),
    Case("set-setting-not-param", None, SEG + ("--set", "render.fps=60"), ("render", "fps")),
    Case("recapture-files-session", None, CAP + ("--recapture",), ("--recapture",)),
    # scans
    Case("scan-empty", write_bytes(SCAN, b""), CAP, (SCAN_NAME,)),
    Case(
        "scan-vertex-count-20k59",
        ply_header(rb"element vertex \d+", b"element vertex 20k59"),
        CAP,
        (SCAN_NAME,),
    ),
    Case(
        "scan-property-quad",
        ply_header(rb"property float x", b"property quad x"),
        CAP,
        (SCAN_NAME,),
    ),
    Case("scan-truncated-body", ply_truncated, CAP, (SCAN_NAME,)),
    Case("scan-nan-coordinates", ply_points(with_nan), CAP, (SCAN_NAME,)),
    Case("scan-10-points", ply_points(lambda p: p[:10]), CAP, (SCAN_NAME,)),
    Case("scan-garbage-bytes", write_bytes(SCAN, garbage()), CAP, (SCAN_NAME,), fresh=True),
    Case("scan-millimetres-as-metres", ply_points(lambda p: p * 1000.0), CAP, (SCAN_NAME, "units")),
    Case(
        "landmarks-not-json",
        write_bytes(LANDMARKS, b'{"scheme": "ibug68", "points": {'),
        CAP,
        (LANDMARKS_NAME,),
    ),
    Case("landmark-index-70", landmark_70, CAP, (LANDMARKS_NAME, "70")),
    # photos and the camera
    Case("photo-not-an-image", write_bytes(PHOTO, garbage(20000, seed=2)), COL, (PHOTO_NAME,)),
    Case("photo-one-channel", grey_photo, COL, (PHOTO_NAME,)),
    Case(
        "camera-not-json",
        write_bytes("camera.json", b'{"width": 256, "height": '),
        BAKE,
        ("camera.json",),
        limit_s=BAKE_LIMIT_S,
    ),
    Case(
        "camera-missing-keys",
        camera_missing_keys,
        BAKE,
        ("camera.json", "fx"),
        limit_s=BAKE_LIMIT_S,
    ),
    # speech
    Case("audio-empty-wav", empty_wav, SEG, ("speech.wav",)),
    Case(
        "audio-garbage-bytes",
        write_bytes("speech.wav", garbage(8000, seed=3)),
        SEG,
        ("speech.wav",),
    ),
    Case(
        "transcript-not-utf8",
        write_bytes("speech.txt", b"ma caf\xe9 \xff\xfe\n"),
        SEG + ("--set", "segment.method=align"),
        ("speech.txt",),
    ),
    Case(
        "labels-textgrid-unparsable",
        write_bytes(
            "speech.TextGrid",
            b'File type = "ooTextFile"\nObject class = "TextGrid"\n'
            b"xmin = oops\nxmax = \ntiers? <exists>\nsize = 2\n",
        ),
        SEG,
        ("speech.TextGrid",),
    ),
    Case("labels-past-audio-end", labels_past_end, SEG, ("speech.TextGrid",)),
    # a device that does not answer: a fault, exit 1; other stages may have run
    Case(
        "serial-port-nothing-there",
        serial(no_device),
        CAP,
        ("ttyNOTHING",),
        code=1,
        clean=False,
        fresh=True,
    ),
    Case(
        "serial-port-silent-pty",
        serial(silent_pty),
        CAP + ("--set", "capture.timeout_s=0.2", "--set", "capture.retries=1"),
        ("/dev/pts/",),
        code=1,
        clean=False,
    ),
]

# Controls: the base session itself runs (so a case fails for what it changed, nothing else).
CONTROLS = [("segment", SEG), ("capture", CAP), ("timeline", TIM)]


# -- running them -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_input_base") / "session"
    tables = bic.build_base(folder)
    return folder, tables


@pytest.fixture(scope="module")
def outcomes(request, tmp_path_factory):
    """Outcome of every selected case and control, run up front, WORKERS at a time."""
    here = request.module.__name__
    wanted_cases, wanted_controls = [], []
    for item in request.session.items:
        spec = getattr(item, "callspec", None)
        if getattr(getattr(item, "module", None), "__name__", None) != here or spec is None:
            continue
        if "case" in spec.params:
            wanted_cases.append(spec.params["case"])
        elif "control" in spec.params:
            wanted_controls.append(spec.params["control"])
    servers = [bic.CliServer() for _ in range(WORKERS)]  # warming while the base is built
    try:
        folder, tables = request.getfixturevalue("base")
        root = tmp_path_factory.mktemp("bad_input_cases")
        jobs = []
        for case in wanted_cases:
            sb = bic.sandbox(folder, tables, root / case.id)
            extra = case.mutate(sb) if case.mutate else None
            sb.write_toml()
            jobs.append(
                (case.id, sb, list(case.args) + list(extra or ()), case.limit_s, case.fresh)
            )
        for name, args in wanted_controls:
            sb = bic.sandbox(folder, tables, root / f"control-{name}")
            sb.write_toml()
            jobs.append((f"control-{name}", sb, list(args), LIMIT_S, False))
        idle: queue.Queue = queue.Queue()
        for server in servers:
            idle.put(server)

        def run(job):
            key, sb, args, limit_s, fresh = job
            argv = ["--workspace", str(sb.ws), "run", str(sb.session), *args]
            if fresh:
                return key, sb, bic.run_fresh(argv, limit_s, sb.root)
            server = idle.get()
            try:
                return key, sb, server.run(argv, limit_s, sb.root)
            finally:
                idle.put(server)

        # The slow ones first, so that they overlap the many quick ones.
        jobs.sort(key=lambda j: (-j[3], not j[4]))
        with ThreadPoolExecutor(WORKERS) as pool:
            done = {key: (sb, got) for key, sb, got in pool.map(run, jobs)}
        for sb, _ in done.values():
            sb.close()
        yield done
    finally:
        for server in servers:
            server.close()


def problems(case: Case, sb: bic.Sandbox, got: bic.Outcome) -> list[str]:
    """Everything the case's outcome gets wrong, in words."""
    found = []
    if got.timed_out:
        found.append(
            f"still running after {case.limit_s:.0f} s: the bad input was not refused "
            f"before the stages ran"
        )
    elif got.code != case.code:
        found.append(f"exit code {got.code}, expected {case.code}")
    lines = got.stderr.strip().splitlines()
    if "Traceback" in got.stderr:
        found.append("stderr holds a traceback")
    if len(lines) != 1:
        found.append(f"stderr has {len(lines)} lines, expected exactly one")
    error = next((line for line in lines if line.startswith(ONE_LINE)), None)
    if not lines or not lines[0].startswith(ONE_LINE):
        found.append(f"stderr does not start with {ONE_LINE!r}")
    if error is not None:
        missing = [n for n in case.names if n not in error]
        if missing:
            found.append(f"the error line does not name {missing}")
    if case.clean:
        left = bic.leftovers(sb.ws)
        if left:
            more = f" and {len(left) - 6} more" if len(left) > 6 else ""
            found.append(f"the run left {', '.join(left[:6])}{more}")
    if case.absent is not None and case.absent(sb).exists():
        found.append(f"the run created {case.absent(sb)}")
    return found


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_refused_in_one_line(case, outcomes):
    sb, got = outcomes[case.id]
    found = problems(case, sb, got)
    assert not found, "; ".join(found) + "\n" + got.describe()


@pytest.mark.parametrize("control", CONTROLS, ids=[name for name, _ in CONTROLS])
def test_the_base_session_runs(control, outcomes):
    sb, got = outcomes[f"control-{control[0]}"]
    assert got.code == 0 and not got.timed_out, got.describe()


def test_case_ids_are_unique():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids)) and len(CASES) >= 45
