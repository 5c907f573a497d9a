"""The viseme timeline: per-frame blend weights of the captured visemes, from the phones.

Inputs:  phones    segment.phones (contiguous ARPAbet phones with times)
         audio     session:speech.audio (only drawn under the weights in the plot)
         inventory session:session.visemes, the viseme inventory: a built-in name ("mpeg4") or
                   a TOML file, whose bytes are in the key (its phoneme table decides the weights)
Settings: render.fps, render.interpolation
Outputs: weights   weights.npy, (n_frames, n_visemes) float32, columns in the order of the
                   session's visemes, rows sum to 1, n_frames = ceil(duration_s * fps), frame i
                   at time i / fps
         timeline  timeline.json: keyframes {time_s, frame, viseme, phones}, fps, method
         plot      timeline.png: the weights over the waveform
         cues_tsv, cues_json   mouth cues in Rhubarb Lip Sync's TSV and JSON formats (Rhubarb's
                   own shapes A-H, X, from the rhubarb phoneme table, whatever the inventory)
         cues_textgrid         visemes.TextGrid: tiers "visemes" (the session inventory) and
                   "phones", for Praat and the tools that read TextGrids

Method (the paper, section "speech animation"): phones become visemes through the inventory's
phoneme table (`visemesh.speech.phonemes`), consecutive equal visemes merge, and a keyframe sits at the
first frame of each viseme (the first frame at or after its start). Between two keyframes the
weight moves from one viseme to the next with an easing from `INTERPOLATIONS`: ``sine`` (the
paper's w = (1 - cos(pi u)) / 2, the default), ``linear``, ``cubic`` (the Hermite smoothstep
3u^2 - 2u^3). ``cohen-massaro`` instead gives every segment a dominance function (Cohen and
Massaro 1993): 1 inside the segment, decaying as exp(-rate * distance) outside it, and each
frame's weights are the visemes' summed dominances normalised to 1, so neighbouring segments
co-articulate.

Flicker: a viseme segment shorter than ``min_segment_frames`` frames is merged into its longer
neighbour before keyframes are placed (shortest first, until none is left), so no keyframe
interval is under that length and no shape flashes for a frame. Cohen-Massaro needs the same
merge less (dominances overlap), but it is applied too so both methods see the same segments.

`check` refuses, before anything runs, an inventory that does not parse or whose phoneme table
maps phones to visemes it does not list (`visemesh.speech.visemes.check_coverage`).
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import InputError, Stage, StageContext

from visemesh.formats import write_json
from visemesh.speech.labels import write_textgrid
from stages.params_check import check_params
from visemesh.speech.phonemes import PHONES, TABLES
from visemesh.rendering.plots import figure, save_png
from visemesh.speech.visemes import INVENTORIES, check_coverage, inventory_table

VERSION = 1


@dataclass(frozen=True)
class Params:
    min_segment_frames: float = 1.5     # shorter viseme segments merge into a neighbour
    dominance_rate_per_s: float = 25.0  # cohen-massaro: exp(-rate * s) outside a segment

    def __post_init__(self) -> None:
        # 0 frames: no merging.
        check_params(self, non_negative=("min_segment_frames",), positive=("dominance_rate_per_s",))


def ease_sine(u: np.ndarray) -> np.ndarray:
    """The paper's sine interpolation, (1 - cos(pi u)) / 2: slow in, slow out."""
    return (1.0 - np.cos(np.pi * u)) / 2.0


def ease_linear(u: np.ndarray) -> np.ndarray:
    return u


def ease_cubic(u: np.ndarray) -> np.ndarray:
    """Cubic Hermite with zero slope at both keyframes (smoothstep)."""
    return u * u * (3.0 - 2.0 * u)


INTERPOLATIONS = {"sine": ease_sine, "linear": ease_linear, "cubic": ease_cubic,
                  "cohen-massaro": None}


def viseme_segments(phones: list[dict], table: dict[str, str]) -> list[dict]:
    """Phones -> viseme segments {start_s, end_s, viseme, phones}, equal neighbours merged."""
    out: list[dict] = []
    for p in phones:
        if p["phone"] not in table:
            raise InputError(f"phones.json: phone {p['phone']!r} at {p['start_s']:.3f} s is not "
                             f"an internal phone; expected one of {' '.join(PHONES)}")
        viseme = table[p["phone"]]
        if out and out[-1]["viseme"] == viseme:
            out[-1]["end_s"] = p["end_s"]
            out[-1]["phones"].append(p["phone"])
        else:
            out.append({"start_s": p["start_s"], "end_s": p["end_s"], "viseme": viseme,
                        "phones": [p["phone"]]})
    return out


def merge_short(segments: list[dict], min_s: float) -> list[dict]:
    """Merge segments shorter than ``min_s`` into their longer neighbour, shortest first."""
    segs = [dict(s, phones=list(s["phones"])) for s in segments]
    while len(segs) > 1:
        lengths = [s["end_s"] - s["start_s"] for s in segs]
        i = int(np.argmin(lengths))
        if lengths[i] >= min_s:
            break
        if i == 0:
            j = 1
        elif i == len(segs) - 1:
            j = i - 1
        else:
            j = i - 1 if lengths[i - 1] >= lengths[i + 1] else i + 1
        keep, gone = segs[j], segs[i]
        keep["start_s"], keep["end_s"] = min(keep["start_s"], gone["start_s"]), max(keep["end_s"], gone["end_s"])
        keep["phones"] = (gone["phones"] + keep["phones"]) if i < j else (keep["phones"] + gone["phones"])
        del segs[i]
        # The merge may have made two equal visemes neighbours: join them.
        k = 1
        while k < len(segs):
            if segs[k]["viseme"] == segs[k - 1]["viseme"]:
                segs[k - 1]["end_s"] = segs[k]["end_s"]
                segs[k - 1]["phones"] += segs[k]["phones"]
                del segs[k]
            else:
                k += 1
    return segs


def keyframes(segments: list[dict], fps: float) -> list[dict]:
    """A keyframe at the first frame at or after each segment's start; on a shared frame the
    later segment wins (the earlier lasted less than a frame)."""
    keys: list[dict] = []
    for s in segments:
        frame = int(math.ceil(s["start_s"] * fps - 1e-9))
        key = {"frame": frame, "time_s": round(frame / fps, 6), "viseme": s["viseme"],
               "phones": s["phones"], "start_s": s["start_s"]}
        if keys and keys[-1]["frame"] == frame:
            keys[-1] = key
        else:
            keys.append(key)
    return keys


def keyframe_weights(keys: list[dict], n_frames: int, visemes: list[str], ease) -> np.ndarray:
    """(n_frames, n_visemes) float32: one-hot at each keyframe, eased in between."""
    column = {v: i for i, v in enumerate(visemes)}
    weights = np.zeros((n_frames, len(visemes)), np.float64)
    if not keys:
        return weights.astype(np.float32)
    frames = np.arange(n_frames)
    first = keys[0]
    weights[frames < first["frame"], column[first["viseme"]]] = 1.0
    for a, b in zip(keys, keys[1:]):
        inside = (frames >= a["frame"]) & (frames < b["frame"])
        u = (frames[inside] - a["frame"]) / (b["frame"] - a["frame"])
        w = ease(u)
        weights[inside, column[a["viseme"]]] += 1.0 - w
        weights[inside, column[b["viseme"]]] += w
    last = keys[-1]
    weights[frames >= last["frame"], column[last["viseme"]]] = 1.0
    return weights.astype(np.float32)


def dominance_weights(segments: list[dict], n_frames: int, fps: float, visemes: list[str],
                      rate_per_s: float) -> np.ndarray:
    """Cohen and Massaro (1993) dominance blending: (n_frames, n_visemes) float32.

    Dominance of a segment: 1 on [start, end], exp(-rate * distance to the segment) outside.
    """
    column = {v: i for i, v in enumerate(visemes)}
    t = np.arange(n_frames)[:, None] / fps
    starts = np.array([s["start_s"] for s in segments])[None, :]
    ends = np.array([s["end_s"] for s in segments])[None, :]
    distance = np.maximum(starts - t, 0.0) + np.maximum(t - ends, 0.0)
    dominance = np.exp(-rate_per_s * distance)
    onehot = np.zeros((len(segments), len(visemes)))
    onehot[np.arange(len(segments)), [column[s["viseme"]] for s in segments]] = 1.0
    weights = dominance @ onehot
    return (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32)


def timeline_weights(phones: list[dict], table: dict[str, str], visemes: list[str], fps: float,
                     interpolation: str = "sine",
                     params: Params = Params()) -> tuple[np.ndarray, list[dict], list[dict]]:
    """The whole method: (weights (n_frames, n_visemes) float32, keyframes, segments)."""
    if interpolation not in INTERPOLATIONS:
        raise InputError(f"render.interpolation {interpolation!r} is unknown; use one of "
                         f"{', '.join(INTERPOLATIONS)}")
    if fps <= 0:
        raise InputError(f"render.fps must be positive, got {fps}")
    if not phones:
        raise InputError("phones.json is empty; segment the speech first")
    duration = phones[-1]["end_s"]
    n_frames = int(math.ceil(duration * fps - 1e-9))
    segments = merge_short(viseme_segments(phones, table), params.min_segment_frames / fps)
    keys = keyframes(segments, fps)
    if interpolation == "cohen-massaro":
        weights = dominance_weights(segments, n_frames, fps, visemes, params.dominance_rate_per_s)
    else:
        weights = keyframe_weights(keys, n_frames, visemes, INTERPOLATIONS[interpolation])
    return weights, keys, segments


# --- exports ---------------------------------------------------------------------------------

def rhubarb_cues(phones: list[dict], min_s: float) -> list[dict]:
    """Mouth cues {start, end, value} in Rhubarb's shapes (A-H, X)."""
    segs = merge_short(viseme_segments(phones, TABLES["rhubarb"]), min_s)
    return [{"start": round(s["start_s"], 2), "end": round(s["end_s"], 2), "value": s["viseme"]}
            for s in segs]


def rhubarb_tsv(cues: list[dict]) -> str:
    """Rhubarb's TSV: one ``start<TAB>shape`` line per cue, then the end as X."""
    lines = [f"{c['start']:.2f}\t{c['value']}" for c in cues]
    if cues:
        lines.append(f"{cues[-1]['end']:.2f}\tX")
    return "\n".join(lines) + "\n"


def cue_tiers(segments: list[dict], phones: list[dict]) -> list[tuple[str, list[tuple]]]:
    """The TextGrid tiers of the cues: "visemes" and "phones", empty intervals left out."""
    tiers = []
    for name, rows in (("visemes", [(s["start_s"], s["end_s"], s["viseme"]) for s in segments]),
                       ("phones", [(p["start_s"], p["end_s"], p["phone"]) for p in phones])):
        tiers.append((name, [(a, b, v) for a, b, v in rows if b > a]))
    return tiers


def plot(path: Path, weights: np.ndarray, fps: float, visemes: list[str],
         audio: tuple[np.ndarray, int] | None) -> None:
    """The weights over the waveform, one line per viseme that is ever used."""
    fig = figure(12, 4)
    axis = fig.subplots()
    t = np.arange(len(weights)) / fps
    if audio is not None:
        samples, rate = audio
        mono = samples.mean(axis=1) if samples.ndim == 2 else samples
        peak = float(np.abs(mono).max()) or 1.0
        axis.plot(np.arange(len(mono)) / rate, 0.5 + 0.5 * mono / peak, color="0.8", lw=0.3)
    for i, name in enumerate(visemes):
        if weights[:, i].max() > 0:
            axis.plot(t, weights[:, i], lw=1.0, label=name)
    axis.set_xlabel("time (s)")
    axis.set_ylabel("blend weight")
    axis.set_ylim(-0.02, 1.02)
    axis.legend(loc="upper right", ncol=8, fontsize=7)
    fig.tight_layout()
    save_png(fig, path)


# --- the stage -------------------------------------------------------------------------------

def inventory_of(value: str | Path | None,
                 captured: tuple[str, ...] | list[str] | None = None) -> dict[str, str]:
    """An inventory's phone -> viseme table, checked to map only onto captured visemes.

    value    : the ``inventory`` input: a built-in name or a TOML file's Path.
    captured : the session's visemes (the mapping's items); default: the inventory's own.
    """
    if value is None:
        raise InputError("[session] visemes is empty; name a built-in inventory "
                         f"({', '.join(INVENTORIES)}) or a TOML file")
    visemes, _, table = inventory_table(value)
    check_coverage(table, visemes if captured is None else captured, str(value))
    return table


def check(inputs: Mapping[str, Any], setting: Callable[[str], Any], params: Params) -> None:
    """Refuse an inventory that does not parse or does not cover its own phoneme table."""
    inventory_of(inputs.get("inventory"))


def run(ctx: StageContext, params: Params) -> None:
    fps = float(ctx.setting("render.fps"))
    interpolation = ctx.setting("render.interpolation")
    # The mapping's items are the inventory's visemes; their order is the weights' columns.
    captured = list(ctx.items("visemes"))
    table = inventory_of(ctx.input("inventory"), captured)
    phones = json.loads(Path(ctx.input("phones")).read_text(encoding="utf-8"))
    weights, keys, segments = timeline_weights(phones, table, captured, fps, interpolation, params)
    duration = phones[-1]["end_s"]
    np.save(ctx.output("weights"), weights)
    write_json(ctx.output("timeline"), {
        "fps": fps, "interpolation": interpolation, "duration_s": duration,
        "n_frames": int(len(weights)), "visemes": captured,
        "keyframes": [{k: key[k] for k in ("frame", "time_s", "viseme", "phones")} for key in keys],
        "segments": [{"start_s": s["start_s"], "end_s": s["end_s"], "viseme": s["viseme"]}
                     for s in segments],
    })
    cues = rhubarb_cues(phones, params.min_segment_frames / fps)
    ctx.output("cues_tsv").write_text(rhubarb_tsv(cues), encoding="utf-8")
    audio_path = ctx.input("audio")
    write_json(ctx.output("cues_json"), {
        "metadata": {"soundFile": Path(audio_path).name if audio_path else "",
                     "duration": round(duration, 2)},
        "mouthCues": cues})
    write_textgrid(ctx.output("cues_textgrid"), cue_tiers(segments, phones), duration)
    audio = None
    if audio_path and Path(audio_path).exists():
        from visemesh.speech.audio import read_audio
        audio = read_audio(audio_path)
    plot(ctx.output("plot"), weights, fps, captured, audio)
    ctx.log.info("%d keyframes, %d frames at %g fps (%s)", len(keys), len(weights), fps,
                 interpolation)


STAGE = Stage(
    name="timeline", version=VERSION, params=Params, run=run,
    inputs={"phones": "segment.phones", "audio": "session:speech.audio",
            "inventory": "session:session.visemes"},
    outputs={"weights": "weights.npy", "timeline": "timeline.json", "plot": "timeline.png",
             "cues_tsv": "mouth_cues.tsv", "cues_json": "mouth_cues.json",
             "cues_textgrid": "visemes.TextGrid"},
    settings=("render.fps", "render.interpolation"),
    publish={"timeline": "timeline.json", "plot": "timeline.png", "cues_tsv": "mouth_cues.tsv",
             "cues_json": "mouth_cues.json", "cues_textgrid": "visemes.TextGrid"},
    tools=("matplotlib", "praatio"),
    check=check,
)
