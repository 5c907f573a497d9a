"""The cache key and entries: golden key, sensitivity, verification, atomic commit."""

from __future__ import annotations

import copy
import hashlib
import json

import pytest

from pipeline.cache import Cache, Corrupt, canonical, digest_output, key_of

MATERIAL = {
    "schema": 1,
    "stage": "fit",
    "version": 3,
    "item": "aa",
    "params": {"iterations": 40, "stiffness": [50.0, 20.0]},
    "settings": {"render.fps": 30},
    "inputs": {"clean_scan": "ab" * 32, "neutral": None},
    "tools": {"pymeshlab": "2025.7"},
}


def test_golden_key():
    # If this changes, every user's cache is invalidated: bump CACHE_SCHEMA on purpose instead.
    assert key_of(MATERIAL) == "dac99585de757b6c918c293a593e9ae6c981323e0df9519997641314682062f1"


def test_key_ignores_dict_order():
    reordered = {k: MATERIAL[k] for k in reversed(list(MATERIAL))}
    reordered["params"] = {"stiffness": [50.0, 20.0], "iterations": 40}
    assert key_of(reordered) == key_of(MATERIAL)
    assert canonical(reordered) == canonical(MATERIAL)


@pytest.mark.parametrize(
    "path, value",
    [
        (("version",), 4),
        (("item",), "oh"),
        (("params", "iterations"), 41),
        (("settings", "render.fps"), 25),
        (("inputs", "clean_scan"), "cd" * 32),
        (("inputs", "neutral"), "ef" * 32),
        (("tools", "pymeshlab"), "2025.8"),
        (("schema",), 2),
    ],
)
def test_key_changes_with_each_relevant_input(path, value):
    changed = copy.deepcopy(MATERIAL)
    target = changed
    for part in path[:-1]:
        target = target[part]
    target[path[-1]] = value
    assert key_of(changed) != key_of(MATERIAL)


def test_folder_digest_depends_on_contents_only(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for folder, order in ((a, ["x", "y"]), (b, ["y", "x"])):
        folder.mkdir()
        for name in order:
            (folder / f"{name}.txt").write_text(name)
    assert digest_output(a) == digest_output(b)
    (b / "x.txt").write_text("X")
    assert digest_output(a) != digest_output(b)


def make_entry(tmp_path):
    cache = Cache(tmp_path / "cache", tmp_path / "quarantine")
    tmp = tmp_path / "tmp" / "work"
    (tmp / "frames").mkdir(parents=True)
    (tmp / "out.bin").write_bytes(b"\x00" * 1000)
    (tmp / "frames" / "0.png").write_bytes(b"png")
    key = key_of(MATERIAL)
    entry = cache.commit(tmp, "fit", key, MATERIAL, {"data": "out.bin", "frames": "frames/"})
    return cache, key, entry


def test_commit_renames_into_place_and_records_digests(tmp_path):
    cache, key, entry = make_entry(tmp_path)
    assert entry.path == tmp_path / "cache" / "fit" / key
    assert not (tmp_path / "tmp" / "work").exists()
    manifest = json.loads((entry.path / "manifest.json").read_text())
    assert manifest["material"] == MATERIAL
    assert manifest["outputs"]["data"]["bytes"] == 1000
    assert cache.lookup("fit", key).digest("data") == hashlib.sha256(b"\x00" * 1000).hexdigest()


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete", "manifest"])
def test_corrupt_entry_is_detected_and_quarantined(tmp_path, damage):
    cache, key, entry = make_entry(tmp_path)
    target = entry.path / "out.bin"
    if damage == "truncate":
        target.write_bytes(b"\x00" * 10)
    elif damage == "flip":
        target.write_bytes(b"\x00" * 999 + b"\x01")
    elif damage == "delete":
        (entry.path / "frames" / "0.png").unlink()
    else:
        (entry.path / "manifest.json").write_text("{")
    with pytest.raises(Corrupt, match="quarantine"):
        cache.lookup("fit", key)
    assert not entry.path.exists()
    assert len(list((tmp_path / "quarantine").iterdir())) == 1
    assert cache.lookup("fit", key) is None
