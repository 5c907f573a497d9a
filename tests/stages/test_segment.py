"""segment: the stage, with labels, a transcript or neither, and its warnings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages.segment import STAGE, Params
from tests.conftest import shared_data
from tests.visemesh.speech.synthetic_speech import speak, write_wav
from visemesh.speech.audio import read_audio

LIBRIVOX = "sense_and_sensibility_01_austen_64kb-0880"


def test_read_audio_rejects_garbage(tmp_path):
    (tmp_path / "x.wav").write_bytes(b"not audio at all")
    with pytest.raises(InputError, match=r"x\.wav: cannot decode the audio"):
        read_audio(tmp_path / "x.wav")


def test_without_a_transcript_the_stage_recognises_then_aligns(tmp_path):
    write_wav(tmp_path / "a.wav", speak("open the window please"), 16000)
    outputs = []
    for n in range(2):
        ctx = StageContext.for_test(
            STAGE,
            tmp_path / str(n),
            inputs={"audio": tmp_path / "a.wav"},
            settings={"speech.pronunciations": {}},
        )
        STAGE.run(ctx, Params())
        outputs.append((tmp_path / str(n) / "phones.json").read_bytes())
    assert outputs[0] == outputs[1]
    report = json.loads((tmp_path / "0" / "segment.json").read_text(encoding="utf-8"))
    assert report["method"] == "recognise+align"
    recognised = report["recognised"].split()
    assert recognised and report["words"] == len(recognised)
    phones = json.loads(outputs[0])
    spoken = [p for p in phones if p["phone"] != "sil"]
    # Every recognised word was aligned, with phones, in order, inside the clip.
    assert [
        w for i, w in enumerate(p["word"] for p in spoken) if i == 0 or w != spoken[i - 1]["word"]
    ] == recognised
    assert phones[-1]["end_s"] == pytest.approx(report["audio"]["duration_s"])


@pytest.mark.shared_data("speech")
def test_librivox_alignment_matches_pocketsphinx_reference_and_stage_is_deterministic(tmp_path):
    folder = shared_data("speech", "pocketsphinx-librivox")
    meta = json.loads((folder / f"{LIBRIVOX}.phones.json").read_text(encoding="utf-8"))
    outputs = []
    for n in range(2):
        ctx = StageContext.for_test(
            STAGE,
            tmp_path / str(n),
            inputs={"audio": folder / f"{LIBRIVOX}.wav", "transcript": folder / f"{LIBRIVOX}.txt"},
            settings={"speech.pronunciations": {}},
        )
        STAGE.run(ctx, Params())
        outputs.append((tmp_path / str(n) / "phones.json").read_bytes())
    assert outputs[0] == outputs[1]
    phones = json.loads(outputs[0])
    ref = np.array([p["start_s"] for p in meta["phones"][1:]])
    hyp = np.array([p["start_s"] for p in phones[1:]])
    gaps = np.abs(ref[:, None] - hyp[None, :]).min(axis=1)
    assert (gaps <= 0.010 + 1e-9).mean() >= 0.95
    report = json.loads((tmp_path / "0" / "segment.json").read_text(encoding="utf-8"))
    assert report["method"] == "align" and report["audio"]["sample_rate"] == 16000


def test_stage_with_labels_and_missing_inputs(tmp_path):
    write_wav(tmp_path / "a.wav", np.zeros(8000, np.int16), 16000)
    (tmp_path / "l.txt").write_text("0.1\t0.3\tM\n", encoding="utf-8")
    ctx = StageContext.for_test(
        STAGE,
        tmp_path / "out",
        inputs={"audio": tmp_path / "a.wav", "labels": tmp_path / "l.txt"},
        settings={"speech.pronunciations": {}},
    )
    STAGE.run(ctx, Params())
    phones = json.loads((tmp_path / "out" / "phones.json").read_text(encoding="utf-8"))
    assert [p["phone"] for p in phones] == ["sil", "M", "sil"]
    ctx = StageContext.for_test(
        STAGE,
        tmp_path / "o2",
        inputs={"audio": tmp_path / "a.wav"},
        settings={"speech.pronunciations": {}},
    )
    with pytest.raises(InputError, match="method = align, but \\[speech\\] transcript is not set"):
        STAGE.run(ctx, Params(method="align"))


def run_on(tmp_path, name, pcm, transcript=None):
    """The stage on 16 kHz ``pcm`` (and a transcript): (phones, report, the context's warnings)."""
    write_wav(tmp_path / f"{name}.wav", pcm, 16000)
    inputs = {"audio": tmp_path / f"{name}.wav"}
    if transcript is not None:
        (tmp_path / f"{name}.txt").write_text(transcript, encoding="utf-8")
        inputs["transcript"] = tmp_path / f"{name}.txt"
    ctx = StageContext.for_test(
        STAGE, tmp_path / name, inputs=inputs, settings={"speech.pronunciations": {}}
    )
    STAGE.run(ctx, Params())
    phones = json.loads((tmp_path / name / "phones.json").read_text(encoding="utf-8"))
    report = json.loads((tmp_path / name / "segment.json").read_text(encoding="utf-8"))
    return phones, report, ctx.warnings


def test_silence_without_a_transcript_is_all_rest_and_says_so(tmp_path):
    phones, report, warnings = run_on(tmp_path, "quiet", np.zeros(24000, np.int16))
    assert [p["phone"] for p in phones] == ["sil"] and report["recognised"] == ""
    assert warnings == report["warnings"] and len(warnings) == 1
    assert "no speech found in quiet.wav" in warnings[0]


def test_silence_with_a_transcript_is_a_guess_and_says_so(tmp_path):
    _, report, warnings = run_on(tmp_path, "quiet", np.zeros(24000, np.int16), "hello world")
    assert warnings[0].startswith("no speech found in quiet.wav, yet the transcript has 2 words")


def test_an_alignment_that_fails_is_spread_evenly_with_a_warning(tmp_path):
    # 0.2 s holds 20 frames; 20 phones need 3 frames each: no path at any beam.
    words = "hello world this is a short test"
    phones, report, warnings = run_on(tmp_path, "short", speak("hello")[:3200], words)
    assert report["chunks"][0]["result"] == "spread evenly"
    assert [w for w in dict.fromkeys(p["word"] for p in phones) if w] == words.split()
    assert any(
        "spread evenly" in w and "its 7 words ('hello world this is a short ...')" in w
        for w in warnings
    )


def test_a_clean_alignment_warns_of_nothing(tmp_path):
    _, report, warnings = run_on(tmp_path, "said", speak("hello world"), "hello world")
    assert report["chunks"][0]["result"].startswith("aligned") and warnings == []
