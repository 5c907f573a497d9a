"""How a stage is declared, and what it sees while it runs.

A stage is a module in stages/ ending in `STAGE = Stage(...)`. The declaration says everything the
engine needs to schedule it, key it and publish it; the stage's `run(ctx, params)` only reads its
inputs through `ctx.input`, writes its outputs through `ctx.output` and reads session values
through `ctx.setting`. It never sees hashing, dask or the workspace layout.

Input references
----------------
``"fit.fitted"``            output ``fitted`` of stage ``fit``. If both stages are mapped over the
                            same items, item v reads fit[v]; if only ``fit`` is mapped, the
                            input is every item, ``{item: path}`` in the items' order.
``"fit[neutral].fitted"``   one item of a mapped stage; ``neutral`` may be an alias the mapping
                            defines. An item's reference to itself is dropped: ``ctx.input``
                            returns None there, so fit[neutral] knows it is the reference.
``"session:speech.audio"``  a file named in session.toml (section ``speech``, key ``audio``),
                            relative to the session folder; ``{viseme}`` in the path is the item.
``"session:camera.photos?"`` the same, optional for this stage: where the file is not there the
                            stage gets None (and its key says so), rather than the run an
                            error; the stages that need the file still refuse its absence.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import DefinitionError

NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
REF_RE = re.compile(
    r"^(?P<stage>[a-z][a-z0-9_]*)(\[(?P<item>[^\]]+)\])?\.(?P<output>[a-z][a-z0-9_]*)$"
)
SESSION_REF_RE = re.compile(
    r"^session:(?P<section>[a-z][a-z0-9_]*)\.(?P<key>[a-z][a-z0-9_]*)(?P<optional>\?)?$"
)


@dataclass(frozen=True)
class Ref:
    """A parsed input reference (see the module docstring)."""

    text: str
    stage: str | None = None  # None for a session file
    item: str | None = None  # a fixed item of a mapped stage
    output: str | None = None
    setting: str | None = None  # "section.key" for a session file
    optional: bool = False  # a session file this stage runs without ("session:a.b?")

    @classmethod
    def parse(cls, text: str, where: str) -> Ref:
        if m := SESSION_REF_RE.match(text):
            return cls(text, setting=f"{m['section']}.{m['key']}", optional=bool(m["optional"]))
        if m := REF_RE.match(text):
            return cls(text, stage=m["stage"], item=m["item"], output=m["output"])
        raise DefinitionError(
            f"{where}: input reference {text!r} is malformed; write 'stage.output', "
            f"'stage[item].output' or 'session:section.key'"
        )


@dataclass(frozen=True, eq=False)
class Stage:
    """The declaration of one stage.

    name     : the module's name; also the cache folder and the name on the command line.
    version  : bump when the same inputs and params would give different bytes.
    params   : a frozen dataclass of plain JSON values, units in the names.
    run      : ``run(ctx, params) -> None``; a module-level function (it may run in a worker).
    inputs   : input name -> reference (module docstring).
    outputs  : output name -> file name inside the entry; a name ending in "/" is a folder.
    over     : the name of a mapping ("visemes"): one entry per item.
    source   : a source (capture): it runs only when it has no entry, or when forced.
    settings : session values ("render.fps") the stage reads with ``ctx.setting``; in the key.
    unkeyed  : session values it may read that say where, not what ("capture.port"): not in
               the key, so moving the device to another port does not invalidate a capture.
    uses     : given ``ctx.setting``-like access, the input names this session needs, so that
               a session only needs the files of what it runs (capture from serial needs no
               scan files). Default: every input.
    publish  : output name -> path under out/<session>/, "{viseme}" for the item.
    tools    : distributions whose installed versions go into the key ("pymeshlab").
    check    : ``check(inputs, setting, params) -> None``, run before anything runs for each
               node that is not cached: ``inputs`` maps the stage's session-file inputs to a
               Path, a builtin name or None (upstream inputs are left out); it reads them
               cheaply and raises InputError for bad input, so that a bad file is refused
               before any stage caches or publishes anything.
    acquire  : for a source stage, ``acquire(targets, setting, params, item) -> str`` writes
               the session files ``targets`` (input name -> Path to write) from the world (a
               device), returning one line on what was taken; ``acquiring(setting)`` says
               whether this session acquires at all. The engine writes them atomically into
               the session folder, keeps an earlier take, and keys the stage by their bytes.
    acquires : the input names ``acquire`` writes, the scan itself first.
    recover  : ``recover(outputs, targets) -> str``: write ``acquires``' files from the outputs
               (name -> Path) of an entry this source made when it kept its takes only in the
               cache, so that a session from then gets its takes back without the device.
    """

    name: str
    version: int
    params: type
    run: Callable[..., None]
    inputs: Mapping[str, str] = field(default_factory=dict)
    outputs: Mapping[str, str] = field(default_factory=dict)
    over: str | None = None
    source: bool = False
    settings: tuple[str, ...] = ()
    unkeyed: tuple[str, ...] = ()
    uses: Callable[[Callable[[str], Any]], Collection[str]] | None = None
    publish: Mapping[str, str] = field(default_factory=dict)
    tools: tuple[str, ...] = ()
    check: Callable[..., None] | None = None
    acquire: Callable[..., str] | None = None
    acquiring: Callable[[Callable[[str], Any]], bool] | None = None
    acquires: tuple[str, ...] = ()
    recover: Callable[..., str] | None = None

    def __post_init__(self) -> None:
        where = f"stage {self.name!r}"
        if not isinstance(self.name, str) or not NAME_RE.match(self.name):
            raise DefinitionError(f"{where}: a stage name is lower_snake_case, got {self.name!r}")
        if not isinstance(self.version, int) or isinstance(self.version, bool) or self.version < 1:
            raise DefinitionError(f"{where}: version must be a positive int, got {self.version!r}")
        if not (
            dataclasses.is_dataclass(self.params)
            and isinstance(self.params, type)
            and self.params.__dataclass_params__.frozen
        ):
            raise DefinitionError(f"{where}: params must be a frozen dataclass type")
        if not callable(self.run):
            raise DefinitionError(f"{where}: run must be callable")
        if not self.outputs:
            raise DefinitionError(f"{where}: declares no outputs; a stage must produce a file")
        for name in list(self.inputs) + list(self.outputs):
            if not NAME_RE.match(name):
                raise DefinitionError(
                    f"{where}: input/output name {name!r} is not lower_snake_case"
                )
        files = list(self.outputs.values())
        for name, rel in self.outputs.items():
            if not rel or rel.startswith("/") or ".." in Path(rel).parts or rel == "manifest.json":
                raise DefinitionError(f"{where}: output {name!r} has a bad file name {rel!r}")
        dupes = sorted({f for f in files if files.count(f) > 1})
        if dupes:
            raise DefinitionError(f"{where}: outputs clash on file names {dupes}")
        for name in self.publish:
            if name not in self.outputs:
                raise DefinitionError(
                    f"{where}: publishes {name!r}, which is not an output; "
                    f"outputs are {sorted(self.outputs)}"
                )
        for key in tuple(self.settings) + tuple(self.unkeyed):
            if not re.match(r"^[a-z][a-z0-9_]*\.[a-z][a-z0-9_]*$", key):
                raise DefinitionError(f"{where}: setting {key!r} must be 'section.key'")

    @property
    def refs(self) -> dict[str, Ref]:
        return {
            name: Ref.parse(text, f"stage {self.name!r}, input {name!r}")
            for name, text in self.inputs.items()
        }

    def label(self, item: str | None) -> str:
        return self.name if item is None else f"{self.name}[{item}]"


@dataclass(frozen=True)
class Over:
    """A set of items a stage can be mapped over, resolved from the session.

    name        : what stages say in ``over=`` ("visemes").
    placeholder : the name used in session paths and publish paths ("viseme" for "{viseme}").
    resolve     : ``resolve(setting) -> (items, aliases)``, with ``setting("session.visemes")``
                  access to the session; items in a stable order, aliases such as
                  {"neutral": "sil"}. Raise InputError for a bad session.
    """

    name: str
    placeholder: str
    resolve: Callable[[Callable[[str], Any]], tuple[tuple[str, ...], Mapping[str, str]]]


@dataclass(frozen=True)
class Pipeline:
    """Everything the engine is given: the stages, the session schema and the mappings.

    session_schema : section name -> frozen dataclass whose fields are the section's keys and
                     whose defaults are the defaults (the one place they live). A field made
                     with `session_file()` is a file path relative to the session folder.
                     Section "session" must have a "name" key: the folder under out/.
    """

    stages: tuple[Stage, ...]
    session_schema: Mapping[str, type]
    mappings: tuple[Over, ...] = ()

    def stage(self, name: str) -> Stage:
        for stage in self.stages:
            if stage.name == name:
                return stage
        raise DefinitionError(
            f"no stage named {name!r}; stages are {[s.name for s in self.stages]}"
        )


def session_file(
    default: str = "", builtins: Collection[str] = (), doc: str = "", optional: bool = False
) -> Any:
    """A session key holding a file path (relative to the session folder, and inside it).

    "" means "not given" (the input is None). A value in ``builtins`` or starting with
    "builtin:" names something shipped with visemesh and is passed through as a string.
    ``optional``: a file that is not there is not given (None), rather than an error.
    """
    return field(
        default=default,
        metadata={"file": True, "builtins": tuple(builtins), "doc": doc, "optional": optional},
    )


def setting(default: Any, doc: str = "", check: Callable[[Any], str | None] | None = None) -> Any:
    """A plain session key with its default; lists are stored as tuples to stay immutable.
    ``check(value)`` returns what is wrong with a given value in words, or None
    (`pipeline.session.one_of`, `in_range`, `numbers`)."""
    if isinstance(default, list):
        default = tuple(default)
    return field(default=default, metadata={"doc": doc, "check": check})


class StageContext:
    """What `run(ctx, params)` sees: its inputs, its outputs, its session values, a logger.

    Made by the engine; a test may build one with `StageContext.for_test`.
    """

    def __init__(
        self,
        stage: Stage,
        item: str | None,
        inputs: Mapping[str, Any],
        out_dir: Path,
        settings: Mapping[str, Any],
        items: Mapping[str, tuple[str, ...]],
        mapper: Callable[[Callable, list], list] | None = None,
        workers: int = 1,
    ) -> None:
        self.stage = stage
        self.item = item
        self._inputs = dict(inputs)
        self._out_dir = Path(out_dir)
        self._settings = dict(settings)
        self._items = dict(items)
        self._mapper = mapper
        self.workers = workers if mapper is not None else 1  # how many tasks ctx.map runs at once
        self.log = logging.LoggerAdapter(
            logging.getLogger(f"stages.{stage.name}"), {"stage": stage.label(item)}
        )
        self.warnings: list[str] = []

    @classmethod
    def for_test(
        cls,
        stage: Stage,
        out_dir: Path,
        inputs: Mapping[str, Any] | None = None,
        settings: Mapping[str, Any] | None = None,
        item: str | None = None,
        items: Mapping[str, tuple[str, ...]] | None = None,
    ) -> StageContext:
        return cls(stage, item, inputs or {}, out_dir, settings or {}, items or {})

    def input(self, name: str) -> Any:
        """A Path; ``{item: Path}`` for every item of a mapped stage; a str for a builtin
        session value; None for an optional file not given or an item's reference to itself."""
        if name not in self.stage.inputs:
            raise DefinitionError(
                f"{self.stage.label(self.item)}: no input {name!r}; "
                f"inputs are {sorted(self.stage.inputs)}"
            )
        return self._inputs.get(name)

    def output(self, name: str) -> Path:
        """Where to write output ``name``; a folder output exists already."""
        if name not in self.stage.outputs:
            raise DefinitionError(
                f"{self.stage.label(self.item)}: no output {name!r}; "
                f"outputs are {sorted(self.stage.outputs)}"
            )
        rel = self.stage.outputs[name]
        path = self._out_dir / rel.rstrip("/")
        if rel.endswith("/"):
            path.mkdir(parents=True, exist_ok=True)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def setting(self, key: str) -> Any:
        """A session value the stage declared in ``settings``."""
        if key not in self._settings:
            raise DefinitionError(
                f"{self.stage.label(self.item)}: setting {key!r} is not declared; "
                f"declared are {sorted(self._settings)}"
            )
        return self._settings[key]

    def warn(self, message: str) -> None:
        """Say that the stage fell back to something weaker than asked (phones spread evenly,
        a photo without a chart): one line, kept with the cache entry and shown by run,
        status and explain; ``--strict`` makes the node fail instead."""
        line = " ".join(str(message).split())
        if line not in self.warnings:
            self.warnings.append(line)
        self.log.warning("%s", line)

    def items(self, over: str) -> tuple[str, ...]:
        """The items of a mapping, in order (e.g. the visemes, for a stage that blends them)."""
        return self._items[over]

    def map(self, func: Callable[[Any], Any], work: list) -> list:
        """``[func(w) for w in work]``, fanned out on the run's scheduler; results in order.

        ``func`` must be a module-level function and ``work`` plain data (arrays, not paths):
        it runs in worker processes (local ones, or a cluster's workers).
        """
        if self._mapper is None:
            return [func(w) for w in work]
        return self._mapper(func, list(work))
