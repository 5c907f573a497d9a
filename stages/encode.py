"""Encode: the rendered frames and the speech into one browser-playable MP4.

Inputs:  frames  frames/frame_00000.png ... (render), sRGB 8-bit RGB, all the same size
         audio   the session's speech recording ([speech] audio), anything FFmpeg decodes
Settings: render.fps
Outputs: video   video.mp4: H.264 (High, yuv420p, BT.709 matrix, sRGB transfer tag) + AAC-LC,
                 "faststart" (index first), so browsers play it while it downloads
         report  encode.json: frame count, fps, audio and video durations, codecs

Method (visemesh/rendering/video.py): PyAV (FFmpeg's libx264 and native AAC encoder). Frame-accuracy: the video stream's time
base is 1/fps and frame i has pts i, so frame i is shown from t = i / fps (frame 0 at t = 0, no
B-frame delay in the timestamps the player sees); the audio starts at t = 0 too and keeps its own
length, which timeline made the frame count match (n_frames = ceil(duration * fps)), so the
two streams end within one frame of each other. RGB -> YUV uses the BT.709 matrix, tagged in the
stream, so players do not fall back to BT.601 and shift the skin tones.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from pipeline import InputError, Stage, StageContext
from visemesh.formats import write_json
from visemesh.rendering.video import Params, encode_video, encoder_audio, frame_files, read_frame
from visemesh.speech.audio import check_audio

VERSION = 5  # bump when the same inputs and params would give other bytes


def check(inputs: dict[str, Any], setting: Any, params: Params) -> None:
    """Refuse, before anything renders, a recording the encoder could not read: the same
    check as segment's (`visemesh.speech.audio.check_audio`)."""
    check_audio(inputs.get("audio"))


def run(ctx: StageContext, params: Params) -> None:
    fps = int(ctx.setting("render.fps"))
    files = frame_files(Path(ctx.input("frames")))
    audio_path = Path(ctx.input("audio"))
    audio, rate, layout = encoder_audio(audio_path)
    expected = math.ceil(audio.shape[1] / rate * fps)
    if abs(expected - len(files)) > 1:
        raise InputError(
            f"{audio_path}: {audio.shape[1] / rate:.3f} s of audio needs {expected} "
            f"frames at {fps} fps, render made {len(files)}; re-run timeline and "
            f"render on this audio"
        )
    summary = encode_video(
        ctx.output("video"), (read_frame(f) for f in files), fps, audio, rate, layout, params
    )
    ctx.log.info("encoded %d frames, %.2f s", summary["frames"], summary["video_s"])
    write_json(
        ctx.output("report"),
        {**summary, "audio_rate_hz": rate, "crf": params.crf, "preset": params.preset},
    )


STAGE = Stage(
    name="encode",
    version=VERSION,
    params=Params,
    inputs={"frames": "render.frames", "audio": "session:speech.audio"},
    outputs={"video": "video.mp4", "report": "encode.json"},
    settings=("render.fps",),
    publish={"video": "video.mp4"},
    tools=("av",),
    check=check,
    run=run,
)
