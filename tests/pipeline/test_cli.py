"""The command line: help, exit codes, one-line errors, -v tracebacks, python -m pipeline."""

from __future__ import annotations

import re
import subprocess
import sys

from tests.paths import ROOT


def test_python_m_pipeline_help_lists_the_commands():
    done = subprocess.run(
        [sys.executable, "-m", "pipeline", "--help"], capture_output=True, text=True, cwd=ROOT
    )
    assert done.returncode == 0
    for command in ("run", "status", "explain", "clean"):  # the commands' listing lines
        assert re.search(rf"^\s+{command}\s", done.stdout, re.M), command


def test_help_does_not_import_heavy_modules():
    code = (
        "import sys; from pipeline.cli import build_parser; build_parser(['--help']); "
        "heavy = sorted(m for m in ('numpy', 'dask', 'distributed', 'stages', 'rich') "
        "if m in sys.modules); print(heavy)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert done.stdout.strip() == "[]", done.stderr


def test_a_plugin_command_does_not_import_every_stage():
    # `visemesh visemes` imports stages.commands; the package must not pull in scipy with it.
    code = (
        "import sys; import stages.commands; "
        "print(sorted(m for m in ('scipy', 'stages.fit', 'stages.bake') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert done.stdout.strip() == "[]", done.stderr


def test_bad_usage_exits_2(visemesh, toy_session):
    code, out, err = visemesh("run", str(toy_session), "--set", "clean.repeats=2")
    assert code == 2
    assert err.strip() == (
        "visemesh: error: clean: unknown parameter 'repeats'; valid parameters "
        "are repeat, gain, sleep_s"
    )
    code, out, err = visemesh("run", str(toy_session), "--set", "nosuch.x=1")
    assert code == 2 and "no stage 'nosuch'" in err
    code, out, err = visemesh("run", str(toy_session), "--scheduler", "fast")
    assert code == 2 and "--scheduler fast: unknown" in err
    code, out, err = visemesh("run", str(toy_session / "nowhere"))
    assert code == 2 and "no session file here" in err
    code, out, err = visemesh("run", str(toy_session), "--only", "fitt")
    assert code == 2 and "--only fitt: no such stage" in err


def test_failed_stage_exits_1_and_verbose_shows_the_traceback(visemesh, toy_session):
    code, out, err = visemesh("run", str(toy_session), "--set", "words.fail=true")
    assert code == 1 and "Traceback" not in err
    code, out, err = visemesh("-v", "run", str(toy_session), "--set", "words.fail=true")
    assert code == 1 and "Traceback" in err and "raise ValueError" in err


def test_bad_pipeline_name(visemesh, toy_session):
    code, out, err = visemesh("run", str(toy_session), pipeline="tests.nosuch:PIPELINE")
    assert code == 2 and "pipeline 'tests.nosuch:PIPELINE' cannot be loaded" in err


def test_a_closed_pipe_ends_quietly(tmp_path, toy_session):
    letters = ", ".join(f'"l{i}"' for i in range(700))  # > 64 kB of status lines
    (toy_session / "session.toml").write_text(f"[session]\nletters = [{letters}]\n")
    code = (
        "import sys; from pipeline.cli import main; "
        f"sys.exit(main(['--workspace', {str(tmp_path / 'ws')!r}, '--pipeline', "
        f"'tests.toy_pipeline:PIPELINE', 'status', {str(toy_session)!r}]))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    proc.stdout.read(10)
    proc.stdout.close()  # like `| head -c 10`
    err = proc.stderr.read().decode()
    assert proc.wait() == 141
    assert "Traceback" not in err
