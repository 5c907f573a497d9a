"""The graph of stages: validated once, then expanded for a session into nodes, one per stage and
item, each with its inputs resolved to upstream nodes or session files.

Validation runs before anything else and names the stage, the bad reference and the valid
choices: unknown stage or output, an item reference into an unmapped stage, an unknown mapping
or session key, a cycle, duplicate names, two stages publishing to one path.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .errors import DefinitionError, InputError
from .session import Session
from .stage import Pipeline, Stage


@dataclass(frozen=True)
class Upstream:
    """An input fed by another node's output."""

    label: str
    output: str


@dataclass
class Node:
    """One cache entry's worth of work: a stage, for one item (or None for an unmapped stage).

    inputs : input name -> Upstream | {item: Upstream} | session file (Path, builtin str) | None
    """

    stage: Stage
    item: str | None
    inputs: dict[str, Any] = field(default_factory=dict)
    # A source that takes its files from a device this session: input name -> where the
    # session keeps that file (written by the source when absent, or on --recapture).
    acquire: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return self.stage.label(self.item)

    @property
    def upstream(self) -> list[str]:
        labels: list[str] = []
        for value in self.inputs.values():
            for dep in value.values() if isinstance(value, dict) else [value]:
                if isinstance(dep, Upstream) and dep.label not in labels:
                    labels.append(dep.label)
        return labels


def validate(pipeline: Pipeline) -> None:
    """Raise DefinitionError for the first thing wrong with the graph."""
    names = [s.name for s in pipeline.stages]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise DefinitionError(f"stage name {dupes[0]!r} is declared twice; stage names are unique")
    stages = {s.name: s for s in pipeline.stages}
    mappings = {m.name for m in pipeline.mappings}
    published: dict[str, str] = {}
    for stage in pipeline.stages:
        where = f"stage {stage.name!r}"
        if stage.over is not None and stage.over not in mappings:
            raise DefinitionError(
                f"{where}: over={stage.over!r} is not a mapping; mappings are {sorted(mappings)}"
            )
        for key in tuple(stage.settings) + tuple(stage.unkeyed):
            check_session_key(pipeline, key, f"{where}, setting {key!r}", want_file=False)
        for name, ref in stage.refs.items():
            at = f"{where}, input {name!r} = {ref.text!r}"
            if ref.setting is not None:
                check_session_key(pipeline, ref.setting, at, want_file=True)
                continue
            if ref.stage not in stages:
                raise DefinitionError(f"{at}: no stage {ref.stage!r}; stages are {sorted(stages)}")
            target = stages[ref.stage]
            if ref.output not in target.outputs:
                raise DefinitionError(
                    f"{at}: stage {ref.stage!r} has no output {ref.output!r}; "
                    f"its outputs are {sorted(target.outputs)}"
                )
            if ref.item is not None and target.over is None:
                raise DefinitionError(
                    f"{at}: stage {ref.stage!r} is not mapped, so it has no "
                    f"items; write {ref.stage}.{ref.output}"
                )
            if ref.stage == stage.name and ref.item is None:
                raise DefinitionError(
                    f"{at}: a stage cannot read its own output except one "
                    f"fixed item, e.g. {stage.name}[neutral].{ref.output}"
                )
        for name, path in stage.publish.items():
            other = published.get(path)
            if other is not None:
                raise DefinitionError(
                    f"{where}: publishes {path!r}, which {other} publishes too; "
                    f"give one of them another path"
                )
            published[path] = f"stage {stage.name!r}"
    find_cycle(pipeline)


def check_session_key(pipeline: Pipeline, key: str, where: str, want_file: bool) -> None:
    section, _, name = key.partition(".")
    schema = pipeline.session_schema
    if section not in schema:
        raise DefinitionError(
            f"{where}: no session section {section!r}; sections are {sorted(schema)}"
        )
    fields = {f.name: f for f in dataclasses.fields(schema[section])}
    if name not in fields:
        raise DefinitionError(f"{where}: no key {name!r} in [{section}]; keys are {sorted(fields)}")
    if want_file and not fields[name].metadata.get("file"):
        raise DefinitionError(
            f"{where}: [{section}] {name} is not a file key; use settings= for plain values"
        )


def find_cycle(pipeline: Pipeline) -> None:
    """Depth-first search over stage -> upstream stage edges (a fixed item of the stage itself,
    fit -> fit[neutral], is resolved per item and is not a cycle)."""
    edges = {
        s.name: sorted({r.stage for r in s.refs.values() if r.stage and r.stage != s.name})
        for s in pipeline.stages
    }
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(name: str) -> None:
        state[name] = 1
        path.append(name)
        for up in edges[name]:
            if state.get(up) == 1:
                cycle = path[path.index(up) :] + [up]
                raise DefinitionError(
                    f"stage {name!r}: input from {up!r} closes a cycle "
                    f"{' -> '.join(reversed(cycle))}; remove one of these inputs"
                )
            if up not in state:
                visit(up)
        path.pop()
        state[name] = 2

    for stage in pipeline.stages:
        if stage.name not in state:
            visit(stage.name)


def expand(
    pipeline: Pipeline,
    session: Session,
    items: Mapping[str, tuple[str, ...]],
    aliases: Mapping[str, Mapping[str, str]],
    only: Iterable[str] = (),
) -> list[Node]:
    """Nodes in a topological order; with ``only``, just those stages and what they need.
    Session files are resolved (and checked) only for the nodes returned."""
    stages = {s.name: s for s in pipeline.stages}
    placeholders = {m.name: m.placeholder for m in pipeline.mappings}
    wanted = list(only)
    for name in wanted:
        if name not in stages:
            raise InputError(f"--only {name}: no such stage; stages are {', '.join(stages)}")

    def items_of(stage: Stage) -> tuple[str | None, ...]:
        return (None,) if stage.over is None else items[stage.over]

    def needed_inputs(stage: Stage) -> set[str]:
        if stage.uses is None:
            return set(stage.inputs)
        return set(stage.uses(session.setting))

    nodes: dict[str, Node] = {}
    for stage in pipeline.stages:
        needed = needed_inputs(stage)
        for item in items_of(stage):
            node = Node(stage, item)
            for name, ref in stage.refs.items():
                if name not in needed:
                    node.inputs[name] = None
                elif ref.setting is not None:
                    # resolved below, if selected
                    node.inputs[name] = ("session", ref.setting, ref.optional)
                else:
                    node.inputs[name] = link(stage, item, ref, stages, items, aliases)
            nodes[node.label] = node
    order = topological(nodes)
    if wanted:
        keep: set[str] = set()
        todo = [label for label, n in nodes.items() if n.stage.name in wanted]
        while todo:
            label = todo.pop()
            if label not in keep:
                keep.add(label)
                todo.extend(nodes[label].upstream)
        order = [label for label in order if label in keep]
    selected = [nodes[label] for label in order]

    def resolve(node: Node) -> None:
        acquiring = (
            node.stage.acquire is not None
            and node.stage.acquiring is not None
            and node.stage.acquiring(session.setting)
        )
        for name, value in node.inputs.items():
            if isinstance(value, tuple) and value and value[0] == "session":
                placeholder = placeholders.get(node.stage.over) if node.stage.over else None
                if acquiring and name in node.stage.acquires:
                    path = session.path(value[1], placeholder, node.item)
                    node.acquire[name] = path
                    node.inputs[name] = path if path.is_file() else None
                elif value[2] and session.missing(value[1], placeholder, node.item):
                    node.inputs[name] = None  # optional for this stage, and not there
                else:
                    node.inputs[name] = session.file(value[1], placeholder, node.item)

    for node in selected:
        try:
            resolve(node)
        except InputError as exc:
            if wanted:
                raise
            # a whole run of a partial session (just scans, say): say what its files allow
            runnable = runnable_stages(nodes, order, resolve)
            hint = " ".join(f"--only {name}" for name in runnable)
            raise InputError(
                f"{exc}; or run what the session's files allow: {hint}" if hint else str(exc)
            ) from None
    return selected


def runnable_stages(nodes: Mapping[str, Node], order: list[str], resolve: Any) -> list[str]:
    """The stages a session's files allow in full (every item's session files present, and
    everything upstream runnable), keeping only the last ones: those no other runnable stage
    reads. In pipeline order."""
    ok: set[str] = set()
    for label in order:
        node = nodes[label]
        try:
            resolve(node)
        except InputError:
            continue
        if all(up in ok for up in node.upstream):
            ok.add(label)
    whole = [
        name
        for name in dict.fromkeys(nodes[label].stage.name for label in order)
        if all(label in ok for label, n in nodes.items() if n.stage.name == name)
    ]
    read = {
        nodes[up].stage.name
        for label in ok
        for up in nodes[label].upstream
        if nodes[up].stage.name != nodes[label].stage.name
    }
    return [name for name in whole if name not in read]


def link(
    stage: Stage,
    item: str | None,
    ref: Any,
    stages: Mapping[str, Stage],
    items: Mapping[str, tuple[str, ...]],
    aliases: Mapping[str, Mapping[str, str]],
) -> Any:
    target = stages[ref.stage]
    if target.over is None:
        return Upstream(target.name, ref.output)
    target_items = items[target.over]
    if ref.item is not None:
        wanted = aliases.get(target.over, {}).get(ref.item, ref.item)
        if wanted not in target_items:
            raise InputError(
                f"stage {stage.name!r} needs {ref.stage}[{ref.item}] but the "
                f"session's {target.over} are {', '.join(target_items)}; add "
                f"{wanted!r} to them"
            )
        if target.name == stage.name and wanted == item:
            return None  # the reference item itself: ctx.input gives None
        return Upstream(target.label(wanted), ref.output)
    if stage.over == target.over:
        return Upstream(target.label(item), ref.output)
    return {i: Upstream(target.label(i), ref.output) for i in target_items}


def topological(nodes: Mapping[str, Node]) -> list[str]:
    """Labels in an order where every node comes after its upstream; ties keep declaration order."""
    done: set[str] = set()
    order: list[str] = []

    def visit(label: str) -> None:
        if label in done:
            return
        done.add(label)
        for up in nodes[label].upstream:
            visit(up)
        order.append(label)

    for label in nodes:
        visit(label)
    return order
