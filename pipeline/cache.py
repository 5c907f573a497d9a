"""The content-addressed cache: workspace/cache/<stage>/<key>/ holds a stage's outputs and its
manifest.json.

Key = SHA-256 of the canonical JSON (sorted keys, no spaces) of the key material: cache schema,
stage, VERSION, item, params, settings, digests of the input files, external tool versions.
manifest.json stores that material and the SHA-256 and size of every output; an entry is
trusted only after every output is re-hashed and matches (`verify`). A corrupt entry is moved to
workspace/quarantine/ and recomputed. Entries are written in workspace/tmp/ and renamed into place,
so a crash or a kill never leaves a half-written entry under cache/.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CACHE_SCHEMA = 1
MANIFEST = "manifest.json"
CHUNK = 1 << 20


def canonical(material: Any) -> bytes:
    return json.dumps(
        material, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


def key_of(material: Mapping[str, Any]) -> str:
    return hashlib.sha256(canonical(material)).hexdigest()


def entry_id(stage: str, key: str) -> str:
    """An entry's name in the workspace's state files, "stage/key": its path under cache/."""
    return f"{stage}/{key}"


def digest_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def digest_output(path: Path) -> tuple[str, int]:
    """(sha256, bytes) of a file, or of a folder: the hash over its files' relative paths and
    digests in sorted order, so a folder's digest depends on its contents only."""
    if path.is_file():
        return digest_file(path), path.stat().st_size
    h = hashlib.sha256()
    total = 0
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        rel = file.relative_to(path).as_posix()
        h.update(f"{rel}\0{digest_file(file)}\n".encode())
        total += file.stat().st_size
    return h.hexdigest(), total


@dataclass(frozen=True)
class Entry:
    """A verified cache entry."""

    path: Path
    key: str
    material: Mapping[str, Any]
    outputs: Mapping[str, Mapping[str, Any]]  # name -> {"file", "sha256", "bytes"}
    warnings: tuple[str, ...] = ()  # what the stage fell back to (ctx.warn)
    replaced: bool = False  # commit found other bytes under the key

    def output_path(self, name: str) -> Path:
        return self.path / self.outputs[name]["file"].rstrip("/")

    def digest(self, name: str) -> str:
        return self.outputs[name]["sha256"]


class Corrupt(Exception):
    """An entry whose files do not match its manifest; the message says what differs."""


class Cache:
    def __init__(self, root: Path, quarantine: Path) -> None:
        self.root = Path(root)
        self.quarantine_root = Path(quarantine)

    def entry_path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def lookup(self, stage: str, key: str) -> Entry | None:
        """The verified entry, None when there is none; raises Corrupt (after moving the entry
        aside) when there is one that does not verify."""
        path = self.entry_path(stage, key)
        if not path.exists():
            return None
        try:
            return self.verify(path, key)
        except Corrupt as exc:
            self.quarantine(path)
            raise Corrupt(f"{exc}; moved to quarantine/") from None

    def peek(self, stage: str, key: str) -> Entry | None:
        """Like `lookup`, but a corrupt entry is only reported (raises Corrupt), not moved."""
        path = self.entry_path(stage, key)
        return self.verify(path, key) if path.exists() else None

    def verify(self, path: Path, key: str) -> Entry:
        try:
            manifest = json.loads((path / MANIFEST).read_text(encoding="utf-8"))
            material, outputs = manifest["material"], manifest["outputs"]
        except (OSError, ValueError, KeyError, TypeError):
            raise Corrupt("manifest.json missing or unreadable") from None
        if key_of(material) != key:
            raise Corrupt("manifest.json does not hash to the entry's key")
        for name, record in sorted(outputs.items()):
            target = path / record["file"].rstrip("/")
            if not target.exists():
                raise Corrupt(f"output {name!r} is missing")
            digest, size = digest_output(target)
            if size != record["bytes"]:
                raise Corrupt(
                    f"output {name!r} is {size} bytes, the manifest says {record['bytes']}"
                )
            if digest != record["sha256"]:
                raise Corrupt(f"output {name!r} does not match its digest")
        warnings = manifest.get("warnings", [])
        return Entry(path, key, material, outputs, tuple(warnings))

    def commit(
        self,
        tmp: Path,
        stage: str,
        key: str,
        material: Mapping[str, Any],
        outputs: Mapping[str, str],
        warnings: list[str] | tuple[str, ...] = (),
    ) -> Entry:
        """Hash the outputs in ``tmp``, write the manifest, rename ``tmp`` into place.

        An entry already under the key (forced re-runs, a recapture, two items with the same
        key material at once) is kept when it verifies and holds the same bytes; otherwise it
        is moved to quarantine/ and replaced, and the returned entry says so (``replaced``).
        Either way the digests returned are those of the files under the key."""
        records = {}
        for name, rel in outputs.items():
            digest, size = digest_output(tmp / rel.rstrip("/"))
            records[name] = {"file": rel, "sha256": digest, "bytes": size}
        manifest = {"key": key, "material": material, "outputs": records}
        if warnings:
            manifest["warnings"] = list(warnings)
        (tmp / MANIFEST).write_text(
            json.dumps(manifest, sort_keys=True, indent=2) + "\n", encoding="utf-8"
        )
        final = self.entry_path(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        fsync_tree(tmp)
        replaced = False
        for _ in range(3):
            try:
                os.rename(tmp, final)
                break
            except OSError:
                if not final.exists():
                    raise
            try:
                existing = self.verify(final, key)
            except Corrupt:
                existing = None
            if existing is not None and same_outputs(existing.outputs, records):
                shutil.rmtree(tmp, ignore_errors=True)
                return existing
            self.quarantine(final)
            replaced = True
        else:
            raise OSError(f"{final}: cannot replace the cache entry")
        return Entry(final, key, material, records, tuple(warnings), replaced)

    def quarantine(self, path: Path) -> None:
        self.quarantine_root.mkdir(parents=True, exist_ok=True)
        target = self.quarantine_root / f"{path.parent.name}-{path.name}"
        n = 0
        while target.exists():
            n += 1
            target = self.quarantine_root / f"{path.parent.name}-{path.name}.{n}"
        os.rename(path, target)


def same_outputs(a: Mapping[str, Mapping[str, Any]], b: Mapping[str, Mapping[str, Any]]) -> bool:
    return {n: (r["file"], r["sha256"], r["bytes"]) for n, r in a.items()} == {
        n: (r["file"], r["sha256"], r["bytes"]) for n, r in b.items()
    }


def fsync_tree(path: Path) -> None:
    """Flush an entry's files so that a power cut after the rename cannot leave empty files."""
    for file in path.rglob("*"):
        if file.is_file():
            fd = os.open(file, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
