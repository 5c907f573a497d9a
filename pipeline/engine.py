"""The engine: plan a session's nodes, decide from the cache what is up to date, run the rest on
dask, record and publish.

Planning happens in this process: walking the nodes in topological order, a node whose upstream
entries are known gets its key, and a verified entry under that key makes it ``cached``. Only the
nodes left over go to dask, each as one task that never raises: it returns a record (ran, cached
by early cutoff, failed, skipped because something upstream failed). A task recomputes its key
from its upstream's actual output digests, so an upstream that re-ran and produced the same
bytes stops the wave there (early cutoff). A fully cached session never imports dask.
"""
from __future__ import annotations

import importlib
import json
import logging
import os
import shutil
import time
import traceback
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import graph
from .cache import CACHE_SCHEMA, Cache, Corrupt, Entry, digest_file, entry_id, key_of
from .errors import (DefinitionError, InputError, PipelineError, StageFailed, WorkspaceFault)
from .params import make_params, params_json
from .session import Session, load_session, name_problem
from .stage import Pipeline, StageContext
from .workspace import Workspace, fault_message, files_equal, space_problem

log = logging.getLogger(__name__)
SCHEDULERS = ("sync", "threads", "processes", "local-cluster")
ENTRY_POINT_GROUP = "visemesh.stages"


# -- finding the pipeline ---------------------------------------------------------------------

def pipeline_ref(given: str | None = None) -> str:
    """The "module:attribute" of the Pipeline: given, $VISEMESH_PIPELINE, or the entry point."""
    if given:
        return given
    if os.environ.get("VISEMESH_PIPELINE"):
        return os.environ["VISEMESH_PIPELINE"]
    from importlib.metadata import entry_points
    found = sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)
    if not found:
        raise DefinitionError(f"no pipeline registered under the entry point group "
                              f"{ENTRY_POINT_GROUP!r}; reinstall visemesh (pip install -e .)")
    by_name = {ep.name: ep for ep in found}
    return (by_name.get("default") or found[0]).value


_loaded: dict[str, Pipeline] = {}


def load_pipeline(ref: str) -> Pipeline:
    if ref not in _loaded:
        module_name, _, attr = ref.partition(":")
        try:
            obj = getattr(importlib.import_module(module_name), attr or "PIPELINE")
        except (ImportError, AttributeError) as exc:
            raise DefinitionError(f"pipeline {ref!r} cannot be loaded ({exc}); give it as "
                                  f"module:attribute") from None
        if not isinstance(obj, Pipeline):
            raise DefinitionError(f"pipeline {ref!r} is a {type(obj).__name__}, not a Pipeline")
        graph.validate(obj)
        _loaded[ref] = obj
    return _loaded[ref]


# -- planning ---------------------------------------------------------------------------------

@dataclass
class Plan:
    ref: str
    pipeline: Pipeline
    session: Session
    nodes: list[graph.Node]
    params: dict[str, Any]
    items: dict[str, tuple[str, ...]]
    tools: dict[str, str]
    file_digests: dict[str, str] = field(default_factory=dict)


def make_plan(ref: str, session_path: Path, only: Iterable[str] = (),
              overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Plan:
    pipeline = load_pipeline(ref)
    session = load_session(Path(session_path), pipeline.session_schema)
    stage_names = [s.name for s in pipeline.stages]
    merged: dict[str, dict[str, Any]] = {}
    for source, table in (("session.toml [params]", session.params), ("--set", overrides or {})):
        for stage_name, values in table.items():
            if stage_name not in stage_names:
                raise InputError(f"{source}: no stage {stage_name!r}; stages are "
                                 f"{', '.join(stage_names)}")
            merged.setdefault(stage_name, {}).update(values)
    params = {s.name: make_params(s.name, s.params, merged.get(s.name, {})) for s in pipeline.stages}
    items: dict[str, tuple[str, ...]] = {}
    aliases: dict[str, dict[str, str]] = {}
    for mapping in pipeline.mappings:
        found, alias = mapping.resolve(session.setting)
        for item in found:
            problem = name_problem(item)
            if problem:
                raise InputError(f"{session.toml}: {mapping.placeholder} {item!r} {problem}; it "
                                 f"names files and folders (scans/{{{mapping.placeholder}}}.ply, "
                                 f"cache entries): rename it in the inventory")
        items[mapping.name], aliases[mapping.name] = tuple(found), dict(alias)
    nodes = graph.expand(pipeline, session, items, aliases, only)
    tools = {}
    for dist in sorted({d for n in nodes for d in n.stage.tools}):
        tools[dist] = tool_version(dist)
    plan = Plan(ref, pipeline, session, nodes, params, items, tools)
    for node in nodes:
        for value in node.inputs.values():
            if isinstance(value, Path) and str(value) not in plan.file_digests:
                plan.file_digests[str(value)] = digest_file(value)
    return plan


def tool_version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"


def node_spec(plan: Plan, node: graph.Node, workspace: Workspace, force: bool,
              previous: Mapping[str, Any] | None, scheduler: str, jobs: int,
              strict: bool = False) -> dict[str, Any]:
    """Everything a task needs, as plain JSON, so that it can run in another process."""
    stage = node.stage
    inputs: dict[str, Any] = {}
    for name, value in node.inputs.items():
        if value is None:
            inputs[name] = None
        elif isinstance(value, graph.Upstream):
            inputs[name] = {"upstream": value.label, "output": value.output}
        elif isinstance(value, dict):
            inputs[name] = {"items": {i: {"upstream": u.label, "output": u.output}
                                      for i, u in value.items()}}
        elif isinstance(value, Path):
            inputs[name] = {"file": str(value), "sha256": plan.file_digests[str(value)]}
        else:
            inputs[name] = {"builtin": str(value)}
    settings = {k: plan.session.values[k] for k in stage.settings}
    return {
        "pipeline": plan.ref, "stage": stage.name, "item": node.item, "label": node.label,
        "params": params_json(plan.params[stage.name]),
        "settings": json.loads(json.dumps(settings)),
        "unkeyed": json.loads(json.dumps({k: plan.session.values[k] for k in stage.unkeyed})),
        "inputs": inputs, "items": {k: list(v) for k, v in plan.items.items()},
        "tools": {d: plan.tools[d] for d in stage.tools},
        "session": str(plan.session.folder) if stage.source else None,
        "workspace": str(workspace.root), "force": force, "previous": previous,
        "scheduler": scheduler, "jobs": jobs, "publish": dict(stage.publish),
        "strict": strict, "acquire": None,
        "upstream": node.upstream,   # for wiring the dask graph; not key material
    }


def key_material(spec: Mapping[str, Any], upstream: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The manifest a key is the hash of; upstream maps label -> record with output digests."""
    def digest(value: Any) -> Any:
        if value is None:
            return None
        if "upstream" in value:
            return upstream[value["upstream"]]["outputs"][value["output"]]["sha256"]
        if "items" in value:
            return {i: digest(v) for i, v in value["items"].items()}
        if "file" in value:
            return value["sha256"]
        return "builtin:" + value["builtin"]

    stage = load_pipeline(spec["pipeline"]).stage(spec["stage"])
    material = {"schema": CACHE_SCHEMA, "stage": stage.name, "version": stage.version,
                "item": spec["item"], "params": spec["params"], "settings": spec["settings"],
                "inputs": {name: digest(v) for name, v in sorted(spec["inputs"].items())},
                "tools": spec["tools"]}
    if spec["session"] is not None and not stage.acquires:
        # A source that reads the world and keeps no file of it: its entry belongs to its
        # session. One that acquires files is keyed by their bytes, like any other input.
        material["session"] = spec["session"]
    return material


def changes(old: Mapping[str, Any] | None, new: Mapping[str, Any]) -> list[str]:
    """Why a node's key differs from its last one in this session, in words."""
    if old is None:
        return ["never run for this session"]
    out = []
    if old.get("schema") != new["schema"]:
        out.append(f"cache schema {old.get('schema')} -> {new['schema']}")
    if old.get("version") != new["version"]:
        out.append(f"version {old.get('version')} -> {new['version']}")
    for group, label in (("params", "params"), ("settings", "setting"), ("tools", "tool")):
        before, after = old.get(group, {}), new[group]
        for key in sorted(set(before) | set(after)):
            if before.get(key) != after.get(key):
                out.append(f"{label}: {key} {fmt(before.get(key))} -> {fmt(after.get(key))}")
    before, after = old.get("inputs", {}), new["inputs"]
    for name in sorted(set(before) | set(after)):
        a, b = before.get(name), after.get(name)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            which = sorted(i for i in set(a) | set(b) if a.get(i) != b.get(i))
            out.append(f"input {name} changed for {', '.join(which)}")
        else:
            out.append(f"input {name} changed")
    if old.get("session") != new.get("session"):
        out.append("another session folder")
    return out or ["no entry under the same key (cleaned, or a new workspace)"]


def fmt(value: Any) -> str:
    return "unset" if value is None else json.dumps(value)


# -- running one node (possibly in a worker) --------------------------------------------------

def new_record(label: str, stage: str, item: str | None, **fields: Any) -> dict[str, Any]:
    """A node's record, as the run report, progress lines and state read it: a skipped node
    unless ``fields`` say otherwise."""
    record = {"label": label, "stage": stage, "item": item, "status": "skipped", "key": None,
              "reason": "", "seconds": 0.0, "outputs": {}, "material": None, "error": None,
              "exit_code": 0, "traceback": None, "warnings": [], "fault": False}
    record.update(fields)
    return record


def execute_node(spec_json: str, *upstream: Any) -> dict[str, Any]:
    """Run one node, or find it cached. Never raises: the record says what happened."""
    spec = json.loads(spec_json)
    ups = [json.loads(u) if isinstance(u, str) else u for u in upstream]
    by_label = {u["label"]: u for u in ups}
    record = new_record(spec["label"], spec["stage"], spec["item"])
    blocked = sorted(u["label"] for u in ups if u["status"] in ("failed", "skipped"))
    if blocked:
        record["reason"] = f"upstream {', '.join(blocked)} did not complete"
        return record
    started = time.perf_counter()
    workspace = Workspace(Path(spec["workspace"]))
    try:
        taken = acquire_files(spec) if spec.get("acquire") else None
        material = key_material(spec, by_label)
        key = key_of(material)
        record.update(key=key, material=material)
        cache = workspace.cache
        reason = spec.get("note")
        if not spec["force"]:
            try:
                entry = cache.lookup(spec["stage"], key)
            except Corrupt as exc:
                entry, reason = None, f"cache entry was corrupt ({exc}); recomputed"
            if entry is not None:
                record.update(status="cached", outputs=outputs_of(entry),
                              warnings=list(entry.warnings),
                              reason=taken or "upstream re-ran with the same bytes")
                return strictly(spec, record)
        else:
            reason = "forced"
        record["reason"] = "; ".join(r for r in (taken, reason or "; ".join(
            changes(spec["previous"], material))) if r)
        entry = run_stage(spec, by_label, cache, workspace.tmp, key, material)
        if entry.replaced:
            record["reason"] += ("; the entry under this key held other bytes: replaced "
                                 "(the old one is in quarantine/)")
        record.update(status="ran", outputs=outputs_of(entry), warnings=list(entry.warnings))
        strictly(spec, record)
    except Exception as exc:  # noqa: BLE001 - a record, never a raise (see the docstring)
        fail(record, spec["label"], exc, workspace.root)
    finally:
        record["seconds"] = round(time.perf_counter() - started, 3)
    return record


def fail(record: dict[str, Any], label: str, exc: BaseException, root: Path) -> None:
    """Mark ``record`` failed by ``exc``. A full disk, a read-only or forbidden workspace is
    said as such, with the path and the free space, whatever the stage made of it (a library
    that cannot write says "cannot write x.exr" and nothing of why)."""
    fault = fault_message(exc) if isinstance(exc, OSError) else None
    if fault is None and not isinstance(exc, (InputError, WorkspaceFault)):
        fault = space_problem(root)
    if fault is not None:
        record.update(status="failed", error=f"{label}: {fault}", fault=True,
                      exit_code=WorkspaceFault.exit_code, traceback=traceback.format_exc())
    elif isinstance(exc, PipelineError):
        record.update(status="failed", error=f"{label}: {exc}", exit_code=exc.exit_code,
                      fault=isinstance(exc, WorkspaceFault), traceback=traceback.format_exc())
    else:   # a bug in a stage: report it, keep the rest of the run going
        record.update(status="failed", exit_code=StageFailed.exit_code,
                      error=f"{label}: {type(exc).__name__}: {exc}",
                      traceback=traceback.format_exc())


def strictly(spec: Mapping[str, Any], record: dict[str, Any]) -> dict[str, Any]:
    """Under --strict a node that fell back (its warnings) fails, as bad input would."""
    if spec.get("strict") and record["warnings"] and record["status"] in ("ran", "cached"):
        record.update(status="failed", exit_code=InputError.exit_code,
                      error=f"{spec['label']}: {record['warnings'][0]} (--strict: a fallback "
                            f"is an error; fix the input or run without --strict)")
    return record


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
    where = os.path.relpath(targets[primary], spec["session"]) if spec["session"] else targets[primary].name
    return f"{summary}; written to {where}" + (f"; {kept}" if kept else "")


def remove_stale_temps(target: Path) -> None:
    """Remove the temporary files an acquisition killed before its rename left beside
    ``target`` (their writer, named in the file name, is gone)."""
    for temp in target.parent.glob(f".{glob_escape(target.name)}.*-*.tmp"):
        pid = temp.name[len(target.name) + 2:].split("-", 1)[0]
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
            except OSError:     # a file system without hard links: a copy, flushed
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


def outputs_of(entry: Entry) -> dict[str, dict[str, str]]:
    return {name: {"path": str(entry.output_path(name)), "sha256": entry.digest(name)}
            for name in entry.outputs}


def run_stage(spec: Mapping[str, Any], upstream: Mapping[str, Mapping[str, Any]], cache: Cache,
              tmp_root: Path, key: str, material: Mapping[str, Any]) -> Entry:
    stage = load_pipeline(spec["pipeline"]).stage(spec["stage"])
    params = make_params(stage.name, stage.params, spec["params"])

    def resolve(value: Any) -> Any:
        if value is None:
            return None
        if "upstream" in value:
            return Path(upstream[value["upstream"]]["outputs"][value["output"]]["path"])
        if "items" in value:
            return {i: resolve(v) for i, v in value["items"].items()}
        if "file" in value:
            return Path(value["file"])
        return value["builtin"]

    tmp_root.mkdir(parents=True, exist_ok=True)
    tmp = tmp_root / f"{stage.name}-{spec['item'] or '_'}-{key[:12]}-{os.getpid()}-{time.monotonic_ns()}"
    tmp.mkdir()
    try:
        ctx = StageContext(stage, spec["item"], {n: resolve(v) for n, v in spec["inputs"].items()},
                           tmp, {**spec["settings"], **spec["unkeyed"]},
                           {k: tuple(v) for k, v in spec["items"].items()},
                           mapper_for(spec["scheduler"], spec["jobs"]), spec["jobs"])
        stage.run(ctx, params)
        for name, rel in stage.outputs.items():
            if not (tmp / rel.rstrip("/")).exists():
                raise StageFailed(f"did not write its output {name!r} ({rel})")
        return cache.commit(tmp, stage.name, key, material, stage.outputs, ctx.warnings)
    except Exception as exc:
        # Judged before tmp/ is cleared: the stage's half-written files still hold the space.
        fault = (fault_message(exc) if isinstance(exc, OSError) else None) or space_problem(tmp_root)
        if fault is not None:
            raise WorkspaceFault(fault) from exc
        raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def mapper_for(scheduler: str, jobs: int) -> Callable[[Callable, list], list] | None:
    """How ctx.map fans work out: in order here, on local worker processes, or on the
    cluster's workers. Processes rather than threads: the work that needs fanning out (GL
    rendering, for one) holds the GIL, and the contract (module-level func, plain-data work)
    already lets it travel."""
    if scheduler == "sync" or jobs <= 1:
        return None
    if scheduler in ("threads", "processes"):
        def process_map(func: Callable, work: list) -> list:
            if len(work) <= 1:
                return [func(w) for w in work]
            from .children import process_pool
            with process_pool(min(jobs, len(work))) as pool:
                return list(pool.map(func, work))
        return process_map

    def cluster_map(func: Callable, work: list) -> list:
        from distributed import get_client, worker_client
        try:
            with worker_client() as client:
                return client.gather(client.map(func, work, pure=False))
        except ValueError:   # not inside a worker: the node runs locally, the work goes out
            client = get_client()
            return client.gather(client.map(func, work, pure=False))
    return cluster_map


# -- a whole run ------------------------------------------------------------------------------

STATUSES = ("ran", "cached", "failed", "skipped")


def status_counts(records: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """How many records have each status, every status present (0 where none)."""
    statuses = [r["status"] for r in records]
    return {s: statuses.count(s) for s in STATUSES}


@dataclass
class RunReport:
    run_id: str
    records: list[dict[str, Any]]
    seconds: float
    run_file: Path
    out: Path

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.records if r["status"] == "failed"]

    @property
    def exit_code(self) -> int:
        return max((r["exit_code"] for r in self.failed), default=0)

    @property
    def counts(self) -> dict[str, int]:
        return status_counts(self.records)


def survey(plan: Plan, workspace: Workspace, state: Mapping[str, Any], force: set[str],
           recapture: bool, scheduler: str, jobs: int, quarantine: bool = True,
           strict: bool = False,
           ) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Decide in this process which nodes are cached. Returns (records of cached nodes and of
    nodes whose status is already known, specs of the nodes to run)."""
    known: dict[str, dict[str, Any]] = {}
    to_run: dict[str, dict[str, Any]] = {}
    for node in plan.nodes:
        forced = node.stage.name in force or node.label in force
        if recapture and node.stage.source and not node.acquire:
            forced = True       # a source that keeps no files: re-run it
        previous = state["nodes"].get(node.label, {}).get("material")
        spec = node_spec(plan, node, workspace, forced, previous, scheduler, jobs, strict)
        if node.acquire and (recapture or node.inputs[node.stage.acquires[0]] is None):
            spec["acquire"] = {name: str(path) for name, path in node.acquire.items()}
            if not recapture:
                spec["recover"] = cache_only_take(node, workspace, state)
            to_run[node.label] = spec
            continue
        if forced or any(up not in known or known[up]["status"] != "cached"
                         for up in node.upstream):
            to_run[node.label] = spec
            continue
        material = key_material(spec, known)
        key = key_of(material)
        spec["planned_key"], spec["planned_material"] = key, material
        try:
            entry = (workspace.cache.lookup(node.stage.name, key) if quarantine
                     else workspace.cache.peek(node.stage.name, key))
        except Corrupt as exc:
            entry = None
            spec["note"] = f"cache entry was corrupt ({exc}); recomputed"
        if entry is None:
            to_run[node.label] = spec
            continue
        known[node.label] = strictly(spec, new_record(
            node.label, node.stage.name, node.item, status="cached", key=key,
            outputs=outputs_of(entry), material=material, warnings=list(entry.warnings)))
    return known, to_run


def cache_only_take(node: graph.Node, workspace: Workspace,
                    state: Mapping[str, Any]) -> dict[str, str] | None:
    """The outputs of this session's last entry of a source that kept its takes only in the
    cache (keyed by the session, not by files), when the stage can recover its files from
    them; else None."""
    last = state["nodes"].get(node.label, {})
    material = last.get("material") or {}
    if node.stage.recover is None or not material.get("session") or not last.get("key"):
        return None
    try:
        entry = workspace.cache.peek(node.stage.name, last["key"])
    except Corrupt:
        return None
    if entry is None:
        return None
    return {name: str(entry.output_path(name)) for name in entry.outputs}


def preflight(plan: Plan, to_run: Mapping[str, Mapping[str, Any]]) -> None:
    """Each node about to run reads its session files through its stage's ``check`` first, so
    that a bad file is refused (InputError) before anything is cached or published. A file
    checked once is not checked again for another node of the same stage."""
    done: set[tuple] = set()
    for node in plan.nodes:
        check = node.stage.check
        if check is None or node.label not in to_run:
            continue
        acquiring = bool(to_run[node.label].get("acquire"))
        inputs = {name: None if acquiring and name in node.acquire else node.inputs[name]
                  for name, ref in node.stage.refs.items() if ref.setting is not None}
        allowed = set(node.stage.settings) | set(node.stage.unkeyed)

        def setting(key: str, stage: str = node.stage.name) -> Any:
            if key not in allowed:
                raise DefinitionError(f"{stage}: check reads setting {key!r}, which the stage "
                                      f"does not declare")
            return plan.session.values[key]

        seen = (node.stage.name, tuple(sorted((n, str(v)) for n, v in inputs.items())))
        if seen in done:
            continue
        done.add(seen)
        check(inputs, setting, plan.params[node.stage.name])


def run(session_path: Path, workspace: Workspace, ref: str | None = None,
        only: Iterable[str] = (), force: Iterable[str] = (), recapture: bool = False,
        overrides: Mapping[str, Mapping[str, Any]] | None = None, scheduler: str = "threads",
        jobs: int | None = None, wait_s: float = 0.0,
        on_record: Callable[[dict[str, Any]], None] | None = None,
        on_start: Callable[[int, int], None] | None = None, command: str = "",
        strict: bool = False) -> RunReport:
    """Run a session. Bad input raises before anything runs; stage failures are in the report;
    a workspace that cannot be written raises WorkspaceFault after the run record is written."""
    ref = pipeline_ref(ref)
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise InputError(f"-j {jobs}: the number of parallel tasks must be 1 or more")
    if not (isinstance(wait_s, (int, float)) and 0 <= wait_s < float("inf")):
        raise InputError(f"--wait {wait_s}: seconds to wait must be 0 or more")
    jobs = jobs or os.cpu_count() or 1
    check_scheduler(scheduler)
    plan = make_plan(ref, session_path, only, overrides)
    force = set(force)
    valid = {n.stage.name for n in plan.nodes} | {n.label for n in plan.nodes}
    for name in sorted(force - valid):
        raise InputError(f"--force {name}: not a stage of this run; stages are "
                         f"{', '.join(dict.fromkeys(n.stage.name for n in plan.nodes))}")
    if recapture and not any(n.acquire or n.stage.source for n in plan.nodes):
        raise InputError("--recapture: this run captures nothing (no source stage in it)")
    if recapture and not any(n.acquire for n in plan.nodes) and any(
            n.stage.acquires for n in plan.nodes):
        raise InputError(f"--recapture: {plan.session.toml} takes its scans from files, not "
                         f"from a device; replace the files to take new scans")
    started_wall, started = time.time(), time.perf_counter()
    with workspace.locked(wait_s):
        state = workspace.load_state(plan.session.folder)
        known, to_run = survey(plan, workspace, state, force, recapture, scheduler, jobs,
                               strict=strict)
        preflight(plan, to_run)
        if on_start:
            on_start(len(plan.nodes), len(known))
        records = dict(known)
        if on_record:
            for label in known:
                on_record(known[label])
        if to_run:
            records.update(dispatch(to_run, known, scheduler, jobs, on_record))
        ordered = [records[n.label] for n in plan.nodes]
        fault = None
        for step in (lambda: publish(plan, workspace, ordered),
                     lambda: remember(plan, workspace, state, ordered)):
            try:
                step()
            except OSError as exc:
                fault = fault or fault_message(exc) or f"{exc.filename}: {exc.strerror}"
        seconds = time.perf_counter() - started
        run_id = new_run_id(workspace, started_wall)
        run_record = {
            "run_id": run_id, "command": command, "session": str(plan.session.folder),
            "session_name": plan.session.name, "scheduler": scheduler, "jobs": jobs,
            "strict": strict, "started_unix": round(started_wall, 3),
            "seconds": round(seconds, 3),
            "nodes": [{k: r[k] for k in ("label", "status", "key", "reason", "seconds", "error",
                                         "outputs", "warnings")}
                      for r in ordered],
            "counts": status_counts(ordered), "fault": fault}
        try:
            run_file = workspace.write_run(run_id, run_record)
        except OSError as exc:
            fault = fault or fault_message(exc) or str(exc)
            raise WorkspaceFault(f"{fault}; no run record could be written") from None
        if fault:
            raise WorkspaceFault(f"{fault}; outputs in out/ may be out of date (run record "
                                 f"{run_file})")
    return RunReport(run_id, ordered, seconds, run_file, workspace.out(plan.session.name))


def new_run_id(workspace: Workspace, when: float) -> str:
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(when)) + f".{int(when * 1000) % 1000:03d}Z"
    run_id, n = stamp, 1
    while (workspace.runs / f"{run_id}.json").exists():
        n += 1
        run_id = f"{stamp}-{n}"
    return run_id


def check_scheduler(scheduler: str) -> None:
    if scheduler not in SCHEDULERS and not scheduler.startswith("tcp://"):
        raise InputError(f"--scheduler {scheduler}: unknown; use one of {', '.join(SCHEDULERS)} "
                         f"or tcp://host:port")


def dispatch(to_run: Mapping[str, dict[str, Any]], known: Mapping[str, dict[str, Any]],
             scheduler: str, jobs: int,
             on_record: Callable[[dict[str, Any]], None] | None) -> dict[str, dict[str, Any]]:
    """Run the remaining nodes as one dask graph; returns their records."""
    dsk: dict[Any, Any] = {}
    for label, spec in to_run.items():
        args = [("node", up) if up in to_run else json.dumps(known[up]) for up in spec["upstream"]]
        dsk[("node", label)] = (execute_node, json.dumps(spec), *args)
    keys = list(dsk)
    if scheduler.startswith("tcp://") or scheduler == "local-cluster":
        return run_distributed(dsk, keys, scheduler, jobs, on_record)
    return run_local(dsk, keys, scheduler, jobs, on_record)


def run_local(dsk: Mapping[Any, Any], keys: list, scheduler: str, jobs: int,
              on_record: Callable[[dict[str, Any]], None] | None) -> dict[str, dict[str, Any]]:
    """Run the graph in this process (sync, threads) or on local processes; each record goes
    to ``on_record`` as its task finishes."""
    import dask
    from dask.callbacks import Callback

    def posttask(key: Any, result: Any, dsk: Any, state: Any, worker_id: Any) -> None:
        if on_record:
            on_record(result)

    get = {"sync": dask.get, "threads": dask.threaded.get,
           "processes": dask.multiprocessing.get}[scheduler]
    kwargs = {} if scheduler == "sync" else {"num_workers": jobs}
    if scheduler == "processes":
        from .children import die_with_parent
        kwargs["initializer"] = die_with_parent
    with Callback(posttask=posttask):
        results = get(dsk, keys, **kwargs)
    return {r["label"]: r for r in results}


def run_distributed(dsk: Mapping[Any, Any], keys: list, scheduler: str, jobs: int,
                    on_record: Callable[[dict[str, Any]], None] | None) -> dict[str, dict[str, Any]]:
    from distributed import Client, LocalCluster, as_completed
    cluster = None
    try:
        if scheduler == "local-cluster":
            cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=5)
            except OSError as exc:
                raise InputError(f"--scheduler {scheduler}: no dask scheduler answers there "
                                 f"({exc}); start one with `dask scheduler` or check the address")
        with client:
            sample = json.loads(next(iter(dsk.values()))[1])
            if scheduler != "local-cluster" and not workers_see(client, sample["workspace"]):
                # The workers cannot read this workspace: stages run here and only their
                # ctx.map work (plain data) goes to the cluster.
                return run_local(dsk, keys, "threads", jobs, on_record)
            futures = client.get(dict(dsk), keys, sync=False)
            out = {}
            for future in as_completed(futures):
                record = future.result()
                out[record["label"]] = record
                if on_record:
                    on_record(record)
            return out
    finally:
        if cluster is not None:
            cluster.close()


def workers_see(client: Any, workspace: str) -> bool:
    token = Path(workspace) / ".lock"
    try:
        seen = client.run(os.path.exists, str(token))
    except Exception:
        return False
    return bool(seen) and all(seen.values())


def publish(plan: Plan, workspace: Workspace, records: list[dict[str, Any]]) -> None:
    placeholders = {m.name: m.placeholder for m in plan.pipeline.mappings}
    files: dict[str, tuple[Path, str]] = {}
    withdrawn: list[str] = []
    for node, record in zip(plan.nodes, records):
        for output, template in node.stage.publish.items():
            rel = template
            if node.stage.over is not None:
                rel = template.replace("{" + placeholders[node.stage.over] + "}", node.item)
            if record["status"] in ("ran", "cached"):
                out = record["outputs"][output]
                files[rel] = (Path(out["path"]), out["sha256"])
            else:
                withdrawn.append(rel)
    if files or withdrawn:
        workspace.publish(plan.session.name, files, withdrawn)


def remember(plan: Plan, workspace: Workspace, state: dict[str, Any],
             records: list[dict[str, Any]]) -> None:
    history = state.setdefault("history", {})
    for record in records:
        if record["status"] in ("ran", "cached"):
            state["nodes"][record["label"]] = {"key": record["key"], "material": record["material"]}
            history[entry_id(record["stage"], record["key"])] = record["label"]
    state["session"] = str(plan.session.folder)
    workspace.save_state(plan.session.folder, state)
