"""alignment: chunking by words, contiguous phones, aligning synthetic and recorded speech."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import shared_data
from tests.visemesh.speech.synthetic_speech import speak
from visemesh.speech.alignment import Params, assign_words, contiguous, segment_audio, word_gaps
from visemesh.speech.audio import read_audio
from visemesh.speech.voice import chunk_bounds, to_pcm16


def test_assign_words_by_time_with_skipped_optional_word():
    words = ["a", "b", "c", "d"]
    timed = [("a", 0.0, 1.0), ("b", 1.0, 2.0), ("d", 3.0, 4.0)]  # "c" was skipped
    assert assign_words(words, timed, [(0, 1.6), (1.6, 5)], [1, 1]) == [["a", "b", "c"], ["d"]]
    assert assign_words(words, None, [(0, 1), (1, 2)], [1, 3]) == [["a"], ["b", "c", "d"]]


def test_cuts_fall_in_pauses_between_aligned_words():
    timed = [("a", 0.1, 0.5), ("b", 0.55, 1.0), ("c", 1.4, 2.0), ("d", 2.05, 2.5)]
    assert word_gaps(timed, 0.2) == [(1.0, 1.4)]
    bounds = chunk_bounds(3.0, word_gaps(timed, 0.2), 1.5)
    assert bounds == [(0.0, pytest.approx(1.2)), (pytest.approx(1.2), 3.0)]
    assert assign_words(list("abcd"), timed, bounds, []) == [["a", "b"], ["c", "d"]]


def test_contiguous_fills_and_merges():
    phones = contiguous(
        [
            {"start_s": 0.1, "end_s": 0.2, "phone": "AA", "word": "a"},
            {"start_s": 0.25, "end_s": 0.3, "phone": "sil", "word": None},
        ],
        0.5,
    )
    assert [(p["phone"], p["start_s"], p["end_s"]) for p in phones] == [
        ("sil", 0.0, 0.1),
        ("AA", 0.1, 0.2),
        ("sil", 0.2, 0.5),
    ]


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
    pcm = speak("hello world")  # 0.8 s: no room for 48 more phones
    phones, report = segment_audio(
        pcm, Params(), "hello zorblat world", {"zorblat": "S T R IY " * 12}
    )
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


@pytest.mark.shared_data("speech")
def test_chunks_aligned_beside_the_worker_or_without_it_give_the_same_phones(monkeypatch):
    """Every other chunk goes to a worker process; where it cannot answer, a second decoder
    here aligns them to the same phones (the chunk's decoder, not the machine, decides)."""
    import visemesh.speech.worker as worker_module

    f = shared_data("speech", "mfa", "cold_corpus.phones.json")
    meta = json.loads(f.read_text(encoding="utf-8"))
    pcm = to_pcm16(*read_audio(f.parent / meta["audio"]))
    with_worker, report = segment_audio(pcm, Params(), meta["transcript"])
    assert len(report["chunks"]) >= 3

    class Gone(worker_module.Worker):
        def __init__(self, module, setup):
            super().__init__("visemesh.no_such_worker_module", setup)

    monkeypatch.setattr(worker_module, "Worker", Gone)
    without, _ = segment_audio(pcm, Params(), meta["transcript"])
    assert without == with_worker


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


@pytest.mark.shared_data("speech")
@pytest.mark.xfail(
    strict=True,
    reason="issue 23, not done: the speech's ends are the aligner's; utterance 0880's last "
    "phone runs 50 ms into the quiet after it (short-time energy and WebRTC VAD were tried "
    "and made the ends worse)",
)
def test_the_mouth_rests_until_the_speech_starts_and_after_it_ends():
    """Read speech with a quarter second of quiet room noise before it and 0.3 s after: the
    first phone starts, and the last ends, within 30 ms of where the speech does (issue 23's
    bound; the reference alignment shifted by the quiet put in front)."""
    rng = np.random.default_rng(0)
    folder = shared_data("speech", "pocketsphinx-librivox")
    for path in sorted(folder.glob("*.phones.json"))[:3]:
        meta = json.loads(path.read_text(encoding="utf-8"))
        pcm = to_pcm16(*read_audio(folder / meta["audio"]))
        quiet = [rng.normal(0, 100, int(s * 16000)).astype(np.int16) for s in (0.25, 0.3)]
        phones, _ = segment_audio(
            np.concatenate([quiet[0], pcm, quiet[1]]), Params(), meta["transcript"]
        )
        ours = [p for p in phones if p["phone"] != "sil"]
        truth = [p for p in meta["phones"] if p["phone"] != "sil"]
        assert abs(ours[0]["start_s"] - (truth[0]["start_s"] + 0.25)) <= 0.03, path.name
        assert abs(ours[-1]["end_s"] - (truth[-1]["end_s"] + 0.25)) <= 0.03, path.name
        assert phones[0]["phone"] == "sil" and phones[-1]["phone"] == "sil"
