"""The ``visemesh visemes`` command: print an inventory's phoneme -> viseme table.

Plugged into the engine's CLI through the ``visemesh.commands`` entry point (pyproject.toml).
"""

from __future__ import annotations

import argparse

from pipeline import PipelineError
from visemesh.speech.phonemes import PHONES
from visemesh.speech.visemes import INVENTORIES, inventory_table


def format_table(inventory: str) -> str:
    """The table as text: one line per viseme, its phones, neutral marked (the paper's Table 1)."""
    visemes, neutral, table = inventory_table(inventory)
    width = max(len(v) for v in visemes)
    lines = [f"inventory {inventory}: {len(visemes)} visemes, neutral {neutral}"]
    for viseme in visemes:
        phones = [p for p in PHONES if table[p] == viseme]
        mark = " (neutral)" if viseme == neutral else ""
        lines.append(f"{viseme:<{width}}  {' '.join(phones) or '-'}{mark}")
    return "\n".join(lines) + "\n"


def handle_visemes(args: argparse.Namespace) -> int:
    try:
        text = format_table(args.inventory)
    except PipelineError as exc:
        print(f"error: {exc}")
        return 2
    print(text, end="")
    return 0


def register_visemes(subparsers) -> None:
    parser = subparsers.add_parser("visemes", help="print the phoneme -> viseme table")
    parser.add_argument(
        "--inventory", default="mpeg4", help=f"built-in ({', '.join(INVENTORIES)}) or a TOML file"
    )
    parser.set_defaults(handler=handle_visemes)
