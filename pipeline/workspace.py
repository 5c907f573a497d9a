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

from .cache import Cache, digest_output
from .errors import WorkspaceBusy, WorkspaceFault

# What the kernel says when the workspace cannot be written, and what to do about it.
FAULTS = {
    errno.ENOSPC: (
        "no space left on the device",
        "free some space or pass --workspace DIR on another disk",
    ),
    errno.EDQUOT: ("disk quota exceeded", "free some space or pass --workspace DIR elsewhere"),
    errno.EROFS: ("read-only file system", "pass --workspace DIR with a writable folder"),
    errno.EACCES: ("permission denied", "make it writable for this user or pass --workspace DIR"),
    errno.EPERM: (
        "operation not permitted",
        "make it writable for this user or pass --workspace DIR",
    ),
}
# A stage that fails with less than this free has most likely failed for want of space.
LOW_SPACE_BYTES = 4 << 20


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
            raise WorkspaceFault(
                fault_message(exc)
                or f"{self.root}: cannot create the "
                f"workspace ({exc.strerror}); pass --workspace DIR with a "
                f"writable folder"
            ) from None

    @contextmanager
    def locked(self, wait_s: float = 0.0) -> Iterator[None]:
        """Hold the workspace lock; clear tmp/ left by runs that died (no one else is running)."""
        self.create()
        try:
            fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise WorkspaceFault(fault_message(exc) or str(exc)) from None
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
                            f"wait for it, pass --wait SECONDS, or use another --workspace"
                        ) from None
                    time.sleep(0.1)
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                shutil.rmtree(self.tmp, ignore_errors=True)
                self.tmp.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise WorkspaceFault(fault_message(exc) or str(exc)) from None
            yield
        finally:
            os.close(fd)  # closing releases the flock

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
        write_atomic(
            self.state_path(session_folder), json.dumps(state, sort_keys=True, indent=1).encode()
        )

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

    def publish(
        self, session_name: str, files: Mapping[str, tuple[Path, str]], withdrawn: list[str]
    ) -> None:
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
        try:
            for rel, (source, digest) in sorted(files.items()):
                target = out / rel.rstrip("/")
                # The record is what was written, not what is there now: a file deleted or
                # changed in out/ since is put back.
                if (
                    record.get(rel) == digest
                    and target.exists()
                    and digest_output(target)[0] == digest
                ):
                    continue
                if source.is_dir():
                    sync_folder(source, target)
                else:
                    copy_atomic(source, target)
                record[rel] = digest
        finally:
            write_atomic(record_path, json.dumps(record, sort_keys=True, indent=1).encode())

    def published(self, session_name: str) -> dict[str, str]:
        """What out/<session>/.published.json says was published: path -> sha256."""
        try:
            record = json.loads((self.out(session_name) / ".published.json").read_text("utf-8"))
        except (OSError, ValueError):
            return {}
        return record if isinstance(record, dict) else {}

    def unpublish(self, session_name: str) -> int:
        """Remove what out/<session>/.published.json names, the record, and the folders left
        empty; nothing else there (a file the user put beside them stays). Returns the number
        of paths removed."""
        out = self.out(session_name)
        removed = 0
        for rel in sorted(self.published(session_name)):
            target = out / rel.rstrip("/")
            if target.resolve().is_relative_to(out.resolve()) and target.exists():
                remove(target)
                removed += 1
        (out / ".published.json").unlink(missing_ok=True)
        if out.is_dir():
            for folder in sorted((p for p in out.rglob("*") if p.is_dir()), reverse=True):
                if not any(folder.iterdir()):
                    folder.rmdir()
            if not any(out.iterdir()):
                out.rmdir()
        return removed


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def copy_atomic(source: Path, target: Path) -> None:
    if target.is_dir():
        shutil.rmtree(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        shutil.copyfile(source, tmp)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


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


def fault_message(exc: OSError) -> str | None:
    """One line for an OSError that means the workspace cannot be written (disk full,
    read-only, permission denied): the path, the free space there and the fix; None for any
    other error."""
    if exc.errno not in FAULTS:
        return None
    what, fix = FAULTS[exc.errno]
    path = exc.filename or ""
    return f"{path}: {what} ({free_space(Path(path) if path else Path.cwd())}); {fix}"


def free_space(path: Path) -> str:
    """ "12.3 MB free" on the file system holding ``path`` (or its nearest existing parent)."""
    probe = Path(path).absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        return f"{shutil.disk_usage(probe).free / 1e6:.1f} MB free"
    except OSError:
        return "free space unknown"


def space_problem(root: Path) -> str | None:
    """The disk-full line for a stage that failed with the workspace's disk all but full (a
    library that cannot write says only "cannot write x.exr"); None when there is room."""
    try:
        free = shutil.disk_usage(root).free
    except OSError:
        return None
    if free >= LOW_SPACE_BYTES:
        return None
    what, fix = FAULTS[errno.ENOSPC]
    return f"{root}: {what} ({free / 1e6:.1f} MB free); {fix}"
