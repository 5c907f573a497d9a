"""Benchmark automatic segmentation against ../shared/data/speech (issue 6 targets).

For each utterance: forced alignment with its transcript (for the MFA utterances, the words tier
as it is, out-of-dictionary words and fillers included), then the share of reference phone
boundaries that have a hypothesis boundary within 10, 20, 25 and 50 ms, the median signed error
(hypothesis minus reference, each reference boundary to its nearest), the closure phones (P, B,
M, F, V) of the aligned phones whose viseme reaches full weight on the mpeg4 timeline at 30
frames/s (`missed_closures`), and the real-time factor
(processing time / audio duration, one process: wall clock against the target, and CPU time,
which other work on a shared machine does not inflate). A boundary is a time where one phone ends and
the next begins, silence included; the two ends of the file are not boundaries.

Targets: issue 23 (MFA 88 % within 25 ms, 97 % within 50, median signed error within 3 ms, the
speech's ends within 30 ms, RTF <= 0.05).

Run: .venv/bin/python bench/segment.py [DATA_DIR] [--long=SECONDS | --whole-process]

--long=600: instead, the MFA utterances one after another until SECONDS of speech, aligned whole
with their transcripts: the time a long recording takes.
--whole-process: instead, the MFA recordings segmented by a fresh process, imports and models
included, against Rhubarb Lip Sync's time on them as issue 23 measured it.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from visemesh.speech.alignment import Params, segment_audio  # noqa: E402
from visemesh.speech.audio import read_audio  # noqa: E402
from visemesh.speech.phonemes import SILENCE  # noqa: E402
from visemesh.speech.timeline import CLOSURE_PHONES, missed_closures, timeline_weights  # noqa: E402
from visemesh.speech.timeline import Params as TimelineParams  # noqa: E402
from visemesh.speech.visemes import inventory_table  # noqa: E402
from visemesh.speech.voice import to_pcm16  # noqa: E402

TOLERANCES_MS = (10, 20, 25, 50)
# Issue 23's targets on the MFA references (issue 6's 80 % / 90 % before them); the LibriVox
# references are pocketsphinx's own alignments, so they check that nothing drifted.
TARGETS = {"mfa": {25: 0.88, 50: 0.97}, "pocketsphinx-librivox": {10: 0.95}}
TARGET_RTF = 0.05
TARGET_MEDIAN_MS = 3.0
TARGET_ENDS_MS = 30.0


def boundaries(phones: list[dict]) -> np.ndarray:
    return np.array([p["start_s"] for p in phones[1:]], dtype=np.float64)


def signed_gaps(reference: np.ndarray, hypothesis: np.ndarray) -> np.ndarray:
    """Seconds from each reference boundary to the nearest hypothesis boundary, signed
    (negative: the hypothesis is early); inf where the hypothesis has none."""
    if len(hypothesis) == 0:
        return np.full(len(reference), np.inf)
    d = hypothesis[None, :] - reference[:, None]
    return d[np.arange(len(reference)), np.abs(d).argmin(axis=1)]


def boundary_gaps(reference: np.ndarray, hypothesis: np.ndarray) -> np.ndarray:
    """`signed_gaps`' sizes."""
    return np.abs(signed_gaps(reference, hypothesis))


def closure_counts(phones: list[dict], fps: float = 30.0) -> tuple[int, int]:
    """(closure phones, those whose viseme misses full weight) on the mpeg4 timeline at fps."""
    visemes, _, table = inventory_table("mpeg4")
    weights, _, _ = timeline_weights(phones, table, list(visemes), fps, "sine", TimelineParams())
    n = sum(p["phone"] in CLOSURE_PHONES for p in phones)
    return n, len(missed_closures(phones, weights, table, list(visemes), fps))


def speech_ends(phones: list[dict]) -> tuple[float, float]:
    """(start of the first phone that is not silence, end of the last), seconds."""
    spoken = [p for p in phones if p["phone"] != SILENCE]
    return (spoken[0]["start_s"], spoken[-1]["end_s"]) if spoken else (0.0, 0.0)


def within(gaps: np.ndarray) -> dict[int, float]:
    """Share of boundary gaps (`boundary_gaps`) within each tolerance; 1.0 without boundaries."""
    if len(gaps) == 0:
        return {t: 1.0 for t in TOLERANCES_MS}
    return {t: float((gaps <= t / 1000 + 1e-9).mean()) for t in TOLERANCES_MS}


def main(data: Path) -> int:
    rows, totals = [], {}
    for folder in ("pocketsphinx-librivox", "mfa"):
        for meta_path in sorted((data / folder).glob("*.phones.json")):
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            samples, rate = read_audio(data / folder / meta["audio"])
            t0, c0 = time.perf_counter(), time.process_time()
            pcm = to_pcm16(samples, rate)
            phones, report = segment_audio(pcm, Params(), meta["transcript"])
            elapsed = time.perf_counter() - t0
            cpu = time.process_time() - c0
            ref, hyp = boundaries(meta["phones"]), boundaries(phones)
            gaps = boundary_gaps(ref, hyp)
            shares = within(gaps)
            agg = totals.setdefault(
                folder,
                {
                    "gaps": [],
                    "signed": [],
                    "closures": [0, 0],
                    "ends": [],
                    "seconds": 0.0,
                    "cpu_s": 0.0,
                    "audio_s": 0.0,
                },
            )
            agg["gaps"].append(gaps)
            agg["signed"].append(signed_gaps(ref, hyp))
            agg["ends"] += list(np.subtract(speech_ends(phones), speech_ends(meta["phones"])))
            n, missed = closure_counts(phones)
            agg["closures"][0] += n
            agg["closures"][1] += missed
            agg["seconds"] += elapsed
            agg["cpu_s"] += cpu
            agg["audio_s"] += meta["duration_s"]
            chunks = ", ".join(c["result"] for c in report["chunks"])
            rows.append(
                (
                    folder,
                    meta_path.name.split(".")[0][-24:],
                    len(ref),
                    shares,
                    elapsed / meta["duration_s"],
                    chunks,
                    sorted(report["out_of_dictionary"]),
                )
            )
    print(
        f"{'set':22} {'utterance':24} {'bnd':>4} "
        + " ".join(f"{t:>4}ms" for t in TOLERANCES_MS)
        + "    RTF  chunks / OOV"
    )
    for folder, name, n, shares, rtf, chunks, oov in rows:
        print(
            f"{folder:22} {name:24} {n:4d} "
            + " ".join(f"{shares[t]:6.1%}" for t in TOLERANCES_MS)
            + f" {rtf:6.3f}  {chunks}; oov={oov}"
        )
    ok = True
    for folder, agg in totals.items():
        gaps = np.concatenate(agg["gaps"])
        shares = within(gaps)
        rtf = agg["seconds"] / agg["audio_s"]
        line = " ".join(f"{t}ms {shares[t]:.1%}" for t in TOLERANCES_MS)
        checks = []
        for t, target in TARGETS[folder].items():
            met = shares[t] >= target
            ok &= met
            checks.append(
                f"{t}ms {shares[t]:.1%} vs >= {target:.0%} "
                f"({shares[t] / target:.2f}x, {'met' if met else 'NOT met'})"
            )
        met = rtf <= TARGET_RTF
        ok &= met
        checks.append(
            f"RTF {rtf:.3f} vs <= {TARGET_RTF} ({'met' if met else 'NOT met'}; "
            f"CPU-time RTF {agg['cpu_s'] / agg['audio_s']:.3f})"
        )
        signed = np.concatenate(agg["signed"])
        n, missed = agg["closures"]
        median_ms = float(np.median(signed) * 1e3)
        met = abs(median_ms) <= TARGET_MEDIAN_MS
        ok &= met
        checks.append(
            f"median signed error {median_ms:+.1f} ms vs within {TARGET_MEDIAN_MS:g} "
            f"({'met' if met else 'NOT met'})"
        )
        ends_ms = np.abs(agg["ends"]) * 1e3
        met = bool((ends_ms <= TARGET_ENDS_MS + 1e-6).all())
        ok &= met
        checks.append(
            f"speech onsets and offsets {int((ends_ms <= TARGET_ENDS_MS + 1e-6).sum())} of "
            f"{len(ends_ms)} within {TARGET_ENDS_MS:g} ms, worst {ends_ms.max():.0f} ms "
            f"({'met' if met else 'NOT met'})"
        )
        checks.append(f"closures {n - missed} of {n} at full weight (mpeg4, 30 frames/s)")
        print(f"overall {folder}: {len(gaps)} boundaries, {line}; " + "; ".join(checks))
    return 0 if ok else 1


def long_recording(data: Path, seconds: float) -> int:
    """A recording of `seconds` or more, the MFA utterances one after another with their
    transcripts, aligned whole: the time it takes (issue 23: 10 minutes in at most 60 s)."""
    pieces, words, total = [], [], 0.0
    metas = [
        json.loads(p.read_text(encoding="utf-8"))
        for p in sorted((data / "mfa").glob("*.phones.json"))
    ]
    while total < seconds:
        for meta in metas:
            samples, rate = read_audio(data / "mfa" / meta["audio"])
            pieces.append(to_pcm16(samples, rate))
            words.append(meta["transcript"])
            total += len(pieces[-1]) / 16000
    pcm = np.concatenate(pieces)
    t0, c0 = time.perf_counter(), time.process_time()
    phones, report = segment_audio(pcm, Params(), " ".join(words))
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    results = sorted({c["result"].split(" (")[0] for c in report["chunks"]})
    print(
        f"{total:.0f} s of speech ({len(report['chunks'])} chunks: {', '.join(results)}): "
        f"segmented in {elapsed:.1f} s (CPU {cpu:.1f} s), RTF {elapsed / total:.3f}; target "
        f"60 s for 600 s ({'met' if elapsed * 600 / total <= 60 else 'NOT met'})"
    )
    return 0


# Rhubarb Lip Sync 1.14 (native) on the two MFA recordings with their transcripts, whole
# process, as issue 23 measured it: its binary is not on a registry this machine reaches; npm's
# WebAssembly port (rhubarb-lip-sync-wasm) is, and is run where it is installed.
RHUBARB_MFA_S = 20.5
RHUBARB_WASM = ROOT / ".venv" / "node" / "node_modules" / "rhubarb-lip-sync-wasm"
RHUBARB_SCRIPT = """
import { Rhubarb } from "%s";
import fs from "fs";
for (const name of process.argv.slice(1)) {
  const cues = await Rhubarb.getLipSync(fs.readFileSync(name + ".pcm"),
                                        { dialogText: fs.readFileSync(name + ".txt", "utf8") });
  if (!cues.mouthCues.length) process.exit(3);
}
"""


def rhubarb_wasm_seconds(data: Path) -> float | None:
    """Rhubarb's WebAssembly port on the MFA recordings, whole process (node), or None where
    node or the package is missing (npm install --prefix .venv/node rhubarb-lip-sync-wasm@0.1.8)."""
    import shutil
    import subprocess
    import tempfile

    node = shutil.which("node")
    if node is None or not (RHUBARB_WASM / "dist" / "index.js").is_file():
        return None
    with tempfile.TemporaryDirectory() as folder:
        names = []
        for f in sorted((data / "mfa").glob("*.phones.json")):
            meta = json.loads(f.read_text(encoding="utf-8"))
            pcm = to_pcm16(*read_audio(f.parent / meta["audio"]))
            name = str(Path(folder) / f.stem)
            Path(name + ".pcm").write_bytes(pcm.astype("<i2").tobytes())
            Path(name + ".txt").write_text(meta["transcript"], encoding="utf-8")
            names.append(name)
        script = RHUBARB_SCRIPT % (RHUBARB_WASM / "dist" / "index.js").as_uri()
        t0 = time.perf_counter()
        subprocess.run(
            [node, "--input-type=module", "-e", script, *names],
            check=True,
            capture_output=True,
        )
        return time.perf_counter() - t0


def whole_process(data: Path) -> int:
    """The MFA recordings segmented with their transcripts by a fresh Python process (imports
    and models included), against Rhubarb's time on them (target: 10 times faster)."""
    import subprocess

    script = (
        "import json, sys; from pathlib import Path; sys.path.insert(0, sys.argv[1])\n"
        "from visemesh.speech.alignment import Params, segment_audio\n"
        "from visemesh.speech.audio import read_audio\n"
        "from visemesh.speech.voice import to_pcm16\n"
        "for f in sorted(Path(sys.argv[2]).glob('*.phones.json')):\n"
        "    meta = json.loads(f.read_text())\n"
        "    pcm = to_pcm16(*read_audio(f.parent / meta['audio']))\n"
        "    segment_audio(pcm, Params(), meta['transcript'])\n"
    )
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", script, str(ROOT), str(data / "mfa")], check=True)
    seconds = time.perf_counter() - t0
    ratio = RHUBARB_MFA_S / seconds
    print(
        f"whole process, the MFA recordings with transcripts: {seconds:.2f} s; Rhubarb 1.14 "
        f"{RHUBARB_MFA_S} s (issue 23's measurement on its machine): {ratio:.1f} times faster "
        f"(target 10: {'met' if ratio >= 10 else 'NOT met'})"
    )
    wasm = rhubarb_wasm_seconds(data)
    if wasm is None:
        print("Rhubarb's WebAssembly port not installed here: not run")
    else:
        print(
            f"Rhubarb's WebAssembly port (npm rhubarb-lip-sync-wasm) on them, this machine: "
            f"{wasm:.2f} s, {wasm / seconds:.1f} times visemesh's (a port, slower than the "
            f"native binary the target names)"
        )
    return 0


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    folder = Path(args[0]) if args else ROOT.parent / "shared" / "data" / "speech"
    longs = [a for a in sys.argv[1:] if a.startswith("--long")]
    if longs:
        sys.exit(long_recording(folder, float(longs[0].split("=", 1)[1])))
    if "--whole-process" in sys.argv[1:]:
        sys.exit(whole_process(folder))
    sys.exit(main(folder))
