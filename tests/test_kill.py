"""kill -9 at random moments of a demo run: the next run's out/ is byte for byte an
uninterrupted run's, and no process of the killed run is left.

One uninterrupted demo gives the reference. A second workspace is then killed ten times, at
moments drawn from a seeded generator: first a cold run, then runs with some of their work
taken away again (whole stages' cache entries, scans in the session folder, files in out/),
each killed part-way (after a random number of the nodes it has to run, and a random fraction
of a second more) and then run to its end. This is the slowest test of the suite (several
minutes on two cores).
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from tests.demo_runs import demo_command, run_to_end
from tests.paths import ROOT

pytestmark = pytest.mark.slow

# The stages whose entries a trial may take away (capture's too: it re-reads the scans).
STAGES = (
    "capture",
    "cleanup",
    "fit",
    "uv_atlas",
    "meshes",
    "colour",
    "bake",
    "teeth",
    "texture",
    "contact_sheet",
    "segment",
    "timeline",
    "render",
    "encode",
    "export",
    "player",
)
TRIALS = 10
STRAY_WAIT_S = 10.0


def tree(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def kill_part_way(workspace: Path, session: Path, after_ran: int, extra_s: float) -> bool:
    """Start a demo in its own process group and SIGKILL its main process (only it: its workers
    must die by themselves) ``extra_s`` after its ``after_ran``-th node ran (0: after its
    start), so that the moment falls in its work however long the run; True when it was killed
    mid-run. Fails when any process of the group outlives it by STRAY_WAIT_S."""
    proc = subprocess.Popen(
        demo_command(workspace, session),
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        env=dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1"),
        start_new_session=True,
    )
    ran = threading.Semaphore(0)

    def count_ran() -> None:
        for line in proc.stdout:
            parts = line.split()
            if len(parts) >= 2 and parts[1] == "ran":
                ran.release()

    reader = threading.Thread(target=count_ran, daemon=True)
    reader.start()
    for _ in range(after_ran):
        while not ran.acquire(timeout=0.1):
            if proc.poll() is not None:
                reader.join()
                return False  # done before the moment came
    try:
        proc.wait(timeout=extra_s)
        reader.join()
        return False
    except subprocess.TimeoutExpired:
        pass
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + STRAY_WAIT_S
    while group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    stray = group_alive(proc.pid)
    if stray:
        os.killpg(proc.pid, signal.SIGKILL)
    reader.join(timeout=STRAY_WAIT_S)
    assert not stray, f"processes of the killed run were alive {STRAY_WAIT_S:.0f} s later"
    return True


def take_away(workspace: Path, session: Path, rng: random.Random) -> tuple[list[str], int]:
    """Remove some of a finished run's work: (what, for the failure message; how many nodes
    the next run must run again at least)."""
    gone, entries = [], 0
    for stage in rng.sample(STAGES, rng.randint(1, 3)):
        entries += len(list((workspace / "cache" / stage).glob("*/manifest.json")))
        shutil.rmtree(workspace / "cache" / stage, ignore_errors=True)
        gone.append(f"cache/{stage}")
    if rng.random() < 0.3:
        for scan in rng.sample(sorted((session / "scans").glob("*.ply")), 2):
            scan.unlink()
            gone.append(f"scans/{scan.name}")
    out = workspace / "out" / "demo"
    files = sorted(p for p in out.rglob("*") if p.is_file())
    if rng.random() < 0.5 and files:
        for path in rng.sample(files, min(5, len(files))):
            path.unlink()
            gone.append(path.relative_to(out).as_posix())
    return gone, entries


def test_kill_at_random_moments_then_a_run_gives_the_uninterrupted_outputs(tmp_path):
    from studio.demo import build_session

    built = tmp_path / "built"
    build_session(built)
    run_to_end(tmp_path / "reference", shutil.copytree(built, tmp_path / "ref-session"))
    reference = tree(tmp_path / "reference" / "out" / "demo")
    assert "video.mp4" in reference and "animation.glb" in reference

    workspace, session = tmp_path / "killed", shutil.copytree(built, tmp_path / "session")
    rng = random.Random(19)
    killed = 0
    for trial in range(TRIALS):
        gone, entries = take_away(workspace, session, rng) if trial else (["everything"], 90)
        # Killed after a random number of the nodes it must run, and a little into the next.
        after_ran, extra_s = rng.randint(0, max(0, entries - 1)), rng.uniform(0.05, 1.0)
        killed += kill_part_way(workspace, session, after_ran, extra_s)
        run_to_end(workspace, session)
        assert tree(workspace / "out" / "demo") == reference, (
            f"trial {trial}: killed {extra_s:.2f} s after its {after_ran}th node ran, with "
            f"{', '.join(gone)} taken away"
        )
        # A take killed before its rename leaves a temporary file; the next take removes it.
        assert not list(session.rglob(".*.tmp")), f"trial {trial}: a take's temporary file left"
        assert not list((workspace / "out").rglob(".*.tmp")), f"trial {trial}: out/ holds a temp"
    assert killed >= TRIALS - 2, f"only {killed} of {TRIALS} runs were still running when killed"
