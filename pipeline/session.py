"""session.toml: load it with tomllib, validate it against the pipeline's schema, resolve its files.

A session is a folder holding session.toml and the files it names, paths relative to the folder.
Every key has a default in the schema (the one place defaults live); an unknown section or key,
a value of the wrong type or out of its range (a field's ``check``) is an `InputError` naming the
key and what is valid. A file is checked only when a stage that runs needs it, so a session with
just ``[speech]`` can segment; a file path must stay inside the session folder once resolved
(``..``, absolute paths and symlinks out of it are refused), so a session reads nothing else.
The session's name and the items of a mapping become folder and file names: each must be one
safe path component (`name_problem`).
``[params.<stage>]`` tables override stage parameters, exactly like ``--set stage.key=value``.
"""

from __future__ import annotations

import dataclasses
import math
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
    optional : the file keys whose file may be absent (then not given).
    """

    folder: Path
    name: str
    values: Mapping[str, Any]
    files: Mapping[str, tuple[str, ...]]
    params: Mapping[str, Mapping[str, Any]]
    optional: frozenset[str] = frozenset()

    @property
    def toml(self) -> Path:
        return self.folder / SESSION_FILE

    def setting(self, key: str) -> Any:
        """A session value; a file key that names a file gives its absolute Path (inside the
        session folder, else InputError)."""
        value = self.values[key]
        if (
            key in self.files
            and isinstance(value, str)
            and value
            and not self.is_builtin(key, value)
        ):
            return self.inside(key, value, value)
        return value

    def is_builtin(self, key: str, value: str) -> bool:
        return value in self.files.get(key, ()) or value.startswith("builtin:")

    def missing(self, key: str, placeholder: str | None = None, item: str | None = None) -> bool:
        """Whether the key names a file (not empty, not a builtin) that is not there."""
        written = self.values[key]
        if written == "" or self.is_builtin(key, written):
            return False
        return not self.path(key, placeholder, item).is_file()

    def file(
        self, key: str, placeholder: str | None = None, item: str | None = None
    ) -> Path | str | None:
        """The file a session key names, for one item: a Path that exists, a builtin name, or
        None when the key is empty. InputError when the file is missing."""
        written = self.values[key]
        if written == "":
            return None
        if self.is_builtin(key, written):
            return written
        path = self.path(key, placeholder, item)
        section, name = key.split(".")
        if not path.is_file() and key in self.optional and not path.exists():
            return None
        if not path.is_file():
            relative = self.relative(written, placeholder, item)
            raise InputError(
                f"{self.toml}: [{section}] {name} = {written!r}: file {relative!r} "
                f"not found in the session folder; add the file or fix the path"
            )
        return path

    def path(self, key: str, placeholder: str | None = None, item: str | None = None) -> Path:
        """Where a file key points for one item, whether or not the file exists yet (a source
        writes it there); inside the session folder, else InputError."""
        written = self.values[key]
        return self.inside(key, written, self.relative(written, placeholder, item))

    @staticmethod
    def relative(written: str, placeholder: str | None, item: str | None) -> str:
        return written.replace("{" + placeholder + "}", item) if placeholder and item else written

    def inside(self, key: str, written: str, relative: str) -> Path:
        """The resolved path of ``relative``, refused unless it lies in the session folder."""
        section, name = key.split(".")
        where = f"{self.toml}: [{section}] {name} = {written!r}"
        if Path(relative).is_absolute():
            raise InputError(
                f"{where}: an absolute path; session paths are relative to the "
                f"session folder: copy the file into it and name it from there"
            )
        resolved = (self.folder / relative).resolve()
        if not resolved.is_relative_to(self.folder):
            raise InputError(
                f"{where}: {relative!r} lies outside the session folder "
                f"(resolves to {resolved}); copy the file into the session folder"
            )
        return resolved


def load_session(path: Path, schema: Mapping[str, type]) -> Session:
    """Read and validate a session folder (or its session.toml)."""
    path = Path(path)
    toml_path = path if path.suffix == ".toml" else path / SESSION_FILE
    if not toml_path.is_file():
        raise InputError(
            f"{toml_path}: no session file here; a session is a folder with "
            f"{SESSION_FILE} (try `visemesh demo` for an example)"
        )
    try:
        data = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{toml_path}: not valid TOML ({exc}); fix the syntax") from None
    params = data.pop("params", {})
    if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
        raise InputError(f"{toml_path}: [params] must hold tables such as [params.fit]")
    unknown = sorted(set(data) - set(schema))
    if unknown:
        raise InputError(
            f"{toml_path}: unknown section [{unknown[0]}]; valid sections are "
            f"{', '.join(sorted(schema))} and params.<stage>"
        )
    values: dict[str, Any] = {}
    files: dict[str, tuple[str, ...]] = {}
    optional: set[str] = set()
    for section, cls in schema.items():
        given = data.get(section, {})
        if not isinstance(given, dict):
            raise InputError(f"{toml_path}: {section} must be a table [{section}]")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key in given:
            if key not in fields:
                raise InputError(
                    f"{toml_path}: unknown key {key!r} in [{section}]; valid keys "
                    f"are {', '.join(sorted(fields))}"
                )
        for key, f in fields.items():
            where = f"{toml_path}: [{section}] {key}"
            value = coerce(given[key], hints[key], where) if key in given else default_of(f)
            check = f.metadata.get("check")
            problem = check(value) if check is not None and key in given else None
            if problem:
                raise InputError(f"{where} = {toml_value(value)}: {problem}")
            values[f"{section}.{key}"] = value
            if f.metadata.get("file"):
                files[f"{section}.{key}"] = f.metadata.get("builtins", ())
                if f.metadata.get("optional"):
                    optional.add(f"{section}.{key}")
    folder = toml_path.parent.resolve()
    name = values.get("session.name") or folder.name
    problem = name_problem(name)
    if problem:
        given = "[session] name" if values.get("session.name") else "the session folder's name"
        raise InputError(
            f"{toml_path}: {given} {name!r} {problem}; it names the session's "
            f'folder under out/: set [session] name to a plain name such as "demo"'
        )
    return Session(
        folder=folder,
        name=name,
        values=values,
        files=files,
        params={stage: dict(table) for stage, table in params.items()},
        optional=frozenset(optional),
    )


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
            raise InputError(
                f"{where}: expected a list of {TYPE_NAMES.get(element, element)}s, got {value!r}"
            )
        return tuple(coerce(v, element, where) for v in value)
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if annotation in TYPE_NAMES:
        if isinstance(value, annotation) and not (annotation is int and isinstance(value, bool)):
            return value
        raise InputError(
            f"{where}: expected {TYPE_NAMES[annotation]}, got {value!r} ({type(value).__name__})"
        )
    return value


def toml_value(value: Any) -> str:
    """A value as session.toml spells it (for messages, and a take's session.toml)."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return (
            "{" + ", ".join(f"{json_string(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
        )
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json_string(value)
    return repr(value)


def json_string(text: str) -> str:
    import json

    return json.dumps(text, ensure_ascii=False)


NAME_MAX = 100


def name_problem(name: Any) -> str | None:
    """Why ``name`` cannot be one folder or file name of its own, or None when it can: not
    empty, no path separators or control characters, not "." or "..", not hidden (a leading
    ".", where the workspace keeps its own records), no leading "-" (read as an option), no
    trailing space or dot, at most NAME_MAX characters."""
    if not isinstance(name, str) or not name:
        return "is empty"
    if len(name) > NAME_MAX:
        return f"is longer than {NAME_MAX} characters"
    if "/" in name or "\\" in name:
        return "holds a path separator"
    if not name.isprintable():
        return "holds a control character"
    if name.startswith("."):
        return "starts with a dot"
    if name.startswith("-"):
        return "starts with a dash"
    if name != name.rstrip(" .") or name != name.lstrip(" "):
        return "starts or ends with a space or ends with a dot"
    return None


# -- value checks for schema fields (``setting(..., check=...)``): each returns the problem in
# words, or None.


def one_of(*choices: str):
    def check(value: Any) -> str | None:
        return None if value in choices else f"use one of {', '.join(choices)}"

    return check


def in_range(low: float, high: float):
    def check(value: Any) -> str | None:
        ok = isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high
        return None if ok else f"must lie in {low:g}..{high:g}"

    return check


def numbers(count: int, low: float = -math.inf, high: float = math.inf, even: bool = False):
    """A list of ``count`` finite numbers within [low, high] (and even, for frame sizes)."""

    def check(value: Any) -> str | None:
        want = f"{count} numbers" + (f" in {low:g}..{high:g}" if math.isfinite(low) else "")
        if not isinstance(value, (list, tuple)) or len(value) != count:
            return f"expected a list of {want}"
        for v in value:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and low <= v <= high):
                return f"expected a list of {want}"
            if even and v % 2:
                return f"{want}, each even (video encoders need even sizes)"
        return None

    return check


def not_empty(value: Any) -> str | None:
    return None if isinstance(value, str) and value.strip() else "must not be empty"
