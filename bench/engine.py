"""Engine overhead: deciding that 200 cached entries are up to date, running trivial stages,
and `visemesh --help`.

Targets (issue 2, this 2-core machine): the 200-entry no-op check under 0.5 s beyond interpreter
start-up; `visemesh --help` under 0.3 s. Run: .venv/bin/python bench/engine.py
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOY = "tests.toy_pipeline:PIPELINE"
LETTERS = 66  # 3 mapped stages x 66 + 3 unmapped = 201 nodes


def wall(cmd: list[str], env: dict[str, str], repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
        times.append(time.perf_counter() - start)
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed: {done.stderr}")
    return statistics.median(times)


def main() -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as tmp:
        session = Path(tmp) / "toy"
        session.mkdir()
        letters = ", ".join(f'"l{i:02d}"' for i in range(LETTERS))
        (session / "session.toml").write_text(f'[session]\nname = "toy"\nletters = [{letters}]\n')
        (session / "words.txt").write_text("hello\n")
        workspace = Path(tmp) / "ws"
        base = [sys.executable, "-m", "pipeline", "--workspace", str(workspace), "--pipeline", TOY]
        first = wall(base + ["run", str(session), "--scheduler", "threads"], env, repeat=1)
        nodes = 3 * LETTERS + 3
        startup = wall([sys.executable, "-c", "pass"], env)
        noop = wall(base + ["run", str(session)], env)
        help_s = wall([str(Path(sys.executable).parent / "visemesh"), "--help"], env)
        forced = wall(
            base + ["run", str(session), "--force", "clean", "--scheduler", "sync"], env, repeat=3
        )
    check = noop - startup
    print(f"graph: {nodes} nodes, all cached on the second run")
    print(f"interpreter start-up           {startup * 1000:7.1f} ms")
    print(
        f"no-op check of {nodes} entries   {noop * 1000:7.1f} ms wall, "
        f"{check * 1000:7.1f} ms beyond start-up  (target < 500 ms: {check / 0.5:.2f} of budget)"
    )
    print(
        f"visemesh --help                {help_s * 1000:7.1f} ms  "
        f"(target < 300 ms: {help_s / 0.3:.2f} of budget)"
    )
    print(
        f"cold run, threads              {first:7.2f} s  = {(first - startup) / nodes * 1000:.1f} ms per trivial stage"
    )
    print(
        f"re-run {LETTERS} trivial stages, sync {forced:7.2f} s  = "
        f"{(forced - noop) / LETTERS * 1000:.1f} ms per stage beyond the no-op check"
    )


if __name__ == "__main__":
    main()
