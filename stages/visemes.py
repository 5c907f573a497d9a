"""Viseme inventories: which mouth shapes a session captures, and which one is neutral.

The engine maps stages ``over="visemes"``; `VISEMES` resolves that mapping from the session's
``[session] visemes`` key: a built-in inventory name or a user TOML file. The phoneme -> viseme
tables and the ``visemesh visemes`` command build on these inventories (speech issue).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from pipeline import InputError, Over

# The default inventory: the 15 visemes of OVR/MPEG-4, in their conventional order.
INVENTORIES: dict[str, tuple[str, ...]] = {
    "mpeg4": ("sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR",
              "aa", "E", "ih", "oh", "ou"),
    "preston-blair": ("rest", "MBP", "FV", "L", "WQ", "AI", "E", "O", "U", "etc"),
    "rhubarb": ("X", "A", "B", "C", "D", "E", "F", "G", "H"),
}
NEUTRAL: dict[str, str] = {"mpeg4": "sil", "preston-blair": "rest", "rhubarb": "X"}


def load_inventory(value: str | Path) -> tuple[tuple[str, ...], str]:
    """The visemes of an inventory and its neutral one.

    value : a built-in name (`INVENTORIES`) or the path of a user TOML file with
            ``visemes = [...]`` and ``neutral = "..."`` (default: the first viseme).
    """
    if isinstance(value, str) and value in INVENTORIES:
        return INVENTORIES[value], NEUTRAL[value]
    import tomllib
    path = Path(value)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{path}: cannot read the viseme inventory ({exc}); give a built-in "
                         f"name ({', '.join(INVENTORIES)}) or a TOML file") from None
    visemes = data.get("visemes")
    if (not isinstance(visemes, list) or not visemes
            or not all(isinstance(v, str) and v for v in visemes)):
        raise InputError(f"{path}: 'visemes' must be a non-empty list of names, "
                         f"e.g. visemes = [\"rest\", \"aa\", \"oh\"]")
    if len(set(visemes)) != len(visemes):
        raise InputError(f"{path}: 'visemes' lists a name twice")
    neutral = data.get("neutral", visemes[0])
    if neutral not in visemes:
        raise InputError(f"{path}: neutral viseme {neutral!r} is not in 'visemes' {visemes}")
    return tuple(visemes), neutral


def resolve_visemes(setting: Callable[[str], Any]) -> tuple[tuple[str, ...], dict[str, str]]:
    visemes, neutral = load_inventory(setting("session.visemes"))
    return visemes, {"neutral": neutral}


VISEMES = Over(name="visemes", placeholder="viseme", resolve=resolve_visemes)
