"""`visemesh demo` run as a user runs it, in a process of its own (tests that need its outputs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.paths import ROOT


def demo_command(workspace: Path, session: Path | None = None) -> list[str]:
    """The command line: the demo built in `session` (default: <workspace>/demo) and run."""
    tail = [] if session is None else [str(session)]
    return [sys.executable, "-m", "pipeline", "--workspace", str(workspace), "demo", *tail]


def run_to_end(workspace: Path, session: Path | None = None) -> None:
    done = subprocess.run(
        demo_command(workspace, session),
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        timeout=900,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
