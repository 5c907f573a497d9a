"""The viseme timeline: phones -> viseme segments -> keyframes -> per-frame blend weights.

`timeline_weights` is the whole method of the timeline stage (`stages.timeline` describes it):
`viseme_segments` maps phones through an inventory's table, `merge_short` removes flicker,
`keyframes` places a keyframe per segment, and `keyframe_weights` (an easing from
`INTERPOLATIONS`) or `dominance_weights` (Cohen and Massaro 1993) gives the weights, an
(n_frames, n_visemes) float32 array whose rows sum to 1. `plot` draws them over the waveform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import InputError
from visemesh.params_check import check_params
from visemesh.rendering.plots import figure, save_png
from visemesh.speech.phonemes import PHONES


@dataclass(frozen=True)
class Params:
    min_segment_frames: float = 1.5  # shorter viseme segments merge into a neighbour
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


INTERPOLATIONS = {
    "sine": ease_sine,
    "linear": ease_linear,
    "cubic": ease_cubic,
    "cohen-massaro": None,
}


# The lips shut (P, B, M) or the lower lip on the upper teeth (F, V): the shapes viewers miss
# first when lip-sync drops them, so each of these phones reaches its viseme's full weight.
CLOSURE_PHONES = ("P", "B", "M", "F", "V")


def viseme_segments(phones: list[dict], table: dict[str, str]) -> list[dict]:
    """Phones -> viseme segments {start_s, end_s, viseme, phones, closures}, equal neighbours
    merged; `closures` holds the [start_s, end_s] of each closure phone in it (CLOSURE_PHONES,
    mapped to the segment's own viseme)."""
    out: list[dict] = []
    for p in phones:
        if p["phone"] not in table:
            raise InputError(
                f"phones.json: phone {p['phone']!r} at {p['start_s']:.3f} s is not "
                f"an internal phone; expected one of {' '.join(PHONES)}"
            )
        viseme = table[p["phone"]]
        if not (out and out[-1]["viseme"] == viseme):
            out.append(
                {
                    "start_s": p["start_s"],
                    "end_s": p["end_s"],
                    "viseme": viseme,
                    "phones": [],
                    "closures": [],
                }
            )
        seg = out[-1]
        seg["end_s"] = p["end_s"]
        seg["phones"].append(p["phone"])
        if p["phone"] in CLOSURE_PHONES:
            seg["closures"].append([p["start_s"], p["end_s"]])
    return out


def merge_short(segments: list[dict], min_s: float) -> list[dict]:
    """Merge segments shorter than ``min_s`` into their longer neighbour, shortest first; a
    segment with a closure (`viseme_segments`) is never merged away, however short."""
    segs = [
        dict(s, phones=list(s["phones"]), closures=[list(c) for c in s.get("closures", [])])
        for s in segments
    ]
    while len(segs) > 1:
        lengths = [np.inf if s["closures"] else s["end_s"] - s["start_s"] for s in segs]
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
        keep["start_s"], keep["end_s"] = (
            min(keep["start_s"], gone["start_s"]),
            max(keep["end_s"], gone["end_s"]),
        )
        keep["phones"] = (
            (gone["phones"] + keep["phones"]) if i < j else (keep["phones"] + gone["phones"])
        )
        keep["closures"] = sorted(keep["closures"] + gone["closures"])
        del segs[i]
        # The merge may have made two equal visemes neighbours: join them.
        k = 1
        while k < len(segs):
            if segs[k]["viseme"] == segs[k - 1]["viseme"]:
                segs[k - 1]["end_s"] = segs[k]["end_s"]
                segs[k - 1]["phones"] += segs[k]["phones"]
                segs[k - 1]["closures"] += segs[k]["closures"]
                del segs[k]
            else:
                k += 1
    return segs


def keyframes(segments: list[dict], fps: float) -> list[dict]:
    """A keyframe at the first frame at or after each segment's start (the paper's rule); on a
    shared frame the later segment wins (the earlier lasted less than a frame).

    Closures (`viseme_segments`) are kept: a segment with closures has its keyframes at the
    first frame at or after each closure phone's start (its viseme held at full weight from
    one to the next) rather than at its start, and such a keyframe is not overwritten: a later
    segment that wants the same frame takes the next one. So every P, B, M, F, V reaches its
    viseme's full weight within a frame of its span, also when it shares a frame with the next
    phone (a 37 ms P before a vowel).
    """
    wanted = []
    for s in segments:
        base = {"viseme": s["viseme"], "phones": s["phones"], "start_s": s["start_s"]}
        if s.get("closures"):
            for a, _ in s["closures"]:
                wanted.append(dict(base, at_s=a, closure=True))
        else:
            wanted.append(dict(base, at_s=s["start_s"], closure=False))
    keys: list[dict] = []
    for w in wanted:
        frame = int(math.ceil(w["at_s"] * fps - 1e-9))
        if keys and frame <= keys[-1]["frame"]:
            if keys[-1]["closure"]:
                if keys[-1]["viseme"] == w["viseme"]:
                    continue  # the same closure held: nothing to add
                frame = keys[-1]["frame"] + 1
            else:
                keys.pop()  # the paper's rule: the later wins
                if keys and frame <= keys[-1]["frame"]:
                    frame = keys[-1]["frame"] + 1
        keys.append(
            {
                "frame": frame,
                "time_s": round(frame / fps, 6),
                "viseme": w["viseme"],
                "phones": w["phones"],
                "start_s": w["start_s"],
                "closure": w["closure"],
            }
        )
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


def dominance_weights(
    segments: list[dict], n_frames: int, fps: float, visemes: list[str], rate_per_s: float
) -> np.ndarray:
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


def missed_closures(
    phones: list[dict], weights: np.ndarray, table: dict[str, str], visemes: list[str], fps: float
) -> list[dict]:
    """The closure phones (CLOSURE_PHONES) whose viseme reaches full weight (0.999) on no frame
    from a frame before their start to a frame after their end: [] when none is missed."""
    column = {v: i for i, v in enumerate(visemes)}
    missed = []
    for p in phones:
        if p["phone"] not in CLOSURE_PHONES:
            continue
        first = max(int(math.ceil((p["start_s"] - 1 / fps) * fps - 1e-9)), 0)
        last = min(int(math.floor((p["end_s"] + 1 / fps) * fps + 1e-9)), len(weights) - 1)
        span = weights[first : last + 1, column[table[p["phone"]]]]
        if not len(span) or span.max() < 0.999:
            missed.append(p)
    return missed


def timeline_weights(
    phones: list[dict],
    table: dict[str, str],
    visemes: list[str],
    fps: float,
    interpolation: str = "sine",
    params: Params = Params(),
) -> tuple[np.ndarray, list[dict], list[dict]]:
    """The whole method: (weights (n_frames, n_visemes) float32, keyframes, segments).

    interpolation : a name from `INTERPOLATIONS`.  params : the timeline stage's Params.
    """
    if interpolation not in INTERPOLATIONS:
        raise InputError(
            f"render.interpolation {interpolation!r} is unknown; use one of "
            f"{', '.join(INTERPOLATIONS)}"
        )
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
        column = {v: i for i, v in enumerate(visemes)}
        for k in keys:  # dominances overlap everywhere: the closures' frames made whole
            if k["closure"] and k["frame"] < n_frames:
                weights[k["frame"]] = 0.0
                weights[k["frame"], column[k["viseme"]]] = 1.0
    else:
        weights = keyframe_weights(keys, n_frames, visemes, INTERPOLATIONS[interpolation])
    return weights, keys, segments


def plot(
    path: Path,
    weights: np.ndarray,
    fps: float,
    visemes: list[str],
    audio: tuple[np.ndarray, int] | None,
) -> None:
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
