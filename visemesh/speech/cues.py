"""Mouth cues of a timeline for other tools: Rhubarb Lip Sync's cues and TextGrid tiers.

`rhubarb_cues` gives Rhubarb's shapes (A-H, X, from the rhubarb phoneme table, whatever the
session's inventory) with times in seconds rounded to 10 ms, `rhubarb_tsv` its TSV format, and
`cue_tiers` the "visemes" and "phones" tiers that `visemesh.speech.labels.write_textgrid` writes.
"""

from __future__ import annotations

from visemesh.speech.phonemes import TABLES
from visemesh.speech.timeline import merge_short, viseme_segments


def rhubarb_cues(phones: list[dict], min_s: float) -> list[dict]:
    """Mouth cues {start, end, value} in Rhubarb's shapes (A-H, X)."""
    segs = merge_short(viseme_segments(phones, TABLES["rhubarb"]), min_s)
    return [
        {"start": round(s["start_s"], 2), "end": round(s["end_s"], 2), "value": s["viseme"]}
        for s in segs
    ]


def rhubarb_tsv(cues: list[dict]) -> str:
    """Rhubarb's TSV: one ``start<TAB>shape`` line per cue, then the end as X."""
    lines = [f"{c['start']:.2f}\t{c['value']}" for c in cues]
    if cues:
        lines.append(f"{cues[-1]['end']:.2f}\tX")
    return "\n".join(lines) + "\n"


def cue_tiers(segments: list[dict], phones: list[dict]) -> list[tuple[str, list[tuple]]]:
    """The TextGrid tiers of the cues: "visemes" and "phones", empty intervals left out."""
    tiers = []
    for name, rows in (
        ("visemes", [(s["start_s"], s["end_s"], s["viseme"]) for s in segments]),
        ("phones", [(p["start_s"], p["end_s"], p["phone"]) for p in phones]),
    ):
        tiers.append((name, [(a, b, v) for a, b, v in rows if b > a]))
    return tiers
