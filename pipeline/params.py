"""Stage parameters: overrides from ``--set stage.key=value`` and ``[params.<stage>]``, validated
against the stage's frozen Params dataclass.

Values are coerced to the field's type, so ``2`` and ``2.0`` for a float give the same params and
the same cache key; the canonical JSON of the params goes into the key.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from collections.abc import Iterable, Mapping
from typing import Any

from .errors import InputError, ParamsError
from .session import coerce


def parse_overrides(texts: Iterable[str]) -> dict[str, dict[str, Any]]:
    """``["fit.iterations=40"]`` -> ``{"fit": {"iterations": 40}}``; a value is read as a TOML
    value when it parses as one (40, 0.5, true, [1, 2], "text"), else as a bare string."""
    out: dict[str, dict[str, Any]] = {}
    for text in texts:
        target, sep, raw = text.partition("=")
        stage, dot, key = target.strip().partition(".")
        if not sep or not dot or not stage or not key:
            raise ParamsError(
                f"--set {text!r}: write --set stage.param=value, e.g. --set fit.iterations=40"
            )
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        out.setdefault(stage, {})[key] = value
    return out


def make_params(stage_name: str, params_type: type, overrides: Mapping[str, Any]) -> Any:
    """An instance of ``params_type`` with ``overrides`` applied and checked."""
    hints = typing.get_type_hints(params_type)
    names = [f.name for f in dataclasses.fields(params_type)]
    values = {}
    for key, value in overrides.items():
        if key not in names:
            valid = ", ".join(names) if names else "none (this stage has no parameters)"
            raise ParamsError(
                f"{stage_name}: unknown parameter {key!r}; valid parameters are {valid}"
            )
        try:
            values[key] = coerce(value, hints[key], f"{stage_name}.{key}")
        except InputError as exc:
            raise ParamsError(str(exc)) from None
    try:
        return params_type(**values)
    except (ValueError, TypeError) as exc:
        # A Params' __post_init__ checks ranges and names (ValueError with the reason).
        raise ParamsError(
            f"{stage_name}: {exc}; fix --set {stage_name}.<param> or "
            f"[params.{stage_name}] in session.toml"
        ) from None


def params_json(params: Any) -> dict[str, Any]:
    """Plain JSON of a Params instance (tuples as lists), as it goes into the cache key."""

    def plain(value: Any) -> Any:
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {str(k): plain(v) for k, v in value.items()}
        return value

    return {f.name: plain(getattr(params, f.name)) for f in dataclasses.fields(params)}
