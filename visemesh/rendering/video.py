"""The rendered frames and the speech as one browser-playable MP4: H.264 + AAC through PyAV.

PyAV drives FFmpeg's libx264 and native AAC encoder. Frame-accuracy: the video stream's time
base is 1/fps and frame i has pts i, so frame i is shown from t = i / fps (frame 0 at t = 0, no
B-frame delay in the timestamps the player sees); the audio starts at t = 0 too and keeps its
own length. RGB -> YUV uses the BT.709 matrix, tagged in the stream, so players do not fall back
to BT.601 and shift the skin tones. The bytes depend only on the frames, the audio and the
parameters: x264 runs on one thread without its AVX-512 code.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import InputError
from visemesh.params_check import check_params
from visemesh.speech.audio import read_audio
from visemesh.texture.images import read_png

# libx264's threads, fixed: with several threads the bytes can depend on the scheduling (a
# loaded machine gave other bytes now and then), and a count that followed the machine's
# cores would change them from one machine to the next. One thread leaves the encoder no
# schedule to depend on.
ENCODER_THREADS = 1

# x264's flag for its AVX-512 code (x264.h: X264_CPU_AVX512), left out: it is the one code
# path valgrind cannot check for reads of uninitialised memory, and x264 gives the same bytes
# without it.
X264_CPU_AVX512 = 1 << 16

# The sample rates the AAC encoder takes; the audio is resampled to 48 kHz otherwise.
AAC_RATES = (96000, 88200, 64000, 48000, 44100, 32000, 24000, 22050, 16000, 12000, 11025, 8000)


@dataclass(frozen=True)
class Params:
    crf: int = 18  # x264 constant rate factor: 18 ~ visually lossless
    preset: str = "medium"  # x264 speed/size trade-off
    audio_kbps: int = 128

    def __post_init__(self) -> None:
        # x264's range for 8-bit video, and its presets (x264 --help)
        check_params(
            self,
            counts=("audio_kbps",),
            ranges={"crf": (0, 51)},
            choices={
                "preset": (
                    "ultrafast",
                    "superfast",
                    "veryfast",
                    "faster",
                    "fast",
                    "medium",
                    "slow",
                    "slower",
                    "veryslow",
                    "placebo",
                )
            },
        )


def encoder_audio(path: Path) -> tuple[np.ndarray, int, str]:
    """The speech as the AAC encoder takes it: (channels, n_samples) float32 in [-1, 1], the
    sample rate in Hz and the layout ("mono", "stereo"; more channels are mixed to mono).
    Decoded by `visemesh.speech.audio.read_audio`, the reader segment and timeline use, with
    its scaling: InputError (one line, naming the file) when it cannot be decoded or holds no
    audio."""
    samples, rate = read_audio(path)
    if samples.shape[1] > 2:
        samples = samples.mean(axis=1, keepdims=True)
    layout = "mono" if samples.shape[1] == 1 else "stereo"
    return np.ascontiguousarray(samples.T, np.float32), int(rate), layout


def frame_files(folder: Path) -> list[Path]:
    """frame_00000.png ... in order; InputError when there are none or numbers are missing."""
    files = sorted(Path(folder).glob("frame_*.png"))
    if not files:
        raise InputError(f"{folder}: no frame_*.png frames; run render (with frame_format = png)")
    expected = [f"frame_{i:05d}.png" for i in range(len(files))]
    if [f.name for f in files] != expected:
        missing = sorted(set(expected) - {f.name for f in files})[:3]
        raise InputError(
            f"{folder}: frames are not numbered 0..{len(files) - 1} (missing "
            f"{missing}); re-run render"
        )
    return files


def read_frame(path: Path) -> np.ndarray:
    """A PNG frame -> (h, w, 3) uint8, via OpenImageIO."""
    pixels = read_png(path, fix="re-run render")
    if pixels.shape[2] < 3:
        raise InputError(f"{path}: an RGB frame expected, got shape {pixels.shape}; re-run render")
    return np.ascontiguousarray(pixels[..., :3])


def x264_cpu_flags() -> int | None:
    """The CPU features x264 would use here, less AVX-512; None where the libx264 that PyAV
    loaded cannot be found (a PyAV built against the system's FFmpeg: x264 then chooses)."""
    import ctypes

    import av

    libs = Path(av.__file__).resolve().parent.parent / "av.libs"
    for lib in sorted(libs.glob("libx264*.so*")):
        detect = ctypes.CDLL(str(lib)).x264_cpu_detect  # the library libavcodec loaded
        detect.restype = ctypes.c_uint32
        return int(detect()) & ~X264_CPU_AVX512
    return None


def encode_video(
    out_path: Path,
    frames: list[np.ndarray] | Any,
    fps: int,
    audio: np.ndarray | None,
    rate: int,
    layout: str,
    params: Params,
) -> dict[str, Any]:
    """Write an H.264 + AAC MP4.

    frames : iterable of (h, w, 3) uint8 sRGB frames (h, w even).  fps : frames per second.
    audio  : (channels, n) float32 or None (`encoder_audio`).  Returns a summary for the report.
    """
    import av

    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise InputError("no frames to encode; the timeline has zero frames")
    h, w = first.shape[:2]
    if h % 2 or w % 2:
        raise InputError(
            f"frames are {w}x{h}; yuv420p needs even sizes: set render.size to "
            f"even numbers, e.g. [{w + w % 2}, {h + h % 2}]"
        )
    options = {"movflags": "+faststart"}
    n = 0
    with av.open(str(out_path), mode="w", format="mp4", options=options) as container:
        video = container.add_stream("libx264", rate=Fraction(fps))
        video.width, video.height, video.pix_fmt = w, h, "yuv420p"
        video.time_base = Fraction(1, fps)
        cc = video.codec_context
        cc.options = {"crf": str(params.crf), "preset": params.preset}
        cpu_flags = x264_cpu_flags()
        if cpu_flags is not None:
            cc.options = {**cc.options, "x264-params": f"asm={cpu_flags}"}
        cc.thread_count = ENCODER_THREADS
        cc.colorspace, cc.color_primaries, cc.color_trc, cc.color_range = 1, 1, 13, 1
        astream = None
        if audio is not None:
            out_rate = rate if rate in AAC_RATES else 48000
            astream = container.add_stream("aac", rate=out_rate, layout=layout)
            astream.bit_rate = params.audio_kbps * 1000
        for img in _chain(first, frames):
            if img.shape[:2] != (h, w):
                raise InputError(
                    f"frame {n} is {img.shape[1]}x{img.shape[0]}, frame 0 is {w}x{h}; re-run render"
                )
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img[..., :3]), format="rgb24")
            frame = frame.reformat(format="yuv420p", dst_colorspace="ITU709")
            frame.pts = n
            frame.time_base = Fraction(1, fps)
            container.mux(video.encode(frame))
            n += 1
        container.mux(video.encode(None))
        n_samples = 0
        if astream is not None:
            n_samples = _encode_audio(container, astream, audio, rate)
    return {
        "frames": n,
        "fps": fps,
        "size": [w, h],
        "video_s": n / fps,
        "audio_s": (n_samples / rate) if audio is not None else None,
        "video_codec": "h264 (libx264, yuv420p)",
        "audio_codec": "aac" if audio is not None else None,
    }


def _chain(first: np.ndarray, rest: Any):
    yield first
    yield from rest


def _encode_audio(container: Any, stream: Any, audio: np.ndarray, rate: int) -> int:
    """Feed planar float audio through a resampler into the AAC encoder; returns input samples."""
    import av

    layout = stream.layout.name
    resampler = av.AudioResampler(format="fltp", layout=layout, rate=stream.rate)
    chunk = 4096
    for start in range(0, audio.shape[1], chunk):
        part = np.ascontiguousarray(audio[:, start : start + chunk])
        frame = av.AudioFrame.from_ndarray(part, format="fltp", layout=layout)
        frame.sample_rate = rate
        frame.pts = start
        frame.time_base = Fraction(1, rate)
        for out in resampler.resample(frame):
            container.mux(stream.encode(out))
    for out in resampler.resample(None):
        container.mux(stream.encode(out))
    container.mux(stream.encode(None))
    return int(audio.shape[1])


def probe(path: Path) -> dict[str, Any]:
    """What a player sees in an MP4: per stream codec, start time and duration in seconds, and
    the number of video frames (decoded).  For tests and the report."""
    import av

    out: dict[str, Any] = {}
    with av.open(str(path)) as c:
        for s in c.streams:
            info = {
                "codec": s.codec_context.name,
                "start_s": float(s.start_time * s.time_base) if s.start_time is not None else None,
                "duration_s": float(s.duration * s.time_base) if s.duration else None,
            }
            if s.type == "video":
                info.update(
                    pix_fmt=s.codec_context.pix_fmt,
                    width=s.codec_context.width,
                    height=s.codec_context.height,
                    profile=s.codec_context.profile,
                )
            out[s.type] = info
        if "video" in out:
            c.seek(0)
            pts = [f.pts for f in c.decode(video=0)]
            out["video"]["frames"] = len(pts)
            out["video"]["first_pts"] = pts[0] if pts else None
    return out
