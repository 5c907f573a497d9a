"""The workspace folder: cache/, tmp/, quarantine/, runs/, state/, out/ and the lock.

One run at a time holds the lock (fcntl.flock on workspace/.lock, released by the OS if the
process dies); a second run fails at once with the holder's pid, or waits with ``--wait``.
state/<session>.json remembers, per node, the key material of its last entry for that session,
so that status and re-runs can say *why* something is stale. Publishing copies what users open
into out/<session name>/ with atomic replaces, and removes what a failed stage left there from
an earlier run, so out/ never shows an old result as the current one.
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .cache import Cache
from .errors import InputError, WorkspaceBusy


class Workspace:
    def __init__(self, root: Path) -> None:
        self.root = Path(root).absolute()
        self.cache = Cache(self.root / "cache", self.root / "quarantine")

    @property
    def tmp(self) -> Path:
        return self.root / "tmp"

    @property
    def runs(self) -> Path:
        return self.root / "runs"

    def out(self, session_name: str) -> Path:
        return self.root / "out" / session_name

    def create(self) -> None:
        try:
            for sub in ("cache", "tmp", "runs", "state", "out"):
                (self.root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{self.root}: cannot create the workspace ({exc.strerror}); "
                             f"pass --workspace DIR with a writable folder") from None

    @contextmanager
    def locked(self, wait_s: float = 0.0) -> Iterator[None]:
        """Hold the workspace lock; clear tmp/ left by runs that died (no one else is running)."""
        self.create()
        fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + wait_s
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as exc:
                    if exc.errno not in (errno.EAGAIN, errno.EACCES):
                        raise
                    if time.monotonic() >= deadline:
                        holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
                        raise WorkspaceBusy(
                            f"{self.root}: another visemesh run (pid {holder}) holds the workspace; "
                            f"wait for it, pass --wait SECONDS, or use another --workspace") from None
                    time.sleep(0.1)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp.mkdir(parents=True, exist_ok=True)
            yield
        finally:
            os.close(fd)   # closing releases the flock

    # -- per-session memory of the last key of each node ------------------------------------

    def state_path(self, session_folder: Path) -> Path:
        tag = hashlib.sha256(str(session_folder).encode()).hexdigest()[:16]
        return self.root / "state" / f"{session_folder.name}-{tag}.json"

    def load_state(self, session_folder: Path) -> dict[str, Any]:
        try:
            return json.loads(self.state_path(session_folder).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {"session": str(session_folder), "nodes": {}, "history": {}}

    def save_state(self, session_folder: Path, state: Mapping[str, Any]) -> None:
        write_atomic(self.state_path(session_folder),
                     json.dumps(state, sort_keys=True, indent=1).encode())

    def all_states(self) -> list[dict[str, Any]]:
        states = []
        for path in sorted((self.root / "state").glob("*.json")):
            try:
                states.append(json.loads(path.read_text(encoding="utf-8")))
            except (OSError, ValueError):
                continue
        return states

    def write_run(self, run_id: str, record: Mapping[str, Any]) -> Path:
        path = self.runs / f"{run_id}.json"
        write_atomic(path, (json.dumps(record, sort_keys=True, indent=2) + "\n").encode())
        return path

    # -- publishing -------------------------------------------------------------------------

    def publish(self, session_name: str, files: Mapping[str, tuple[Path, str]],
                withdrawn: list[str]) -> None:
        """Copy ``files`` (published path -> (source, sha256)) into out/<session>/; remove the
        ``withdrawn`` paths. Unchanged files (same digest as last published) are not copied."""
        out = self.out(session_name)
        out.mkdir(parents=True, exist_ok=True)
        record_path = out / ".published.json"
        try:
            record = json.loads(record_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            record = {}
        for rel in withdrawn:
            remove(out / rel.rstrip("/"))
            record.pop(rel, None)
        for rel, (source, digest) in sorted(files.items()):
            target = out / rel.rstrip("/")
            if record.get(rel) == digest and target.exists():
                continue
            if source.is_dir():
                sync_folder(source, target)
            else:
                copy_atomic(source, target)
            record[rel] = digest
        write_atomic(record_path, json.dumps(record, sort_keys=True, indent=1).encode())


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def copy_atomic(source: Path, target: Path) -> None:
    if target.is_dir():
        shutil.rmtree(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)


def sync_folder(source: Path, target: Path) -> None:
    """Make ``target`` hold exactly ``source``'s files; each file replaced atomically."""
    if target.is_file():
        target.unlink()
    wanted = {p.relative_to(source) for p in source.rglob("*") if p.is_file()}
    if target.exists():
        for p in sorted(target.rglob("*"), reverse=True):
            if p.is_file() and p.relative_to(target) not in wanted:
                p.unlink()
    for rel in sorted(wanted):
        src, dst = source / rel, target / rel
        if dst.is_file() and dst.stat().st_size == src.stat().st_size and files_equal(src, dst):
            continue
        copy_atomic(src, dst)


def files_equal(a: Path, b: Path) -> bool:
    with open(a, "rb") as fa, open(b, "rb") as fb:
        while True:
            ca, cb = fa.read(1 << 20), fb.read(1 << 20)
            if ca != cb:
                return False
            if not ca:
                return True


def remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
