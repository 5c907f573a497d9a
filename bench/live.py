"""Benchmark the live mode (issue 24): recordings streamed at their real rate through the live
path, cues over the WebSocket to a client that answers each as the page does.

For each recording of ../shared/data/speech (LibriVox utterances, the MFA recordings): the
offline alignment with its transcript gives each phone's true start; the live path
(`run_take` on `file_blocks(realtime=True)`, `LiveServer`, a tornado WebSocket client standing in
for the page) recognises it without the transcript. Figures:

- latency: per phone of the offline alignment (silence left out), from its start in the audio
  to the moment a cue of its viseme reached the client (0 where the face already showed that
  viseme; a cue counts if it arrives from 60 ms before the phone to 100 ms after its end, when
  the face would still be seen moving to it); p50 and p95 over the phones that got one, and
  the share that got one;
- agreement: the dominant viseme per frame (mpeg4, 30 frames/s, sine) of the take's timeline
  (its final phones, as `--record` keeps them) against the offline timeline's: the offline
  alignment with the transcript (the truth), and also the offline run as the take had it
  (`visemesh run` on the recording without a transcript; with `--text`, with it);
- closures: the offline P, B, M whose frames (one frame of slack) reach the closed-lips viseme's
  full weight on the take's timeline, for both;
- shown: every 10 ms of the audio, whether the last cue to have reached the client is the
  viseme being said then (no allowance for the lag: what a viewer sees); and the P, B, M that
  got a closed-lips cue while said (the latency's window).

Targets: latency p50 <= 60 ms, p95 <= 100 ms; agreement >= 75 %; every P, B, M closed.

Run: .venv/bin/python bench/live.py [DATA_DIR] [--text] [--settle=SECONDS]

--text: the live path is given the transcript as the text the speaker reads (`visemesh live
--text`); --settle: the live flicker rule's steadiness (`LiveCues`), 0 by default.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from visemesh.devices.audio_input import file_blocks  # noqa: E402
from visemesh.rendering.live_server import LiveListener, LiveServer  # noqa: E402
from visemesh.speech.alignment import Params, segment_audio  # noqa: E402
from visemesh.speech.audio import read_audio  # noqa: E402
from visemesh.speech.live_take import run_take  # noqa: E402
from visemesh.speech.timeline import Params as TimelineParams  # noqa: E402
from visemesh.speech.timeline import timeline_weights  # noqa: E402
from visemesh.speech.visemes import inventory_table  # noqa: E402
from visemesh.speech.voice import to_pcm16  # noqa: E402

FPS = 30.0
BILABIALS = ("P", "B", "M")
WITH_TEXT = "--text" in sys.argv  # the speaker's text given (the transcript), as --text does
SETTLE = float(next((a.split("=")[1] for a in sys.argv if a.startswith("--settle=")), 0.0))


def stream(path: Path, table: dict, folder: Path, text: str | None = None) -> tuple:
    server = LiveServer(folder, {"fps": FPS, "interpolation": "sine", "visemes": []})
    server.start()
    listener = LiveListener(server.port)
    while server.pages == 0:
        time.sleep(0.01)
    take = run_take(
        file_blocks(path, realtime=True),
        table,
        SETTLE,
        on_cue=server.send,
        on_start=server.begin,
        text=text,
    )
    server.end()
    listener.ended.wait(5)
    server.stop()
    return take, server.start_ms, server.cues, listener.received


def latencies(offline: list[dict], cues: list[dict], arrival_s: list[float], table) -> list:
    out = []
    for phone in offline:
        if phone["phone"] == "sil":
            continue
        viseme = table[phone["phone"]]
        before = [c for c, t in zip(cues, arrival_s) if t <= phone["start_s"]]
        if before and before[-1]["viseme"] == viseme:
            out.append(0.0)
            continue
        hits = [
            t - phone["start_s"]
            for c, t in zip(cues, arrival_s)
            if c["viseme"] == viseme and phone["start_s"] - 0.06 <= t <= phone["end_s"] + 0.1
        ]
        out.append(min(hits) if hits else np.inf)
    return out


def shown_agreement(
    offline: list[dict], cues: list[dict], arrival_s: list[float], table: dict, duration_s: float
) -> tuple[int, int]:
    """(moments, those when the face was moving to or showing the viseme being said): every
    10 ms of the audio, the last cue that had reached the client against the offline phone."""
    order = np.argsort(arrival_s, kind="stable")
    times = np.asarray(arrival_s)[order]
    rest = table["sil"]
    same = n = 0
    for t in np.arange(0.0, duration_s, 0.01):
        k = int(np.searchsorted(times, t, side="right"))
        shown = cues[order[k - 1]]["viseme"] if k else rest
        said = next((table[p["phone"]] for p in offline if p["start_s"] <= t < p["end_s"]), rest)
        same, n = same + (shown == said), n + 1
    return same, n


def closed(offline: list[dict], weights: np.ndarray, column: int) -> tuple[int, int]:
    n = hit = 0
    for phone in offline:
        if phone["phone"] not in BILABIALS:
            continue
        n += 1
        first = max(0, int(np.ceil(phone["start_s"] * FPS)) - 1)
        last = min(len(weights) - 1, int(np.floor(phone["end_s"] * FPS)) + 1)
        hit += bool((weights[first : last + 1, column] >= 1 - 1e-6).any())
    return n, hit


def against(ours: list[dict], reference: list[dict], table: dict, visemes: list[str]) -> tuple:
    """(frames whose dominant viseme is the reference's, frames, the reference's P, B, M,
    those closed on ours): the take's phones against a reference's, on their timelines."""
    args = (table, visemes, FPS, "sine", TimelineParams())
    mine, theirs = timeline_weights(ours, *args)[0], timeline_weights(reference, *args)[0]
    n = min(len(mine), len(theirs))
    same = int((mine[:n].argmax(1) == theirs[:n].argmax(1)).sum())
    return (same, n, *closed(reference, mine, visemes.index(table["P"])))


def main(data: Path) -> int:
    visemes, _, table = inventory_table("mpeg4")
    visemes = list(visemes)
    all_latency, agree, frames, n_closures, n_closed = [], 0, 0, 0, 0
    seen_same = seen = 0
    cues_sent, audio_s = [], 0.0
    run_agree = run_frames = run_closures = run_closed = 0
    shown_shut = shown_bilabials = 0
    with tempfile.TemporaryDirectory() as folder:
        for meta_path in sorted(data.glob("*/*.phones.json")):
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            audio = meta_path.parent / meta["audio"]
            pcm = to_pcm16(*read_audio(audio))
            offline, _ = segment_audio(pcm, Params(), meta["transcript"])
            # the offline run on what the take had: no transcript, unless --text gave it
            same_input = offline if WITH_TEXT else segment_audio(pcm, Params())[0]
            text = meta["transcript"] if WITH_TEXT else None
            take, start_ms, cues, received = stream(audio, table, Path(folder), text)
            arrival = [(received.get(c["id"], np.inf) - start_ms) / 1000 for c in cues]
            cues_sent += cues
            audio_s += take.duration_s
            lat = latencies(offline, cues, arrival, table)
            all_latency += lat
            spoken = [p for p in offline if p["phone"] != "sil"]
            shut = [np.isfinite(x) for x, p in zip(lat, spoken) if p["phone"] in BILABIALS]
            shown_shut, shown_bilabials = shown_shut + sum(shut), shown_bilabials + len(shut)
            same, n, c, h = against(take.phones, offline, table, visemes)
            agree, frames = agree + same, frames + n
            n_closures, n_closed = n_closures + c, n_closed + h
            like_run, m, rc, rh = against(take.phones, same_input, table, visemes)
            run_agree, run_frames = run_agree + like_run, run_frames + m
            run_closures, run_closed = run_closures + rc, run_closed + rh
            same_now, moments = shown_agreement(offline, cues, arrival, table, take.duration_s)
            seen_same, seen = seen_same + same_now, seen + moments
            found = np.isfinite(lat)
            shown = np.array(lat)[found] * 1000
            print(
                f"{meta_path.stem.split('.')[0][-28:]:28} {take.duration_s:5.1f} s  cues "
                f"{len(cues):4d}  latency p50 {np.percentile(shown, 50):5.0f} ms p95 "
                f"{np.percentile(shown, 95):5.0f} ms ({found.mean():.0%} of phones)  agreement "
                f"{same / n:.1%} ({like_run / m:.1%} of the run's)  shown "
                f"{same_now / moments:.1%}  P/B/M closed {h}/{c} ({rh}/{rc})"
            )
    lat = np.array(all_latency)
    shown = lat[np.isfinite(lat)] * 1000
    p50, p95 = np.percentile(shown, 50), np.percentile(shown, 95)
    share = agree / frames
    print(
        f"overall: latency p50 {p50:.0f} ms vs <= 60 ({'met' if p50 <= 60 else 'NOT met'}), "
        f"p95 {p95:.0f} ms vs <= 100 ({'met' if p95 <= 100 else 'NOT met'}) over the "
        f"{np.isfinite(lat).mean():.0%} of {len(lat)} phones whose viseme a cue showed; "
        f"agreement {share:.1%} vs >= 75 % ({'met' if share >= 0.75 else 'NOT met'}); "
        f"P/B/M closed {n_closed} of {n_closures} "
        f"({'met' if n_closed == n_closures else 'NOT met'}); {len(cues_sent)} cues in "
        f"{audio_s:.0f} s of audio; the face showed the viseme being said "
        f"{seen_same / seen:.1%} of the time (a figure: the display's lag counts against it)"
    )
    print(
        f"against the offline run on the same input (no transcript{'; --text: with it' if WITH_TEXT else ''}): "
        f"agreement {run_agree / run_frames:.1%}, P/B/M closed {run_closed} of {run_closures}"
    )
    print(
        f"on the face as it was shown: {shown_shut} of {shown_bilabials} P, B, M got a "
        f"closed-lips cue while said (from 60 ms before to 100 ms after)"
    )
    return 0 if p50 <= 60 and p95 <= 100 and share >= 0.75 and n_closed == n_closures else 1


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    sys.exit(main(Path(args[0]) if args else ROOT.parent / "shared" / "data" / "speech"))
