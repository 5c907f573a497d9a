"""session.toml: load it with tomllib, validate it against the pipeline's schema, resolve its files.

A session is a folder holding session.toml and the files it names, paths relative to the folder.
Every key has a default in the schema (the one place defaults live); an unknown section or key,
or a value of the wrong type, is an `InputError` naming the key and what is valid. A file is
checked only when a stage that runs needs it, so a session with just ``[speech]`` can segment.
``[params.<stage>]`` tables override stage parameters, exactly like ``--set stage.key=value``.
"""
from __future__ import annotations

import dataclasses
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import InputError

SESSION_FILE = "session.toml"
TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}


@dataclass(frozen=True)
class Session:
    """A validated session.

    folder : the session folder, absolute.
    values : "section.key" -> value, every key of the schema (defaults filled in).
    files  : the "section.key"s that hold file paths -> their builtin names.
    params : stage name -> {field: value} from ``[params.<stage>]``.
    """

    folder: Path
    name: str
    values: Mapping[str, Any]
    files: Mapping[str, tuple[str, ...]]
    params: Mapping[str, Mapping[str, Any]]

    @property
    def toml(self) -> Path:
        return self.folder / SESSION_FILE

    def setting(self, key: str) -> Any:
        """A session value; a file key that names a file gives its absolute Path."""
        value = self.values[key]
        if key in self.files and isinstance(value, str) and value and not self.is_builtin(key, value):
            return self.folder / value
        return value

    def is_builtin(self, key: str, value: str) -> bool:
        return value in self.files.get(key, ()) or value.startswith("builtin:")

    def file(self, key: str, placeholder: str | None = None, item: str | None = None) -> Path | str | None:
        """The file a session key names, for one item: a Path that exists, a builtin name, or
        None when the key is empty. InputError when the file is missing."""
        written = self.values[key]
        if written == "":
            return None
        if self.is_builtin(key, written):
            return written
        relative = written.replace("{" + placeholder + "}", item) if placeholder and item else written
        path = self.folder / relative
        section, name = key.split(".")
        if not path.is_file():
            raise InputError(f"{self.toml}: [{section}] {name} = {written!r}: file {relative!r} "
                             f"not found in the session folder; add the file or fix the path")
        return path


def load_session(path: Path, schema: Mapping[str, type]) -> Session:
    """Read and validate a session folder (or its session.toml)."""
    path = Path(path)
    toml_path = path if path.suffix == ".toml" else path / SESSION_FILE
    if not toml_path.is_file():
        raise InputError(f"{toml_path}: no session file here; a session is a folder with "
                         f"{SESSION_FILE} (try `visemesh demo` for an example)")
    try:
        data = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{toml_path}: not valid TOML ({exc}); fix the syntax") from None
    params = data.pop("params", {})
    if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
        raise InputError(f"{toml_path}: [params] must hold tables such as [params.fit]")
    unknown = sorted(set(data) - set(schema))
    if unknown:
        raise InputError(f"{toml_path}: unknown section [{unknown[0]}]; valid sections are "
                         f"{', '.join(sorted(schema))} and params.<stage>")
    values: dict[str, Any] = {}
    files: dict[str, tuple[str, ...]] = {}
    for section, cls in schema.items():
        given = data.get(section, {})
        if not isinstance(given, dict):
            raise InputError(f"{toml_path}: {section} must be a table [{section}]")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key in given:
            if key not in fields:
                raise InputError(f"{toml_path}: unknown key {key!r} in [{section}]; valid keys "
                                 f"are {', '.join(sorted(fields))}")
        for key, f in fields.items():
            where = f"{toml_path}: [{section}] {key}"
            value = coerce(given[key], hints[key], where) if key in given else default_of(f)
            values[f"{section}.{key}"] = value
            if f.metadata.get("file"):
                files[f"{section}.{key}"] = f.metadata.get("builtins", ())
    folder = toml_path.parent.resolve()
    name = values.get("session.name") or folder.name
    return Session(folder=folder, name=name, values=values, files=files,
                   params={stage: dict(table) for stage, table in params.items()})


def default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise InputError(f"session key {f.name!r} has no default; the schema must give every key one")


def coerce(value: Any, annotation: Any, where: str) -> Any:
    """Check a TOML value against a field's type; ints are accepted for floats, lists become
    tuples. The error names the key, the expected type and what was given."""
    origin = typing.get_origin(annotation)
    if origin is tuple:
        element = typing.get_args(annotation)[0]
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list of {TYPE_NAMES.get(element, element)}s, "
                             f"got {value!r}")
        return tuple(coerce(v, element, where) for v in value)
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if annotation in TYPE_NAMES:
        if isinstance(value, annotation) and not (annotation is int and isinstance(value, bool)):
            return value
        raise InputError(f"{where}: expected {TYPE_NAMES[annotation]}, got {value!r} "
                         f"({type(value).__name__})")
    return value
