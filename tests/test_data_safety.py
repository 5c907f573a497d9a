"""Data safety as behaviour: captures live in the session folder, the cache never serves a
stale or misnamed entry, out/ is what .published.json says, faults are one clean line.

Every test runs a toy pipeline (tests/toy_pipeline.py) through the real CLI; PIPELINE_TAKES's
capture takes its scans from a "device" (a text file) as the range finder does.
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
from contextlib import contextmanager
from pathlib import Path

import pytest

from pipeline.cache import Cache, digest_output
from pipeline.workspace import Workspace, fault_message
from tests.pipeline.test_engine import ran, statuses

TAKES = "tests.toy_pipeline:PIPELINE_TAKES"


@pytest.fixture
def device(tmp_path: Path) -> Path:
    path = tmp_path / "device.txt"
    path.write_text("first light\n")
    return path


@pytest.fixture
def take_session(toy_session: Path, device: Path) -> Path:
    toml = toy_session / "session.toml"
    toml.write_text(toml.read_text() + f'[text]\nport = "{device}"\n')
    return toy_session


def published_matches_files(out: Path) -> None:
    """out/ holds exactly what .published.json says, with those digests."""
    record = json.loads((out / ".published.json").read_text())
    files = {
        p.relative_to(out).as_posix()
        for p in out.rglob("*")
        if p.is_file() and p.name != ".published.json"
    }
    # A recorded folder ("pages/") stands for every file in it.
    covered = {
        f for f in files for rel in record if f == rel or (rel.endswith("/") and f.startswith(rel))
    }
    assert record and covered == files
    for rel, digest in record.items():
        assert digest_output(out / rel.rstrip("/"))[0] == digest, rel


@contextmanager
def shout_runs(run):
    """The toy's shout stage runs ``run(ctx, params, original)`` for the block's duration."""
    import tests.toy_pipeline as toy

    original = toy.SHOUT.run
    object.__setattr__(toy.SHOUT, "run", lambda ctx, params: run(ctx, params, original))
    try:
        yield
    finally:
        object.__setattr__(toy.SHOUT, "run", original)


def test_a_take_is_written_into_the_session_before_anything_uses_it(visemesh, take_session):
    code, out, _ = visemesh("run", str(take_session), pipeline=TAKES)
    assert code == 0 and "took a from device.txt; written to scans/a.txt" in out
    assert (take_session / "scans" / "a.txt").read_text() == "first light a\n"
    assert json.loads((take_session / "scans" / "b.take.json").read_text()) == {
        "device": "device.txt"
    }
    # The session folder holds no temporary file of the takes.
    assert sorted(p.name for p in (take_session / "scans").iterdir()) == [
        "a.take.json",
        "a.txt",
        "b.take.json",
        "b.txt",
        "c.take.json",
        "c.txt",
    ]


def test_a_moved_session_reuses_its_takes_and_cache_without_the_device(
    visemesh, take_session, device, tmp_path
):
    visemesh("run", str(take_session), pipeline=TAKES)
    device.unlink()
    moved = tmp_path / "elsewhere" / "toy"
    shutil.copytree(take_session, moved)
    code, out, _ = visemesh("run", str(moved), pipeline=TAKES)
    assert code == 0 and set(statuses(out).values()) == {"cached"}


def test_recapture_keeps_the_earlier_take_and_serves_the_new_one(visemesh, take_session, device):
    visemesh("run", str(take_session), pipeline=TAKES)
    device.write_text("second light\n")
    code, out, _ = visemesh("run", str(take_session), "--recapture", pipeline=TAKES)
    assert code == 0 and "earlier take kept as scans/takes/a.take1.txt" in out
    scans = take_session / "scans"
    assert (scans / "a.txt").read_text() == "second light a\n"
    assert (scans / "takes" / "a.take1.txt").read_text() == "first light a\n"
    assert (scans / "takes" / "a.take1.take.json").is_file()
    assert {"clean[a]", "fit[a]", "summary"} <= ran(out)
    published = visemesh.workspace / "out" / "toy"
    assert (published / "fits" / "a.txt").read_text().startswith("SECOND LIGHT A")
    published_matches_files(published)
    # A second recapture keeps the second take as take 2; the next run serves the third.
    device.write_text("third light\n")
    visemesh("run", str(take_session), "--recapture", pipeline=TAKES)
    assert (scans / "takes" / "a.take2.txt").read_text() == "second light a\n"
    code, out, _ = visemesh("run", str(take_session), pipeline=TAKES)
    assert set(statuses(out).values()) == {"cached"}
    assert (published / "fits" / "a.txt").read_text().startswith("THIRD LIGHT A")


def test_recapture_of_the_same_take_keeps_nothing_and_reruns_nothing(visemesh, take_session):
    visemesh("run", str(take_session), pipeline=TAKES)
    code, out, _ = visemesh("run", str(take_session), "--recapture", pipeline=TAKES)
    assert code == 0 and "the device gave the same scan as the earlier take" in out
    assert not (take_session / "scans" / "takes").exists()
    assert ran(out) == set()


def test_a_device_that_fails_writes_nothing_into_the_session(visemesh, take_session, device):
    device.unlink()
    code, _, err = visemesh("run", str(take_session), "--only", "capture", pipeline=TAKES)
    assert code == 1 and "nothing answers" in err
    assert not (take_session / "scans").exists() or not any((take_session / "scans").iterdir())


def test_takes_kept_only_in_the_cache_come_back_into_the_session(visemesh, toy_session):
    """A workspace from before takes were kept in the session folder: its captures are
    entries keyed by the session. The first run recovers them into scans/, without the
    device, and everything downstream stays cached."""
    visemesh("run", str(toy_session))  # PIPELINE: takes in the cache only
    code, out, _ = visemesh("run", str(toy_session), pipeline=TAKES)
    assert code == 0 and "recovered the take kept only in the cache" in out
    assert (toy_session / "scans" / "b.txt").read_text() == "scan of b\n"
    assert ran(out) == {"capture[a]", "capture[b]", "capture[c]"}


def test_clean_leaves_the_takes_in_the_session(visemesh, take_session):
    visemesh("run", str(take_session), pipeline=TAKES)
    code, out, err = visemesh("clean", str(take_session), pipeline=TAKES)
    assert code == 0 and "removed 12 cache entries" in out and "captures" not in err
    assert (take_session / "scans" / "a.txt").read_text() == "first light a\n"
    assert not (visemesh.workspace / "out" / "toy").exists()


def test_clean_removes_only_what_was_published(visemesh, toy_session):
    visemesh("run", str(toy_session))
    out = visemesh.workspace / "out" / "toy"
    (out / "notes.txt").write_text("the user's own file\n")
    visemesh("clean", str(toy_session), "--discard-captures")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_a_run_repairs_what_was_deleted_or_changed_in_out(visemesh, toy_session):
    visemesh("run", str(toy_session))
    out = visemesh.workspace / "out" / "toy"
    (out / "pages" / "b.txt").unlink()
    (out / "summary.txt").write_text("scribbled over\n")
    (out / "fits" / "a.txt").write_bytes(b"")
    code, out_text, _ = visemesh("run", str(toy_session))
    assert code == 0 and ran(out_text) == set()
    published_matches_files(out)
    assert (out / "pages" / "b.txt").is_file()


def test_a_commit_onto_a_key_with_other_bytes_replaces_the_entry(tmp_path):
    cache = Cache(tmp_path / "cache", tmp_path / "quarantine")
    material = {"stage": "toy", "n": 1}
    from pipeline.cache import key_of

    key = key_of(material)
    for text in ("old\n", "new\n"):
        tmp = tmp_path / f"tmp-{text.strip()}"
        tmp.mkdir()
        (tmp / "out.txt").write_text(text)
        entry = cache.commit(tmp, "toy", key, material, {"out": "out.txt"})
    assert entry.replaced
    assert entry.output_path("out").read_text() == "new\n"
    assert entry.digest("out") == hashlib.sha256(b"new\n").hexdigest()
    assert cache.lookup("toy", key).digest("out") == entry.digest("out")
    assert len(list((tmp_path / "quarantine").iterdir())) == 1


def test_a_commit_of_the_same_bytes_keeps_the_entry(tmp_path):
    cache = Cache(tmp_path / "cache", tmp_path / "quarantine")
    from pipeline.cache import key_of

    material = {"stage": "toy"}
    for n in range(2):
        tmp = tmp_path / f"tmp{n}"
        tmp.mkdir()
        (tmp / "out.txt").write_text("same\n")
        entry = cache.commit(tmp, "toy", key_of(material), material, {"out": "out.txt"})
    assert not entry.replaced and not (tmp_path / "quarantine").exists()


def test_forcing_a_stage_that_gives_other_bytes_publishes_the_files_digests(
    visemesh, toy_session, monkeypatch
):
    visemesh("run", str(toy_session))

    def shout_differently(ctx, params, original):
        original(ctx, params)
        ctx.output("shout").write_text("ANOTHER TAKE\n")

    with shout_runs(shout_differently):
        code, out, _ = visemesh("run", str(toy_session), "--force", "shout")
    assert code == 0 and "replaced" in out
    published = visemesh.workspace / "out" / "toy"
    assert (published / "shout.txt").read_text() == "ANOTHER TAKE\n"
    published_matches_files(published)


def test_warnings_are_kept_with_the_entry_and_strict_makes_them_errors(visemesh, toy_session):
    def shout_with_a_fallback(ctx, params, original):
        original(ctx, params)
        ctx.warn("shouted without a megaphone")

    with shout_runs(shout_with_a_fallback):
        code, out, err = visemesh("run", str(toy_session))
    assert code == 0
    assert "visemesh: warning: shout: shouted without a megaphone" in err
    assert "1 warning" in out
    # Cached, the warning is still said: by run, status and explain.
    code, out, err = visemesh("run", str(toy_session))
    assert "shouted without a megaphone" in err
    code, out, _ = visemesh("status", str(toy_session))
    assert "warning: shouted without a megaphone" in out
    code, out, _ = visemesh("explain", str(toy_session), "shout")
    assert "warning: shouted without a megaphone" in out
    code, out, err = visemesh("run", str(toy_session), "--strict")
    assert code == 2 and statuses(out)["shout"] == "failed" and "--strict" in err
    assert not (visemesh.workspace / "out" / "toy" / "shout.txt").exists()


@pytest.mark.parametrize(
    "number, words",
    [
        (errno.ENOSPC, "no space left on the device"),
        (errno.EROFS, "read-only file system"),
        (errno.EACCES, "permission denied"),
    ],
)
def test_a_workspace_fault_is_one_line_with_the_path_and_free_space(tmp_path, number, words):
    message = fault_message(OSError(number, "os text", str(tmp_path / "x.exr")))
    assert message.startswith(f"{tmp_path / 'x.exr'}: {words} (")
    assert "MB free" in message and "\n" not in message
    assert fault_message(OSError(errno.ENOENT, "gone", "x")) is None


def test_a_read_only_workspace_is_refused_in_one_line(visemesh, toy_session, monkeypatch):
    # As root no folder is read-only to us: the kernel's answer is played instead.
    import os

    real_open = os.open

    def read_only(path, *args, **kwargs):
        if str(path).endswith(".lock"):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", read_only)
    code, _, err = visemesh("run", str(toy_session))
    monkeypatch.undo()
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert ".lock: read-only file system (" in err and "--workspace DIR" in err


def test_a_full_disk_during_a_stage_is_said_once_with_a_run_record(
    visemesh, toy_session, monkeypatch
):
    def shout_onto_a_full_disk(ctx, params, original):
        raise OSError(errno.ENOSPC, "No space left on device", str(ctx.output("shout")))

    with shout_runs(shout_onto_a_full_disk):
        code, out, err = visemesh("run", str(toy_session))
    assert code == 1
    lines = [line for line in err.splitlines() if line.startswith("visemesh: error:")]
    assert len(lines) == 1 and "no space left on the device" in lines[0] and "MB free" in lines[0]
    record = json.loads(sorted((visemesh.workspace / "runs").glob("*.json"))[-1].read_text())
    failed = [n for n in record["nodes"] if n["status"] == "failed"]
    assert [n["label"] for n in failed] == ["shout"] and "no space" in failed[0]["error"]
    out_dir = visemesh.workspace / "out" / "toy"
    assert not list(out_dir.rglob("*.tmp")) and not (out_dir / "shout.txt").exists()


def test_session_paths_stay_inside_the_session_folder(visemesh, toy_session, tmp_path):
    outside = tmp_path / "outside.txt"
    outside.write_text("not the session's\n")
    (toy_session / "words.txt").unlink()
    (toy_session / "words.txt").symlink_to(outside)
    code, _, err = visemesh("run", str(toy_session))
    assert code == 2 and "lies outside the session folder" in err
    assert not (visemesh.workspace / "cache").exists() or not any(
        (visemesh.workspace / "cache").rglob("manifest.json")
    )


@pytest.mark.parametrize("name", ["..", "/some/folder", "a/b", ".hidden", "tab\there"])
def test_a_session_name_is_one_safe_folder_name(visemesh, toy_session, name):
    (toy_session / "session.toml").write_text(
        f'[session]\nname = {json.dumps(name)}\nletters = ["a"]\n'
    )
    code, _, err = visemesh("run", str(toy_session))
    assert code == 2 and "[session] name" in err and len(err.strip().splitlines()) == 1
    assert not (visemesh.workspace / "out").exists() or not any(
        (visemesh.workspace / "out").iterdir()
    )


def test_an_item_name_is_one_safe_file_name(visemesh, toy_session):
    (toy_session / "session.toml").write_text(
        '[session]\nname = "toy"\nletters = ["a", "../../escape"]\n'
    )
    code, _, err = visemesh("run", str(toy_session))
    assert code == 2 and "'../../escape' holds a path separator" in err


def test_workspace_state_files_survive_a_failed_write(tmp_path, monkeypatch):
    workspace = Workspace(tmp_path / "ws")
    workspace.create()
    import pipeline.workspace as ws

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ws.os, "replace", full)
    with pytest.raises(OSError):
        workspace.save_state(tmp_path / "session", {"nodes": {}})
    assert not list((tmp_path / "ws").rglob("*.tmp"))


def test_an_edited_inventory_reruns_the_timeline_from_the_session_folder(
    visemesh, tmp_path, monkeypatch
):
    """The inventory's bytes are in timeline's key, and its path is the session folder's
    whatever the current directory."""
    from tests import bad_input_cases as bic

    session = tmp_path / "speaking"
    session.mkdir()
    bic.write_wav(session / "speech.wav", bic.speech_samples())
    bic.write_labels(session / "speech.TextGrid")
    inventory = session / "visemes.toml"
    everything_aa = 'visemes = ["sil", "aa"]\nneutral = "sil"\n\n[phonemes]\naa = [{}]\n'
    from visemesh.speech.phonemes import PHONES

    rest = [p for p in PHONES if p != "sil"]
    inventory.write_text(everything_aa.format(", ".join(f'"{p}"' for p in rest)))
    (session / "session.toml").write_text(
        '[session]\nvisemes = "visemes.toml"\n[speech]\naudio = "speech.wav"\n'
        'labels = "speech.TextGrid"\n'
    )
    monkeypatch.chdir(tmp_path)  # not the session folder
    code, out, err = visemesh("run", str(session), "--only", "timeline", pipeline="stages:PIPELINE")
    assert code == 0, err
    weights = visemesh.workspace / "out" / "speaking" / "timeline.json"
    first = weights.read_bytes()
    # M now maps to the neutral: the lips close on it no more.
    inventory.write_text(
        everything_aa.format(", ".join(f'"{p}"' for p in rest if p != "M")) + 'sil = ["sil", "M"]\n'
    )
    code, out, err = visemesh("run", str(session), "--only", "timeline", pipeline="stages:PIPELINE")
    assert code == 0, err
    assert statuses(out)["timeline"] == "ran" and statuses(out)["segment"] == "cached"
    assert weights.read_bytes() != first
