"""Acquisition: a source stage takes its files from the world (a device) into the session folder,
atomically (temporary names, flushed, renamed into place), keeping an earlier take that differs
under takes/, and keys them like any session file.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .cache import digest_file
from .errors import StageFailed
from .loader import load_pipeline
from .params import make_params
from .workspace import files_equal


def acquire_files(spec: dict[str, Any]) -> str:
    """Take a source's files from the world into the session folder, then key them like any
    session file: written under temporary names beside their targets, flushed, and renamed
    into place, the scan itself last, so that a kill leaves the session as it was or with the
    new take whole. An earlier take that differs is kept (`keep_earlier`). Updates the spec's
    inputs with the files' digests; returns what happened, in words."""
    stage = load_pipeline(spec["pipeline"]).stage(spec["stage"])
    params = make_params(stage.name, stage.params, spec["params"])
    targets = {name: Path(path) for name, path in spec["acquire"].items()}
    tag = f"{os.getpid()}-{time.monotonic_ns()}"
    temps = {name: path.with_name(f".{path.name}.{tag}.tmp") for name, path in targets.items()}
    values = {**spec["settings"], **spec["unkeyed"]}
    try:
        for path in targets.values():
            path.parent.mkdir(parents=True, exist_ok=True)
            remove_stale_temps(path)
        if spec.get("recover"):
            summary = stage.recover({n: Path(p) for n, p in spec["recover"].items()}, temps)
        else:
            summary = stage.acquire(temps, values.__getitem__, params, spec["item"])
        primary = stage.acquires[0]
        for name, temp in temps.items():
            if not temp.is_file():
                raise StageFailed(f"acquire wrote no {name!r} ({targets[name].name})")
            fsync_file(temp)
        kept = keep_earlier(targets, temps, primary)
        for name in sorted(temps, key=lambda n: n == primary):
            os.replace(temps[name], targets[name])
        for folder in {path.parent for path in targets.values()}:
            fsync_file(folder)
    finally:
        for temp in temps.values():
            temp.unlink(missing_ok=True)
    for name, path in targets.items():
        spec["inputs"][name] = {"file": str(path), "sha256": digest_file(path)}
    where = (
        os.path.relpath(targets[primary], spec["session"])
        if spec["session"]
        else targets[primary].name
    )
    return f"{summary}; written to {where}" + (f"; {kept}" if kept else "")


def remove_stale_temps(target: Path) -> None:
    """Remove the temporary files an acquisition killed before its rename left beside
    ``target`` (their writer, named in the file name, is gone)."""
    for temp in target.parent.glob(f".{glob_escape(target.name)}.*-*.tmp"):
        pid = temp.name[len(target.name) + 2 :].split("-", 1)[0]
        if pid.isdigit() and not process_alive(int(pid)):
            temp.unlink(missing_ok=True)


def glob_escape(name: str) -> str:
    import glob

    return glob.escape(name)


def process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


TAKES = "takes"


def keep_earlier(targets: Mapping[str, Path], temps: Mapping[str, Path], primary: str) -> str:
    """Before a new take replaces an earlier one, hard-link the earlier files into takes/
    beside them as <name>.take<n>.<ext> (the first n free for all of them); an identical
    take keeps nothing. Returns what was kept, in words, or ""."""
    earlier = targets[primary]
    if not earlier.is_file():
        return ""
    if files_equal(earlier, temps[primary]):
        return "the device gave the same scan as the earlier take"
    folder = earlier.parent / TAKES

    def kept_name(path: Path, n: int) -> Path:
        stem, dot, rest = path.name.partition(".")
        return folder / f"{stem}.take{n}{dot}{rest}"

    n = 1
    while any(kept_name(p, n).exists() for p in targets.values()):
        n += 1
    folder.mkdir(exist_ok=True)
    for path in targets.values():
        if path.is_file():
            try:
                os.link(path, kept_name(path, n))
            except OSError:  # a file system without hard links: a copy, flushed
                import shutil

                shutil.copy2(path, kept_name(path, n))
                fsync_file(kept_name(path, n))
    fsync_file(folder)
    return f"earlier take kept as {os.path.relpath(kept_name(earlier, n), earlier.parent.parent)}"


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
