"""The engine: a whole run of a session. Plan its nodes, decide from the cache what is up to
date, run the rest on dask, then publish into out/, remember each node's key and write the run
record.

Planning happens in this process: walking the nodes in topological order, a node whose upstream
entries are known gets its key, and a verified entry under that key makes it ``cached`` (`survey`).
Only the nodes left over go to dask (`schedulers`), each as one task that never raises (`task`):
it returns a record (ran, cached by early cutoff, failed, skipped because something upstream
failed). A task recomputes its key from its upstream's actual output digests, so an upstream
that re-ran and produced the same bytes stops the wave there (early cutoff). A fully cached
session never imports dask.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import graph
from .cache import Corrupt, entry_id, key_of
from .errors import DefinitionError, InputError, WorkspaceFault
from .loader import pipeline_ref
from .planning import Plan, key_material, make_plan, node_spec
from .schedulers import check_scheduler, dispatch
from .task import new_record, outputs_of, strictly
from .workspace import Workspace, fault_message

log = logging.getLogger(__name__)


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


def survey(
    plan: Plan,
    workspace: Workspace,
    state: Mapping[str, Any],
    force: set[str],
    recapture: bool,
    scheduler: str,
    jobs: int,
    quarantine: bool = True,
    strict: bool = False,
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Decide in this process which nodes are cached. Returns (records of cached nodes and of
    nodes whose status is already known, specs of the nodes to run)."""
    known: dict[str, dict[str, Any]] = {}
    to_run: dict[str, dict[str, Any]] = {}
    for node in plan.nodes:
        forced = node.stage.name in force or node.label in force
        if recapture and node.stage.source and not node.acquire:
            forced = True  # a source that keeps no files: re-run it
        previous = state["nodes"].get(node.label, {}).get("material")
        spec = node_spec(plan, node, workspace, forced, previous, scheduler, jobs, strict)
        if node.acquire and (recapture or node.inputs[node.stage.acquires[0]] is None):
            spec["acquire"] = {name: str(path) for name, path in node.acquire.items()}
            if not recapture:
                spec["recover"] = cache_only_take(node, workspace, state)
            to_run[node.label] = spec
            continue
        if forced or any(
            up not in known or known[up]["status"] != "cached" for up in node.upstream
        ):
            to_run[node.label] = spec
            continue
        material = key_material(spec, known)
        key = key_of(material)
        spec["planned_key"], spec["planned_material"] = key, material
        try:
            entry = (
                workspace.cache.lookup(node.stage.name, key)
                if quarantine
                else workspace.cache.peek(node.stage.name, key)
            )
        except Corrupt as exc:
            entry = None
            spec["note"] = f"cache entry was corrupt ({exc}); recomputed"
        if entry is None:
            to_run[node.label] = spec
            continue
        known[node.label] = strictly(
            spec,
            new_record(
                node.label,
                node.stage.name,
                node.item,
                status="cached",
                key=key,
                outputs=outputs_of(entry),
                material=material,
                warnings=list(entry.warnings),
            ),
        )
    return known, to_run


def cache_only_take(
    node: graph.Node, workspace: Workspace, state: Mapping[str, Any]
) -> dict[str, str] | None:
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
        inputs = {
            name: None if acquiring and name in node.acquire else node.inputs[name]
            for name, ref in node.stage.refs.items()
            if ref.setting is not None
        }
        allowed = set(node.stage.settings) | set(node.stage.unkeyed)

        def setting(key: str, stage: str = node.stage.name) -> Any:
            if key not in allowed:
                raise DefinitionError(
                    f"{stage}: check reads setting {key!r}, which the stage does not declare"
                )
            return plan.session.values[key]

        seen = (node.stage.name, tuple(sorted((n, str(v)) for n, v in inputs.items())))
        if seen in done:
            continue
        done.add(seen)
        check(inputs, setting, plan.params[node.stage.name])


def run(
    session_path: Path,
    workspace: Workspace,
    ref: str | None = None,
    only: Iterable[str] = (),
    force: Iterable[str] = (),
    recapture: bool = False,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    scheduler: str = "threads",
    jobs: int | None = None,
    wait_s: float = 0.0,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
    command: str = "",
    strict: bool = False,
) -> RunReport:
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
        raise InputError(
            f"--force {name}: not a stage of this run; stages are "
            f"{', '.join(dict.fromkeys(n.stage.name for n in plan.nodes))}"
        )
    if recapture and not any(n.acquire or n.stage.source for n in plan.nodes):
        raise InputError("--recapture: this run captures nothing (no source stage in it)")
    if (
        recapture
        and not any(n.acquire for n in plan.nodes)
        and any(n.stage.acquires for n in plan.nodes)
    ):
        raise InputError(
            f"--recapture: {plan.session.toml} takes its scans from files, not "
            f"from a device; replace the files to take new scans"
        )
    started_wall, started = time.time(), time.perf_counter()
    with workspace.locked(wait_s):
        state = workspace.load_state(plan.session.folder)
        known, to_run = survey(
            plan, workspace, state, force, recapture, scheduler, jobs, strict=strict
        )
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
        for step in (
            lambda: publish(plan, workspace, ordered),
            lambda: remember(plan, workspace, state, ordered),
        ):
            try:
                step()
            except OSError as exc:
                fault = fault or fault_message(exc) or f"{exc.filename}: {exc.strerror}"
        seconds = time.perf_counter() - started
        run_id = new_run_id(workspace, started_wall)
        run_record = {
            "run_id": run_id,
            "command": command,
            "session": str(plan.session.folder),
            "session_name": plan.session.name,
            "scheduler": scheduler,
            "jobs": jobs,
            "strict": strict,
            "started_unix": round(started_wall, 3),
            "seconds": round(seconds, 3),
            "nodes": [
                {
                    k: r[k]
                    for k in (
                        "label",
                        "status",
                        "key",
                        "reason",
                        "seconds",
                        "error",
                        "outputs",
                        "warnings",
                    )
                }
                for r in ordered
            ],
            "counts": status_counts(ordered),
            "fault": fault,
        }
        try:
            run_file = workspace.write_run(run_id, run_record)
        except OSError as exc:
            fault = fault or fault_message(exc) or str(exc)
            raise WorkspaceFault(f"{fault}; no run record could be written") from None
        if fault:
            raise WorkspaceFault(
                f"{fault}; outputs in out/ may be out of date (run record {run_file})"
            )
    return RunReport(run_id, ordered, seconds, run_file, workspace.out(plan.session.name))


def new_run_id(workspace: Workspace, when: float) -> str:
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(when)) + f".{int(when * 1000) % 1000:03d}Z"
    run_id, n = stamp, 1
    while (workspace.runs / f"{run_id}.json").exists():
        n += 1
        run_id = f"{stamp}-{n}"
    return run_id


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


def remember(
    plan: Plan, workspace: Workspace, state: dict[str, Any], records: list[dict[str, Any]]
) -> None:
    history = state.setdefault("history", {})
    for record in records:
        if record["status"] in ("ran", "cached"):
            state["nodes"][record["label"]] = {"key": record["key"], "material": record["material"]}
            history[entry_id(record["stage"], record["key"])] = record["label"]
    state["session"] = str(plan.session.folder)
    workspace.save_state(plan.session.folder, state)
