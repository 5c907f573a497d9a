"""The viseme timeline: per-frame blend weights of the captured visemes, from the phones.

Inputs:  phones    segment.phones (contiguous ARPAbet phones with times)
         audio     session:speech.audio (only drawn under the weights in the plot)
         inventory session:session.visemes, the viseme inventory: a built-in name ("mpeg4") or
                   a TOML file, whose bytes are in the key (its phoneme table decides the weights)
Settings: render.fps, render.interpolation
Outputs: weights   weights.npy, (n_frames, n_visemes) float32, columns in the order of the
                   session's visemes, rows sum to 1, n_frames = ceil(duration_s * fps), frame i
                   at time i / fps
         timeline  timeline.json: keyframes {time_s, frame, viseme, phones, closure}, fps, method
         plot      timeline.png: the weights over the waveform
         cues_tsv, cues_json   mouth cues in Rhubarb Lip Sync's TSV and JSON formats (Rhubarb's
                   own shapes A-H, X, from the rhubarb phoneme table, whatever the inventory)
         cues_textgrid         visemes.TextGrid: tiers "visemes" (the session inventory) and
                   "phones", for Praat and the tools that read TextGrids

Method (the paper, section "speech animation"): phones become visemes through the inventory's
phoneme table (`visemesh.speech.phonemes`), consecutive equal visemes merge, and a keyframe sits
at the first frame of each viseme (the first frame at or after its start); a closure phone (P,
B, M, F, V) keeps a keyframe of its own that no later segment overwrites (docs/method.md,
step 4), so each reaches its viseme's full weight. Between two keyframes
the weight moves from one viseme to the next with an easing from `INTERPOLATIONS`: ``sine`` (the
paper's w = (1 - cos(pi u)) / 2, the default), ``linear``, ``cubic`` (the Hermite smoothstep
3u^2 - 2u^3). ``cohen-massaro`` instead gives every segment a dominance function (Cohen and
Massaro 1993): 1 inside the segment, decaying as exp(-rate * distance) outside it, and each
frame's weights are the visemes' summed dominances normalised to 1, so neighbouring segments
co-articulate.

Flicker: a viseme segment shorter than ``min_segment_frames`` frames is merged into its longer
neighbour before keyframes are placed (shortest first, until none is left), so no keyframe
interval is under that length and no shape flashes for a frame, closures excepted (a P of
37 ms still shuts the lips, for at least a frame). Cohen-Massaro needs the same
merge less (dominances overlap), but it is applied too so both methods see the same segments.
The method is `visemesh.speech.timeline.timeline_weights`, the exports `visemesh.speech.cues`.

`check` refuses, before anything runs, an inventory that does not parse or whose phoneme table
maps phones to visemes it does not list (`visemesh.speech.visemes.check_coverage`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pipeline import Stage, StageContext
from visemesh.artefacts import read_phones, write_weights
from visemesh.formats import write_json
from visemesh.speech.audio import read_audio
from visemesh.speech.cues import cue_tiers, rhubarb_cues, rhubarb_tsv
from visemesh.speech.labels import write_textgrid
from visemesh.speech.timeline import Params, plot, timeline_weights
from visemesh.speech.visemes import inventory_of

VERSION = 2  # bump when the same inputs and params would give other bytes


def check(inputs: Mapping[str, Any], setting: Callable[[str], Any], params: Params) -> None:
    """Refuse an inventory that does not parse or does not cover its own phoneme table."""
    inventory_of(inputs.get("inventory"))


def run(ctx: StageContext, params: Params) -> None:
    fps = float(ctx.setting("render.fps"))
    interpolation = ctx.setting("render.interpolation")
    # The mapping's items are the inventory's visemes; their order is the weights' columns.
    captured = list(ctx.items("visemes"))
    table = inventory_of(ctx.input("inventory"), captured)
    phones = read_phones(ctx.input("phones"))
    weights, keys, segments = timeline_weights(phones, table, captured, fps, interpolation, params)
    duration = phones[-1]["end_s"]
    write_weights(ctx.output("weights"), weights)
    write_json(
        ctx.output("timeline"),
        {
            "fps": fps,
            "interpolation": interpolation,
            "duration_s": duration,
            "n_frames": int(len(weights)),
            "visemes": captured,
            "keyframes": [
                {k: key[k] for k in ("frame", "time_s", "viseme", "phones", "closure")}
                for key in keys
            ],
            "segments": [
                {"start_s": s["start_s"], "end_s": s["end_s"], "viseme": s["viseme"]}
                for s in segments
            ],
        },
    )
    cues = rhubarb_cues(phones, params.min_segment_frames / fps)
    ctx.output("cues_tsv").write_text(rhubarb_tsv(cues), encoding="utf-8")
    audio_path = ctx.input("audio")
    write_json(
        ctx.output("cues_json"),
        {
            "metadata": {
                "soundFile": Path(audio_path).name if audio_path else "",
                "duration": round(duration, 2),
            },
            "mouthCues": cues,
        },
    )
    write_textgrid(ctx.output("cues_textgrid"), cue_tiers(segments, phones), duration)
    audio = None
    if audio_path and Path(audio_path).exists():
        audio = read_audio(audio_path)
    plot(ctx.output("plot"), weights, fps, captured, audio)
    ctx.log.info(
        "%d keyframes, %d frames at %g fps (%s)", len(keys), len(weights), fps, interpolation
    )


STAGE = Stage(
    name="timeline",
    version=VERSION,
    params=Params,
    run=run,
    inputs={
        "phones": "segment.phones",
        "audio": "session:speech.audio",
        "inventory": "session:session.visemes",
    },
    outputs={
        "weights": "weights.npy",
        "timeline": "timeline.json",
        "plot": "timeline.png",
        "cues_tsv": "mouth_cues.tsv",
        "cues_json": "mouth_cues.json",
        "cues_textgrid": "visemes.TextGrid",
    },
    settings=("render.fps", "render.interpolation"),
    publish={
        "timeline": "timeline.json",
        "plot": "timeline.png",
        "cues_tsv": "mouth_cues.tsv",
        "cues_json": "mouth_cues.json",
        "cues_textgrid": "visemes.TextGrid",
    },
    tools=("matplotlib", "praatio"),
    check=check,
)
