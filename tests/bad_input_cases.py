"""Helpers of tests/test_bad_input.py: a small valid "files" session, a sandbox per case, and a
runner for the real CLI.

The base session (`build_base`) has two visemes (a user TOML inventory: neutral "sil" and
"aa"), a 96x114 range-finder scan of the synthetic subject for each (about 2 900 points, PLY),
their landmarks, a 256x192 photo of each from the studio camera with the colour chart in frame
(its corners given, so no detection), camera.json for that camera, a 1 s speech.wav with a
transcript and a TextGrid of its phones. Each case copies it into its own folder (`Sandbox`),
changes one thing and runs ``visemesh --workspace <case>/ws run <case>/session ...``.

Runs. A fresh ``python -m pipeline`` costs 1.5-3 s on the 2-core machine before it reads the
session (importing the stages), times 60 cases. `CliServer` pays it once: a process that has
imported the pipeline forks one child per case; the child points its stdout and stderr (the
file descriptors, so anything a library prints is seen too) at files, runs
`pipeline.cli.main(argv)` exactly as ``python -m pipeline`` does (an exception escaping it is
printed as a traceback, exit status 1) and exits with its status. `run_fresh` runs a case in a
new ``python -m pipeline`` instead; the suite does that for a few cases, so the entry point
itself is covered. Either way a case that runs past its limit is killed (its whole process
group) and reported as such.

``python -m tests.bad_input_cases serve`` is the server's entry point (one JSON request a line
on stdin, one JSON answer a line on stdout).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import wave
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
VISEMES = ("sil", "aa")  # the user inventory's visemes; "sil" is its neutral
CHANGED = "aa"  # the viseme whose files the scan and photo cases damage
SPEECH_S = 1.0
RATE_HZ = 16000
# The studio camera at a quarter of its resolution (the same view): photos in 0.7 s, not 4.5.
CAMERA_SCALE = 0.25
SCAN_GRID = dict(width=96, height=114, fx=190.0, fy=190.0)

# session.toml of the base, as TOML literals per section and key (a case edits one).
BASE_TABLES: dict[str, dict[str, str]] = {
    "session": {"name": '"bad"', "visemes": '"visemes.toml"'},
    "capture": {
        "source": '"files"',
        "scans": '"scans/{viseme}.ply"',
        "landmarks": '"landmarks/{viseme}.json"',
        "units": '"m"',
        "scanner_position_m": "[0.0, 0.0, 0.0]",
    },
    "camera": {
        "photos": '"photos/{viseme}.tif"',
        "encoding": '"srgb_display"',
        "calibration": '"camera.json"',
    },  # chart_corners_px: see build_base
    "speech": {
        "audio": '"speech.wav"',
        "transcript": '"speech.txt"',
        "labels": '"speech.TextGrid"',
    },
    "render": {"fps": "30", "size": "[128, 128]", "texture_px": "128", "interpolation": '"sine"'},
}


def toml_text(tables: dict[str, dict[str, str]]) -> str:
    return "".join(
        f"[{section}]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items()) + "\n"
        for section, keys in tables.items()
    )


def env() -> dict[str, str]:
    out = dict(os.environ)
    out["PYTHONPATH"] = str(ROOT) + (
        os.pathsep + out["PYTHONPATH"] if out.get("PYTHONPATH") else ""
    )
    out.pop("VISEMESH_PIPELINE", None)
    return out


# -- the base session ---------------------------------------------------------------------------


def write_wav(path: Path, samples, rate: int = RATE_HZ) -> None:
    import numpy as np

    with wave.open(str(path), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(rate)
        out.writeframes(np.asarray(samples, "<i2").tobytes())


def speech_samples(seconds: float = SPEECH_S):
    import numpy as np

    t = np.arange(int(round(seconds * RATE_HZ))) / RATE_HZ
    return np.round(0.3 * 32767 * np.sin(2 * np.pi * 220 * t)).astype("<i2")


def write_labels(path: Path, end_s: float = 0.9, duration_s: float = SPEECH_S) -> None:
    """A TextGrid ("words", "phones") of "ma": M then AA, ending at ``end_s``."""
    from visemesh.speech.labels import write_textgrid

    mid = 0.1 + (end_s - 0.1) / 3
    write_textgrid(
        path,
        [("words", [(0.1, end_s, "ma")]), ("phones", [(0.1, mid, "M"), (mid, end_s, "AA")])],
        duration_s,
    )


def scan_points(viseme: str):
    """(n, 3) float64 metres: the range finder's view of the subject, as the device sees it."""
    from studio import scanner

    return scanner.scan_points(viseme, scanner.ScannerGrid(**SCAN_GRID), seed=0)


def small_camera():
    import dataclasses

    from studio import camera

    c = camera.calibration()
    s = CAMERA_SCALE
    return dataclasses.replace(
        c,
        width=round(c.width * s),
        height=round(c.height * s),
        fx=c.fx * s,
        fy=c.fy * s,
        cx=(c.cx + 0.5) * s - 0.5,
        cy=(c.cy + 0.5) * s - 0.5,
    )


def build_base(folder: Path) -> dict[str, dict[str, str]]:
    """Write the valid base session's files into ``folder`` (session.toml too); returns its
    tables (`BASE_TABLES` with the chart's corners)."""
    import numpy as np

    from studio import camera, landmarks
    from visemesh.formats import write_json, write_ply
    from visemesh.speech.phonemes import PHONES
    from visemesh.texture.chart import CORNER_PATCHES

    folder = Path(folder)
    for sub in ("scans", "photos", "landmarks"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for v in VISEMES:
        write_ply(folder / "scans" / f"{v}.ply", scan_points(v).astype(np.float32))
        write_json(folder / "landmarks" / f"{v}.json", landmarks.landmarks_json(v))
    cal = small_camera()
    for v in VISEMES:
        camera.write_photo(folder / "photos" / f"{v}.tif", camera.photo(v, cal))
    write_json(folder / "camera.json", cal.to_json())
    pix = camera.chart_patch_pixels(cal)
    corners = [pix[k - 1] for k in CORNER_PATCHES]
    write_wav(folder / "speech.wav", speech_samples())
    (folder / "speech.txt").write_text("ma\n", encoding="utf-8")
    write_labels(folder / "speech.TextGrid")
    rest = ", ".join(f'"{p}"' for p in PHONES if p != "sil")
    (folder / "visemes.toml").write_text(
        f'visemes = ["sil", "aa"]\nneutral = "sil"\n\n[phonemes]\naa = [{rest}]\n', encoding="utf-8"
    )
    tables = json.loads(json.dumps(BASE_TABLES))
    tables["camera"]["chart_corners_px"] = (
        "[" + ", ".join(f"[{x:.2f}, {y:.2f}]" for x, y in corners) + "]"
    )
    (folder / "session.toml").write_text(toml_text(tables), encoding="utf-8")
    return tables


@dataclass
class Sandbox:
    """One case's folder: ``session/`` (a copy of the base), ``ws/`` (its workspace) and room
    beside them for files outside the session. A case edits `tables` (session.toml is written
    from them afterwards) or sets `text` to write session.toml verbatim."""

    root: Path
    tables: dict[str, dict[str, str]]
    text: str | None = None
    keep: list[int] = field(default_factory=list)  # fds held open while the case runs

    @property
    def session(self) -> Path:
        return self.root / "session"

    @property
    def ws(self) -> Path:
        return self.root / "ws"

    def set(self, section: str, key: str, literal: str) -> None:
        self.tables.setdefault(section, {})[key] = literal

    def write_toml(self) -> None:
        text = self.text if self.text is not None else toml_text(self.tables)
        (self.session / "session.toml").write_text(text, encoding="utf-8")

    def close(self) -> None:
        for fd in self.keep:
            try:
                os.close(fd)
            except OSError:
                pass
        self.keep.clear()


def sandbox(base: Path, tables: dict[str, dict[str, str]], root: Path) -> Sandbox:
    root.mkdir(parents=True)
    shutil.copytree(base, root / "session", symlinks=True)
    return Sandbox(root=root, tables=json.loads(json.dumps(tables)))


# -- what a run left --------------------------------------------------------------------------

# The workspace's own bookkeeping: a refused run may leave these, but no entry and no output.
BOOKKEEPING = ("cache", "runs", "state", "tmp", "quarantine", ".lock")


def leftovers(ws: Path) -> list[str]:
    """What a refused run must not have left: any file under cache/ (an entry, its manifest),
    any file under out/, and any file elsewhere in the workspace outside its bookkeeping
    (a session named "..", published beside out/)."""
    found = []
    if (ws / "cache").is_dir():
        found += [
            f"cache/{p.relative_to(ws / 'cache').as_posix()}"
            for p in sorted((ws / "cache").rglob("*"))
            if p.is_file()
        ]
    if (ws / "out").is_dir():
        found += [
            f"out/{p.relative_to(ws / 'out').as_posix()}"
            for p in sorted((ws / "out").rglob("*"))
            if p.is_file()
        ]
    if ws.is_dir():
        for top in sorted(ws.iterdir()):
            if top.name in BOOKKEEPING or top.name == "out":
                continue
            files = [top] if top.is_file() else sorted(p for p in top.rglob("*") if p.is_file())
            found += [p.relative_to(ws).as_posix() for p in files]
    return found


@dataclass
class Outcome:
    code: int | None
    stdout: str
    stderr: str
    seconds: float
    timed_out: bool = False
    how: str = "forked"

    def describe(self, tail: int = 1500) -> str:
        state = (
            f"killed after {self.seconds:.0f} s (still running)"
            if self.timed_out
            else f"exit {self.code} after {self.seconds:.1f} s"
        )
        out = self.stdout[-tail:]
        return (
            f"{state} ({self.how})\n--- stderr ---\n{self.stderr.rstrip()}\n"
            f"--- stdout (tail) ---\n{out.rstrip()}"
        )


# -- running the CLI ----------------------------------------------------------------------------


def run_fresh(argv: list[str], limit_s: float, folder: Path) -> Outcome:
    """``python -m pipeline ARGV`` in a new process (its own process group, killed whole at
    ``limit_s``)."""
    started = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", *argv],
        cwd=ROOT,
        env=env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=limit_s)
        timed_out = False
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        timed_out = True
    return Outcome(
        None if timed_out else proc.returncode,
        out.decode("utf-8", "replace"),
        err.decode("utf-8", "replace"),
        time.perf_counter() - started,
        timed_out,
        how="python -m pipeline",
    )


class CliServer:
    """A warm process that runs the CLI in a forked child per request (see the module
    docstring). One request at a time; use one server per worker thread."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.bad_input_cases", "serve"],
            cwd=ROOT,
            env=env(),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=None,
            text=True,
            bufsize=1,
            start_new_session=True,
        )
        self.ready = False

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        if not self.ready:
            line = self.proc.stdout.readline()
            if not line or not json.loads(line).get("ready"):
                raise RuntimeError(f"the CLI server did not start (said {line!r})")
            self.ready = True

    def run(self, argv: list[str], limit_s: float, folder: Path) -> Outcome:
        self.wait_ready()
        out, err = folder / "cli.stdout", folder / "cli.stderr"
        request = {"argv": argv, "stdout": str(out), "stderr": str(err), "limit_s": limit_s}
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the CLI server died")
        answer = json.loads(line)
        return Outcome(
            answer["code"],
            out.read_text("utf-8", "replace"),
            err.read_text("utf-8", "replace"),
            answer["seconds"],
            answer["timed_out"],
        )

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()


def _child(request: dict[str, Any], main: Callable[[list[str]], int]) -> None:
    """In the forked child: run the CLI as ``python -m pipeline`` would, then exit."""
    import traceback

    code = 1
    try:
        os.setsid()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        fd_in = os.open(os.devnull, os.O_RDONLY)
        fd_out = os.open(request["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        fd_err = os.open(request["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd_in, 0)
        os.dup2(fd_out, 1)
        os.dup2(fd_err, 2)
        for fd in (fd_in, fd_out, fd_err):
            os.close(fd)
        sys.argv = ["visemesh", *request["argv"]]
        try:
            code = main(request["argv"])
        except SystemExit as exc:
            if exc.code is None or isinstance(exc.code, int):
                code = exc.code or 0
            else:
                print(exc.code, file=sys.stderr)
                code = 1
        except BaseException:  # what the interpreter does with an uncaught exception
            traceback.print_exc()
            code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code if isinstance(code, int) else 1)


def serve() -> None:
    """The server loop: import what a run needs, then fork one child per request line."""
    import dask.threaded  # noqa: F401 - warm imports only; the children start from here

    from pipeline import engine  # noqa: F401 - warm imports only
    from pipeline.cli import main
    from pipeline.loader import load_pipeline, pipeline_ref

    load_pipeline(pipeline_ref())
    try:
        import colour  # noqa: F401 - the colour stage's library, 3-5 s to import
    except ImportError:
        pass
    reply = sys.stdout
    print(json.dumps({"ready": True}), file=reply, flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        sys.stdout.flush()
        sys.stderr.flush()
        started = time.perf_counter()
        pid = os.fork()
        if pid == 0:
            _child(request, main)
        deadline = started + request["limit_s"]
        timed_out = False
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.perf_counter() > deadline:
                os.killpg(pid, signal.SIGKILL)
                _, status = os.waitpid(pid, 0)
                timed_out = True
                break
            time.sleep(0.01)
        code = None if timed_out else os.waitstatus_to_exitcode(status)
        print(
            json.dumps(
                {"code": code, "timed_out": timed_out, "seconds": time.perf_counter() - started}
            ),
            file=reply,
            flush=True,
        )


if __name__ == "__main__":
    if sys.argv[1:] == ["serve"]:
        serve()
    else:
        sys.exit("usage: python -m tests.bad_input_cases serve")
