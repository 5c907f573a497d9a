"""Viseme inventories: which mouth shapes a session captures, and which one is neutral.

A session's ``[session] visemes`` key names a built-in inventory or a user TOML file
(`load_inventory`; `stages.mappings.VISEMES` maps the stages ``over="visemes"`` through it). The
phoneme -> viseme tables live in `visemesh.speech.phonemes`; `inventory_table` joins an inventory
to its table, `check_coverage` says which visemes a session has not captured, and `inventory_of`
does both for a stage.

A user TOML inventory::

    visemes = ["rest", "open", "closed", "round"]
    neutral = "rest"            # default: the first viseme
    base = "preston-blair"      # optional: a built-in phoneme table to start from
    [phonemes]                  # viseme -> ARPAbet phones; overrides the base's rows
    closed = ["M", "B", "P"]

A viseme's name becomes a file name (``scans/{viseme}.ply``, the cache's items), so it must be
one plain path component: not empty, no "/" or "\\", no "..", no leading "." and no control
characters (`name_problem`).
"""

from __future__ import annotations

import unicodedata
from pathlib import Path

from pipeline import InputError
from visemesh.speech.phonemes import TABLES, viseme_table

# The default inventory: the 15 visemes of OVR/MPEG-4, in their conventional order.
INVENTORIES: dict[str, tuple[str, ...]] = {
    "mpeg4": (
        "sil",
        "PP",
        "FF",
        "TH",
        "DD",
        "kk",
        "CH",
        "SS",
        "nn",
        "RR",
        "aa",
        "E",
        "ih",
        "oh",
        "ou",
    ),
    "preston-blair": ("rest", "MBP", "FV", "L", "WQ", "AI", "E", "O", "U", "etc"),
    "rhubarb": ("X", "A", "B", "C", "D", "E", "F", "G", "H"),
}
NEUTRAL: dict[str, str] = {"mpeg4": "sil", "preston-blair": "rest", "rhubarb": "X"}


def load_inventory(value: str | Path) -> tuple[tuple[str, ...], str]:
    """The visemes of an inventory and its neutral one.

    value : a built-in name (`INVENTORIES`) or the path of a user TOML file with
            ``visemes = [...]`` and ``neutral = "..."`` (default: the first viseme).
    """
    visemes, neutral, _ = _read_inventory(value)
    return visemes, neutral


def name_problem(name: str) -> str | None:
    """Why a viseme name cannot be one file-name component, or None when it can."""
    if not name or not name.strip():
        return "it is empty"
    if "/" in name or "\\" in name:
        return "it holds a path separator"
    if ".." in name:
        return "it holds '..'"
    if name.startswith("."):
        return "it starts with a dot (a hidden file)"
    if any(unicodedata.category(c).startswith("C") for c in name):
        return "it holds a control character"
    if name != name.strip():
        return "it starts or ends with a space"
    return None


def builtin_name(value: str | Path) -> str | None:
    """The built-in inventory ``value`` names ("mpeg4" or "builtin:mpeg4"), or None for a file."""
    if isinstance(value, str) and value.startswith("builtin:"):
        name = value.removeprefix("builtin:")
        if name not in INVENTORIES:
            raise InputError(
                f"[session] visemes = {value!r}: no such built-in inventory; use "
                f"one of {', '.join(INVENTORIES)} or a TOML file"
            )
        return name
    return value if isinstance(value, str) and value in INVENTORIES else None


def _read_inventory(value: str | Path) -> tuple[tuple[str, ...], str, dict | None]:
    """`load_inventory`, plus the parsed user TOML (None for a built-in name), so that
    `inventory_table` reads its ``base`` and ``[phonemes]`` without parsing the file again."""
    name = builtin_name(value)
    if name is not None:
        return INVENTORIES[name], NEUTRAL[name], None
    import tomllib

    path = Path(value)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(
            f"{path}: cannot read the viseme inventory ({exc}); give a built-in "
            f"name ({', '.join(INVENTORIES)}) or a TOML file"
        ) from None
    visemes = data.get("visemes")
    if (
        not isinstance(visemes, list)
        or not visemes
        or not all(isinstance(v, str) and v for v in visemes)
    ):
        raise InputError(
            f"{path}: 'visemes' must be a non-empty list of names, "
            f'e.g. visemes = ["rest", "aa", "oh"]'
        )
    for name in visemes:
        problem = name_problem(name)
        if problem:
            raise InputError(
                f"{path}: viseme name {name!r} cannot be a file name: {problem}; "
                f"use letters, digits, '-' and '_'"
            )
    twice = sorted({v for v in visemes if visemes.count(v) > 1})
    if twice:
        raise InputError(f"{path}: 'visemes' lists {twice[0]!r} twice; give each viseme once")
    neutral = data.get("neutral", visemes[0])
    if neutral not in visemes:
        raise InputError(f"{path}: neutral viseme {neutral!r} is not in 'visemes' {visemes}")
    return tuple(visemes), neutral, data


def inventory_table(value: str | Path) -> tuple[tuple[str, ...], str, dict[str, str]]:
    """The visemes, the neutral viseme and the phone -> viseme table of an inventory.

    value : as for `load_inventory`. A user TOML's ``base`` and ``[phonemes]`` build the table
            (`visemesh.speech.phonemes.viseme_table`); without either every phone must be listed.
    """
    visemes, neutral, data = _read_inventory(value)
    if data is None:
        return visemes, neutral, viseme_table(builtin_name(value), visemes)
    path = Path(value)
    base = data.get("base")
    if base is not None and base not in TABLES:
        raise InputError(
            f"{path}: base {base!r} is not a built-in inventory; use one of {', '.join(TABLES)}"
        )
    overrides = data.get("phonemes", {})
    if not isinstance(overrides, dict) or not all(
        isinstance(v, list) and all(isinstance(p, str) for p in v) for v in overrides.values()
    ):
        raise InputError(
            f"{path}: [phonemes] must map viseme names to lists of ARPAbet phones, "
            f'e.g. closed = ["M", "B", "P"]'
        )
    # Silence is the neutral face unless the file says otherwise.
    overrides = {neutral: ["sil"], **overrides} if base is None else overrides
    # A base table may name visemes this inventory lacks: check_coverage reports them.
    known = tuple(visemes) + tuple(TABLES[base].values() if base else ())
    return visemes, neutral, viseme_table(str(path), known, base=base, overrides=overrides)


def check_coverage(
    table: dict[str, str], captured: tuple[str, ...] | list[str], where: str
) -> None:
    """Raise InputError naming the visemes the table produces that were not captured.

    where : the inventory (file or built-in name), for the message.
    """
    missing = sorted(set(table.values()) - set(captured))
    if missing:
        phones = {v: sorted(p for p, w in table.items() if w == v) for v in missing}
        detail = "; ".join(f"{v} ({' '.join(phones[v])})" for v in missing)
        raise InputError(
            f"{where}: the captured visemes {list(captured)} do not cover the "
            f"inventory: missing {detail}; capture them or map those phones to "
            f"captured visemes in [phonemes]"
        )


def inventory_of(
    value: str | Path | None, captured: tuple[str, ...] | list[str] | None = None
) -> dict[str, str]:
    """An inventory's phone -> viseme table, checked to map only onto captured visemes.

    value    : the ``inventory`` input: a built-in name or a TOML file's Path.
    captured : the session's visemes (the mapping's items); default: the inventory's own.
    """
    if value is None:
        raise InputError(
            "[session] visemes is empty; name a built-in inventory "
            f"({', '.join(INVENTORIES)}) or a TOML file"
        )
    visemes, _, table = inventory_table(value)
    check_coverage(table, visemes if captured is None else captured, str(value))
    return table
