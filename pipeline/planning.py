"""Planning a run in this process: a session's nodes, parameters and tool versions (`Plan`),
each node's task spec as plain JSON, the key material a node's cache key is the hash of, and why
a key differs from the node's last one, in words.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import graph
from .cache import CACHE_SCHEMA, digest_file
from .errors import InputError
from .loader import load_pipeline
from .params import make_params, params_json
from .session import Session, load_session, name_problem
from .stage import Pipeline
from .workspace import Workspace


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


def make_plan(
    ref: str,
    session_path: Path,
    only: Iterable[str] = (),
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> Plan:
    pipeline = load_pipeline(ref)
    session = load_session(Path(session_path), pipeline.session_schema)
    stage_names = [s.name for s in pipeline.stages]
    merged: dict[str, dict[str, Any]] = {}
    for source, table in (("session.toml [params]", session.params), ("--set", overrides or {})):
        for stage_name, values in table.items():
            if stage_name not in stage_names:
                raise InputError(
                    f"{source}: no stage {stage_name!r}; stages are {', '.join(stage_names)}"
                )
            merged.setdefault(stage_name, {}).update(values)
    params = {
        s.name: make_params(s.name, s.params, merged.get(s.name, {})) for s in pipeline.stages
    }
    items: dict[str, tuple[str, ...]] = {}
    aliases: dict[str, dict[str, str]] = {}
    for mapping in pipeline.mappings:
        found, alias = mapping.resolve(session.setting)
        for item in found:
            problem = name_problem(item)
            if problem:
                raise InputError(
                    f"{session.toml}: {mapping.placeholder} {item!r} {problem}; it "
                    f"names files and folders (scans/{{{mapping.placeholder}}}.ply, "
                    f"cache entries): rename it in the inventory"
                )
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


def node_spec(
    plan: Plan,
    node: graph.Node,
    workspace: Workspace,
    force: bool,
    previous: Mapping[str, Any] | None,
    scheduler: str,
    jobs: int,
    strict: bool = False,
) -> dict[str, Any]:
    """Everything a task needs, as plain JSON, so that it can run in another process."""
    stage = node.stage
    inputs: dict[str, Any] = {}
    for name, value in node.inputs.items():
        if value is None:
            inputs[name] = None
        elif isinstance(value, graph.Upstream):
            inputs[name] = {"upstream": value.label, "output": value.output}
        elif isinstance(value, dict):
            inputs[name] = {
                "items": {i: {"upstream": u.label, "output": u.output} for i, u in value.items()}
            }
        elif isinstance(value, Path):
            inputs[name] = {"file": str(value), "sha256": plan.file_digests[str(value)]}
        else:
            inputs[name] = {"builtin": str(value)}
    settings = {k: plan.session.values[k] for k in stage.settings}
    return {
        "pipeline": plan.ref,
        "stage": stage.name,
        "item": node.item,
        "label": node.label,
        "params": params_json(plan.params[stage.name]),
        "settings": json.loads(json.dumps(settings)),
        "unkeyed": json.loads(json.dumps({k: plan.session.values[k] for k in stage.unkeyed})),
        "inputs": inputs,
        "items": {k: list(v) for k, v in plan.items.items()},
        "tools": {d: plan.tools[d] for d in stage.tools},
        "session": str(plan.session.folder) if stage.source else None,
        "workspace": str(workspace.root),
        "force": force,
        "previous": previous,
        "scheduler": scheduler,
        "jobs": jobs,
        "publish": dict(stage.publish),
        "strict": strict,
        "acquire": None,
        "upstream": node.upstream,  # for wiring the dask graph; not key material
    }


def key_material(
    spec: Mapping[str, Any], upstream: Mapping[str, Mapping[str, Any]]
) -> dict[str, Any]:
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
    material = {
        "schema": CACHE_SCHEMA,
        "stage": stage.name,
        "version": stage.version,
        "item": spec["item"],
        "params": spec["params"],
        "settings": spec["settings"],
        "inputs": {name: digest(v) for name, v in sorted(spec["inputs"].items())},
        "tools": spec["tools"],
    }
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
