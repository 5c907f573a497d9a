"""segment: audio conversion, splitting, transcript handling, alignment, the stage."""
from __future__ import annotations

import json
import wave

import numpy as np
import pytest

from pipeline import InputError, StageContext
from stages.segment import (STAGE, Params, assign_words, chunk_bounds, contiguous, find_pauses,
                            grammar, pronounce, read_audio, segment_audio, to_pcm16, tokenise,
                            word_gaps)
from tests.conftest import shared_data

LIBRIVOX = "sense_and_sensibility_01_austen_64kb-0880"


def write_wav(path, samples: np.ndarray, rate: int) -> None:
    samples = samples if samples.ndim == 2 else samples[:, None]
    with wave.open(str(path), "wb") as w:
        w.setnchannels(samples.shape[1])
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(samples.astype("<i2").tobytes())


def test_read_audio_and_convert_any_rate_and_channels(tmp_path):
    rng = np.random.default_rng(0)
    stereo = (rng.standard_normal((44100, 2)) * 3000).astype(np.int16)
    write_wav(tmp_path / "a.wav", stereo, 44100)
    samples, rate = read_audio(tmp_path / "a.wav")
    assert rate == 44100 and samples.shape == (44100, 2) and samples.dtype == np.float32
    pcm = to_pcm16(samples, rate)
    assert pcm.dtype == np.int16 and abs(len(pcm) - 16000) <= 1
    assert np.array_equal(pcm, to_pcm16(samples, rate))


def test_read_audio_rejects_garbage(tmp_path):
    (tmp_path / "x.wav").write_bytes(b"not audio at all")
    with pytest.raises(InputError, match=r"x\.wav: cannot decode the audio"):
        read_audio(tmp_path / "x.wav")


def test_tokenise_drops_noise_and_keeps_partials():
    assert tokenise("Uh, [noise] I wor- <laugh> well-known YKnow.") == [
        "uh", "i", "wor", "well", "known", "yknow"]


def test_pauses_and_chunks():
    speech = np.array([1] * 10 + [0] * 10 + [1] * 10 + [0] * 3 + [1] * 10, bool)
    assert find_pauses(speech, 0.03, 0.2) == [(pytest.approx(0.3), pytest.approx(0.6))]
    assert chunk_bounds(10.0, [(2.0, 2.4), (5.0, 5.4), (8.0, 8.4)], 4.0) == [
        (0.0, 2.2), (2.2, 5.2), (5.2, 8.2), (8.2, 10.0)]
    assert chunk_bounds(3.0, [], 1.0) == [(0.0, 3.0)]        # no pause: never cut mid-word


def test_assign_words_by_time_with_skipped_optional_word():
    words = ["a", "b", "c", "d"]
    timed = [("a", 0.0, 1.0), ("b", 1.0, 2.0), ("d", 3.0, 4.0)]   # "c" was skipped
    assert assign_words(words, timed, [(0, 1.6), (1.6, 5)], [1, 1]) == [["a", "b", "c"], ["d"]]
    assert assign_words(words, None, [(0, 1), (1, 2)], [1, 3]) == [["a"], ["b", "c", "d"]]


def test_cuts_fall_in_pauses_between_aligned_words():
    timed = [("a", 0.1, 0.5), ("b", 0.55, 1.0), ("c", 1.4, 2.0), ("d", 2.05, 2.5)]
    assert word_gaps(timed, 0.2) == [(1.0, 1.4)]
    bounds = chunk_bounds(3.0, word_gaps(timed, 0.2), 1.5)
    assert bounds == [(0.0, pytest.approx(1.2)), (pytest.approx(1.2), 3.0)]
    assert assign_words(list("abcd"), timed, bounds, []) == [["a", "b"], ["c", "d"]]


def test_grammar_makes_fillers_and_guesses_optional():
    assert grammar(["so", "uh", "yknow"], {"uh", "yknow"}).endswith(
        "public <utterance> = so [ uh ] [ yknow ] ;\n")


def speak(*sentences: str, pause_s: float = 0.6) -> np.ndarray:
    """eSpeak NG speech at 16 kHz, the sentences separated by ``pause_s`` of silence."""
    from visemesh.speech.espeak import synthesize
    parts = []
    for sentence in sentences:
        samples, rate = synthesize(sentence, words_per_minute=160)
        parts += [to_pcm16(samples.astype(np.float32) / 32768, rate),
                  np.zeros(int(pause_s * 16000), np.int16)]
    return np.concatenate(parts[:-1])


def test_pronounce_session_table_then_espeak():
    lookup = {"hello": "HH AH L OW"}.get
    added, report = pronounce(["hello", "yknow", "zorblat"], lookup, {"Yknow": "Y UW1 N OW"})
    assert added["yknow"] == "Y UW N OW" and report["yknow"]["source"] == "session"
    assert report["zorblat"]["source"] == "espeak-ng" and "Z" in added["zorblat"].split()
    assert "hello" not in added
    with pytest.raises(InputError, match=r"\[speech.pronunciations\] yknow"):
        pronounce(["yknow"], lookup, {"yknow": "Y QQ"})


def test_contiguous_fills_and_merges():
    phones = contiguous([{"start_s": 0.1, "end_s": 0.2, "phone": "AA", "word": "a"},
                         {"start_s": 0.25, "end_s": 0.3, "phone": "sil", "word": None}], 0.5)
    assert [(p["phone"], p["start_s"], p["end_s"]) for p in phones] == [
        ("sil", 0.0, 0.1), ("AA", 0.1, 0.2), ("sil", 0.2, 0.5)]


def test_synthetic_speech_aligns_with_an_oov_word():
    from visemesh.speech.espeak import synthesize
    samples, rate = synthesize("hello zorblat world", words_per_minute=160)
    pcm = to_pcm16(samples.astype(np.float32) / 32768, rate)
    phones, report = segment_audio(pcm, Params(), "hello zorblat world")
    assert report["method"] == "align" and "zorblat" in report["out_of_dictionary"]
    assert {p["word"] for p in phones} >= {"hello", "world"}
    assert phones[0]["start_s"] == 0 and phones[-1]["end_s"] == pytest.approx(len(pcm) / 16000)
    assert all(a["end_s"] == b["start_s"] for a, b in zip(phones, phones[1:]))


def test_a_pronunciation_that_cannot_fit_is_skipped_not_fatal():
    pcm = speak("hello world")                    # 0.8 s: no room for 48 more phones
    phones, report = segment_audio(pcm, Params(), "hello zorblat world",
                                   {"zorblat": "S T R IY " * 12})
    assert report["chunks"][0]["result"].startswith("aligned")
    assert report["chunks"][0]["skipped"] == ["zorblat"]
    assert [p["word"] for p in phones if p["word"]] == ["hello"] * 4 + ["world"] * 4


def test_long_recording_is_cut_between_words_and_each_chunk_aligned():
    pcm = speak("hello world", "this is a short test")
    phones, report = segment_audio(pcm, Params(max_chunk_s=1.5), "hello world this is a short test")
    assert report["word_pass"] == "whole recording" and len(report["chunks"]) == 2
    assert [c["words"] for c in report["chunks"]] == [2, 5]
    assert all(c["result"].startswith("aligned") for c in report["chunks"])
    cut = report["chunks"][0]["end_s"]
    world = [p for p in phones if p["word"] == "world"]
    this = [p for p in phones if p["word"] == "this"]
    assert world[-1]["end_s"] <= cut <= this[0]["start_s"]
    assert [p["phone"] for p in this] == ["DH", "IH", "S"]


def test_without_a_transcript_the_stage_recognises_then_aligns(tmp_path):
    write_wav(tmp_path / "a.wav", speak("open the window please"), 16000)
    outputs = []
    for n in range(2):
        ctx = StageContext.for_test(STAGE, tmp_path / str(n), inputs={"audio": tmp_path / "a.wav"},
                                    settings={"speech.pronunciations": {}})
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
    assert [w for i, w in enumerate(p["word"] for p in spoken)
            if i == 0 or w != spoken[i - 1]["word"]] == recognised
    assert phones[-1]["end_s"] == pytest.approx(report["audio"]["duration_s"])


@pytest.mark.shared_data("speech")
def test_librivox_alignment_matches_pocketsphinx_reference_and_stage_is_deterministic(tmp_path):
    folder = shared_data("speech", "pocketsphinx-librivox")
    meta = json.loads((folder / f"{LIBRIVOX}.phones.json").read_text(encoding="utf-8"))
    outputs = []
    for n in range(2):
        ctx = StageContext.for_test(STAGE, tmp_path / str(n), inputs={
            "audio": folder / f"{LIBRIVOX}.wav", "transcript": folder / f"{LIBRIVOX}.txt"},
            settings={"speech.pronunciations": {}})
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
    ctx = StageContext.for_test(STAGE, tmp_path / "out", inputs={
        "audio": tmp_path / "a.wav", "labels": tmp_path / "l.txt"},
        settings={"speech.pronunciations": {}})
    STAGE.run(ctx, Params())
    phones = json.loads((tmp_path / "out" / "phones.json").read_text(encoding="utf-8"))
    assert [p["phone"] for p in phones] == ["sil", "M", "sil"]
    ctx = StageContext.for_test(STAGE, tmp_path / "o2", inputs={"audio": tmp_path / "a.wav"},
                                settings={"speech.pronunciations": {}})
    with pytest.raises(InputError, match="method = align, but \\[speech\\] transcript is not set"):
        STAGE.run(ctx, Params(method="align"))


@pytest.mark.shared_data("speech")
@pytest.mark.parametrize("name", ["acoustic_corpus", "cold_corpus"])
def test_mfa_spontaneous_speech_aligns_within_25_ms(name):
    """Fillers, an out-of-dictionary word (``yknow``), a hoarse voice and ~26 s to split."""
    folder = shared_data("speech", "mfa")
    meta = json.loads((folder / f"{name}.phones.json").read_text(encoding="utf-8"))
    samples, rate = read_audio(folder / meta["audio"])
    phones, report = segment_audio(to_pcm16(samples, rate), Params(), meta["transcript"])
    assert len(report["chunks"]) > 1
    assert all(c["result"].startswith("aligned") for c in report["chunks"])
    ref = np.array([p["start_s"] for p in meta["phones"][1:]])
    hyp = np.array([p["start_s"] for p in phones[1:]])
    gaps = np.abs(ref[:, None] - hyp[None, :]).min(axis=1)
    assert (gaps <= 0.025 + 1e-9).mean() >= 0.80 and (gaps <= 0.050 + 1e-9).mean() >= 0.90


def run_on(tmp_path, name, pcm, transcript=None):
    """The stage on 16 kHz ``pcm`` (and a transcript): (phones, report, the context's warnings)."""
    write_wav(tmp_path / f"{name}.wav", pcm, 16000)
    inputs = {"audio": tmp_path / f"{name}.wav"}
    if transcript is not None:
        (tmp_path / f"{name}.txt").write_text(transcript, encoding="utf-8")
        inputs["transcript"] = tmp_path / f"{name}.txt"
    ctx = StageContext.for_test(STAGE, tmp_path / name, inputs=inputs,
                                settings={"speech.pronunciations": {}})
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
    assert any("spread evenly" in w and "its 7 words ('hello world this is a short ...')" in w
               for w in warnings)


def test_a_clean_alignment_warns_of_nothing(tmp_path):
    _, report, warnings = run_on(tmp_path, "said", speak("hello world"), "hello world")
    assert report["chunks"][0]["result"].startswith("aligned") and warnings == []
