"""The pipeline's mappings: what a stage declared ``over="visemes"`` runs once for.

`VISEMES` resolves the mapping from the session's ``[session] visemes`` key (a built-in viseme
inventory or a user TOML file, `visemesh.speech.visemes.load_inventory`): its items are the
inventory's visemes, and its ``neutral`` the inventory's neutral one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pipeline import Over
from visemesh.speech.visemes import load_inventory


def resolve_visemes(setting: Callable[[str], Any]) -> tuple[tuple[str, ...], dict[str, str]]:
    visemes, neutral = load_inventory(setting("session.visemes"))
    return visemes, {"neutral": neutral}


VISEMES = Over(name="visemes", placeholder="viseme", resolve=resolve_visemes)
