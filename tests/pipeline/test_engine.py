"""The engine as behaviour: what runs, what is cached and why, failures, kills, locks, schedulers.

Every test runs the toy pipeline (tests/toy_pipeline.py) through the real CLI.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import TOY
from tests.paths import ROOT


def statuses(out: str) -> dict[str, str]:
    """label -> status from the run's per-node lines."""
    found = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1] in ("ran", "cached", "failed", "skipped"):
            found[parts[0]] = parts[1]
    return found


def ran(out: str) -> set[str]:
    return {label for label, status in statuses(out).items() if status == "ran"}


def tree_digest(folder: Path) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".published.json"
    }


ALL = {
    "capture[a]",
    "capture[b]",
    "capture[c]",
    "clean[a]",
    "clean[b]",
    "clean[c]",
    "fit[a]",
    "fit[b]",
    "fit[c]",
    "words",
    "summary",
    "shout",
}


def test_first_run_runs_everything_second_run_nothing(visemesh, toy_session):
    code, out, _ = visemesh("run", str(toy_session))
    assert code == 0
    assert ran(out) == ALL
    published = visemesh.workspace / "out" / "toy"
    assert (
        published / "fits" / "b.txt"
    ).read_text() == "SCAN OF B\ngain 1.0\non SCAN OF A\ngain 1.0\non itself\n"
    assert sorted(p.name for p in (published / "pages").iterdir()) == ["a.txt", "b.txt", "c.txt"]
    code, out, _ = visemesh("run", str(toy_session))
    assert code == 0
    assert ran(out) == set() and set(statuses(out).values()) == {"cached"}


def test_param_change_reruns_only_what_depends_on_it(visemesh, toy_session):
    visemesh("run", str(toy_session))
    code, out, _ = visemesh("run", str(toy_session), "--set", "clean.repeat=2")
    assert code == 0
    assert ran(out) == {"clean[a]", "clean[b]", "clean[c]", "fit[a]", "fit[b]", "fit[c]", "summary"}
    assert "params: repeat 1 -> 2" in out
    # the same value written as a session table gives the same key: nothing re-runs
    (toy_session / "session.toml").write_text(
        (toy_session / "session.toml").read_text() + "\n[params.clean]\nrepeat = 2\n"
    )
    code, out, _ = visemesh("run", str(toy_session))
    assert code == 0 and ran(out) == set()


def test_float_param_given_as_int_gives_the_same_key(visemesh, toy_session):
    visemesh("run", str(toy_session), "--set", "clean.gain=2")
    code, out, _ = visemesh("run", str(toy_session), "--set", "clean.gain=2.0")
    assert code == 0 and ran(out) == set()


def test_version_bump_with_identical_output_stops_early(visemesh, toy_session):
    visemesh("run", str(toy_session))
    code, out, _ = visemesh(
        "run", str(toy_session), pipeline="tests.toy_pipeline:PIPELINE_CLEAN_V2"
    )
    assert code == 0
    assert ran(out) == {"clean[a]", "clean[b]", "clean[c]"}
    assert "version 1 -> 2" in out
    assert statuses(out)["fit[a]"] == statuses(out)["summary"] == "cached"


def test_input_file_change_reruns_its_consumers(visemesh, toy_session):
    visemesh("run", str(toy_session))
    (toy_session / "words.txt").write_text("goodbye\n")
    code, out, _ = visemesh("run", str(toy_session))
    assert ran(out) == {"words", "summary", "shout"}
    assert "input words changed" in out


def test_failed_stage_leaves_no_entry_and_withdraws_its_outputs(visemesh, toy_session):
    visemesh("run", str(toy_session))
    published = visemesh.workspace / "out" / "toy"
    assert (published / "shout.txt").exists()
    entries_before = sorted((visemesh.workspace / "cache" / "words").iterdir())
    code, out, err = visemesh("run", str(toy_session), "--set", "words.fail=true")
    assert code == 1
    assert statuses(out)["words"] == "failed"
    assert statuses(out)["summary"] == statuses(out)["shout"] == "skipped"
    assert "visemesh: error: words: ValueError: asked to fail" in err
    assert sorted((visemesh.workspace / "cache" / "words").iterdir()) == entries_before
    assert list((visemesh.workspace / "tmp").iterdir()) == []
    assert not (published / "shout.txt").exists()  # no stale result presented as current
    assert (published / "fits" / "a.txt").exists()


def test_corrupted_entry_is_reported_and_recomputed(visemesh, toy_session):
    visemesh("run", str(toy_session))
    before = tree_digest(visemesh.workspace / "out" / "toy")
    (entry,) = [
        p
        for p in (visemesh.workspace / "cache" / "clean").iterdir()
        if (p / "clean.txt").read_text().startswith("SCAN OF A")
    ]
    (entry / "clean.txt").write_text("SCAN OF A\ngain 9.9\n")  # same length, other bytes
    code, out, _ = visemesh("run", str(toy_session))
    assert code == 0
    assert ran(out) == {"clean[a]"}  # the rest cut off early
    assert "cache entry was corrupt" in out
    assert len(list((visemesh.workspace / "quarantine").iterdir())) == 1
    assert tree_digest(visemesh.workspace / "out" / "toy") == before


def test_force_and_only(visemesh, toy_session):
    visemesh("run", str(toy_session))
    code, out, _ = visemesh("run", str(toy_session), "--force", "clean[b]")
    assert ran(out) == {"clean[b]"} and "forced" in out
    code, out, _ = visemesh("run", str(toy_session), "--only", "fit", "--force", "capture")
    assert set(statuses(out)) == {f"{s}[{i}]" for s in ("capture", "clean", "fit") for i in "abc"}


def test_a_session_needs_only_the_files_of_the_stages_that_run(visemesh, toy_session):
    (toy_session / "words.txt").unlink()
    code, out, err = visemesh("run", str(toy_session), "--only", "fit")
    assert code == 0 and ran(out) >= {"fit[a]"}
    code, out, err = visemesh("run", str(toy_session))
    assert code == 2
    assert "[text] words = 'words.txt': file 'words.txt' not found" in err
    # what the files it has allow: fit and all it needs (summary reads fit and the words)
    assert err.strip().endswith("or run what the session's files allow: --only fit")
    assert len(err.strip().splitlines()) == 1
    code, out, err = visemesh("run", str(toy_session), "--only", "summary")
    assert code == 2 and "not found" in err and "--only fit" not in err


def test_source_runs_once_unless_recaptured(visemesh, toy_session):
    visemesh("run", str(toy_session))
    (toy_session / "session.toml").write_text(
        (toy_session / "session.toml").read_text() + '[text]\nport = "/dev/ttyUSB7"\n'
    )
    code, out, _ = visemesh("run", str(toy_session))
    assert code == 0 and ran(out) == set()  # the port says where, not what
    code, out, _ = visemesh("run", str(toy_session), "--recapture")
    assert {"capture[a]", "capture[b]", "capture[c]"} <= ran(out)
    assert "clean[a]" not in ran(out)  # same bytes captured: cut off


def test_run_record_says_what_ran_and_why(visemesh, toy_session):
    visemesh("run", str(toy_session))
    visemesh("run", str(toy_session), "--set", "clean.repeat=3")
    runs = sorted((visemesh.workspace / "runs").glob("*.json"))
    assert len(runs) == 2
    record = json.loads(runs[-1].read_text())
    nodes = {n["label"]: n for n in record["nodes"]}
    assert nodes["clean[a]"]["status"] == "ran"
    assert nodes["clean[a]"]["reason"] == "params: repeat 1 -> 3"
    assert nodes["words"]["status"] == "cached"
    assert record["counts"] == {"ran": 7, "cached": 5, "failed": 0, "skipped": 0}


def test_status_and_explain(visemesh, toy_session):
    code, out, _ = visemesh("status", str(toy_session))
    assert code == 0 and "capture[a]        missing" in out
    visemesh("run", str(toy_session))
    code, out, _ = visemesh("status", str(toy_session), "--set", "clean.repeat=2")
    assert "clean[a]          stale" in out and "params: repeat 1 -> 2" in out
    assert "fit[a]            stale    -         waits on clean[a]" in out
    code, out, _ = visemesh("explain", str(toy_session), "words", "--set", "words.repeat=5")
    assert '"repeat": 5' in out and "since last run: params: repeat 2 -> 5" in out


def test_clean_removes_this_sessions_entries(visemesh, toy_session):
    visemesh("run", str(toy_session))
    visemesh("run", str(toy_session), "--set", "clean.repeat=2")
    code, out, _ = visemesh("clean", str(toy_session), "--keep-latest")
    assert code == 0 and "removed 7 cache entries" in out
    code, out, _ = visemesh("run", str(toy_session), "--set", "clean.repeat=2")
    assert code == 0 and ran(out) == set()
    code, out, err = visemesh("clean", str(toy_session))
    # The toy's capture keeps no file of what it read: its entries are the only copy.
    assert "removed 9 cache entries" in out
    assert "kept 3 cache entries that hold captures found nowhere else" in err
    assert not (visemesh.workspace / "out" / "toy").exists()
    code, out, err = visemesh("clean", str(toy_session), "--discard-captures")
    assert code == 0 and "removed 3 cache entries" in out and not err


def toy_command(workspace: Path, session: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "pipeline",
        "--workspace",
        str(workspace),
        "--pipeline",
        TOY,
        "run",
        str(session),
        *extra,
    ]


def toy_env(marker: Path | None = None) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if marker:
        env["TOY_MARKER"] = str(marker)
    return env


def wait_for(path: Path, timeout_s: float = 30) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def test_sigkill_mid_stage_then_rerun_equals_an_uninterrupted_run(tmp_path, toy_session):
    killed_ws, clean_ws, marker = tmp_path / "killed", tmp_path / "clean", tmp_path / "marker"
    slow = ("--set", "clean.sleep_s=1.0")
    proc = subprocess.Popen(
        toy_command(killed_ws, toy_session, *slow),
        env=toy_env(marker),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    wait_for(marker)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # The stage was writing its output when it died: nothing of it may be in the cache.
    assert not (killed_ws / "cache" / "clean").exists() or not any(
        (killed_ws / "cache" / "clean").iterdir()
    )
    assert any((killed_ws / "tmp").iterdir())
    rerun = subprocess.run(
        toy_command(killed_ws, toy_session, *slow), env=toy_env(), capture_output=True, text=True
    )
    assert rerun.returncode == 0, rerun.stderr
    assert not any((killed_ws / "tmp").iterdir())
    fresh = subprocess.run(
        toy_command(clean_ws, toy_session, *slow), env=toy_env(), capture_output=True, text=True
    )
    assert fresh.returncode == 0, fresh.stderr
    assert tree_digest(killed_ws / "out" / "toy") == tree_digest(clean_ws / "out" / "toy")
    assert tree_digest(killed_ws / "cache") == tree_digest(clean_ws / "cache")


def test_two_concurrent_runs_one_fails_clearly_or_waits(tmp_path, toy_session, visemesh):
    marker = tmp_path / "marker"
    holder = subprocess.Popen(
        toy_command(visemesh.workspace, toy_session, "--set", "clean.sleep_s=1.5"),
        env=toy_env(marker),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    wait_for(marker)
    code, out, err = visemesh("run", str(toy_session), "--set", "clean.sleep_s=1.5")
    assert code == 1
    assert f"another visemesh run (pid {holder.pid}) holds the workspace" in err
    code, out, err = visemesh("run", str(toy_session), "--set", "clean.sleep_s=1.5", "--wait", "60")
    assert holder.wait() == 0
    assert code == 0 and ran(out) == set()  # it waited, then found everything done
    assert all(
        json.loads(p.read_text())["counts"]["failed"] == 0
        for p in (visemesh.workspace / "runs").glob("*.json")
    )


@pytest.mark.slow
def test_same_bytes_on_every_scheduler(tmp_path, toy_session, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # cluster workers import the toy pipeline
    from pipeline.cli import main

    digests = {}
    for scheduler in ("sync", "threads", "processes", "local-cluster"):
        workspace = tmp_path / scheduler
        assert (
            main(
                [
                    "--workspace",
                    str(workspace),
                    "--pipeline",
                    TOY,
                    "run",
                    str(toy_session),
                    "--scheduler",
                    scheduler,
                    "-j",
                    "2",
                ]
            )
            == 0
        )
        digests[scheduler] = (
            tree_digest(workspace / "out" / "toy"),
            tree_digest(workspace / "cache"),
        )
    assert all(d == digests["sync"] for d in digests.values())


@pytest.mark.slow
def test_tcp_scheduler_address(tmp_path, toy_session):
    distributed = pytest.importorskip("distributed")
    from pipeline.cli import main

    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, protocol="tcp", dashboard_address=None
    ) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://")
        code = main(
            [
                "--workspace",
                str(tmp_path / "ws"),
                "--pipeline",
                TOY,
                "run",
                str(toy_session),
                "--scheduler",
                address,
            ]
        )
    assert code == 0
    reference = tmp_path / "ref"
    assert (
        main(
            [
                "--workspace",
                str(reference),
                "--pipeline",
                TOY,
                "run",
                str(toy_session),
                "--scheduler",
                "sync",
            ]
        )
        == 0
    )
    assert tree_digest(tmp_path / "ws" / "out" / "toy") == tree_digest(reference / "out" / "toy")


def test_unreachable_tcp_scheduler_is_bad_input(visemesh, toy_session):
    code, out, err = visemesh("run", str(toy_session), "--scheduler", "tcp://127.0.0.1:9")
    assert code == 2 and "no dask scheduler answers there" in err
