"""The live path without an audio device: a recording streamed at its real rate, its cues, their
latencies to a listener that answers as the page does, a recorded take rendered offline."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import shared_data
from tests.paths import ROOT
from visemesh.devices.audio_input import file_blocks
from visemesh.rendering.live_server import LiveListener, LiveServer
from visemesh.speech.live_take import run_take, write_wav
from visemesh.speech.phonemes import SILENCE
from visemesh.speech.visemes import inventory_table

UTTERANCE = ("speech", "pocketsphinx-librivox", "sense_and_sensibility_01_austen_64kb-0880.wav")


def _table() -> dict:
    return inventory_table("mpeg4")[2]


def test_a_recording_streamed_at_its_rate_reaches_the_listener_cue_by_cue(tmp_path):
    audio = shared_data(*UTTERANCE)
    (tmp_path / "index.html").write_text("<!doctype html><title>page</title>")
    server = LiveServer(tmp_path, {"fps": 30.0, "interpolation": "sine", "visemes": []})
    server.start()
    try:
        listener = LiveListener(server.port)
        while server.pages == 0:
            pass
        take = run_take(
            file_blocks(audio, realtime=True),
            _table(),
            on_cue=server.send,
            on_start=server.begin,
        )
        server.end()
        assert listener.ended.wait(5)
    finally:
        server.stop()
    # it took the audio's own time: a microphone's pace, not a file read at once
    assert take.seconds >= take.duration_s - 0.05
    assert len(take.cues) >= 10
    assert [c["id"] for c in listener.cues] == list(range(len(take.cues)))
    latencies = [
        listener.received[c["id"]] - (server.start_ms + c["time_s"] * 1000) for c in server.cues
    ]
    print(f"latency from each cue's start: p50 {np.median(latencies):.0f} ms")
    # a cue can reach the listener only after its start was heard, and within a second of it
    assert min(latencies) > 0
    assert np.percentile(latencies, 95) < 1000
    # the take's phones cover it without gaps, speech among them
    assert take.phones[0]["start_s"] == 0 and take.phones[-1]["end_s"] == pytest.approx(
        take.duration_s, abs=1e-6
    )
    assert all(a["end_s"] == b["start_s"] for a, b in zip(take.phones, take.phones[1:]))
    assert sum(p["phone"] != SILENCE for p in take.phones) >= 10


def test_silence_and_hum_give_the_face_at_rest():
    rng = np.random.default_rng(3)
    t = np.arange(16000 * 2) / 16000
    hum = (300 * np.sin(2 * np.pi * 50 * t) + rng.normal(0, 20, t.size)).astype(np.int16)
    blocks = ((hum[i : i + 160], (i + 160) / 16000) for i in range(0, hum.size, 160))
    take = run_take(blocks, _table())
    assert [p["phone"] for p in take.phones] == [SILENCE]
    assert {c["viseme"] for c in take.cues} <= {_table()[SILENCE]}


def _visemesh(*args, cwd, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "pipeline", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        timeout=timeout,
    )


def test_without_a_source_or_a_microphone_it_says_what_to_pass(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.toml").write_text('[session]\nname = "s"\n')
    done = _visemesh("live", "s", cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "--mic" in done.stderr and "--file" in done.stderr
    try:
        import sounddevice

        has_input = any(d["max_input_channels"] > 0 for d in sounddevice.query_devices())
    except OSError:
        has_input = False
    if has_input:
        pytest.skip("this machine has a microphone: `--mic` would listen to it")
    done = _visemesh("live", "s", "--mic", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--file" in lines[0], done.stderr
    assert not (tmp_path / "workspace").exists()  # nothing ran before the device was checked


def test_a_recorded_take_renders_offline_with_the_cues_it_recorded(tmp_path):
    from visemesh.speech.audio import read_audio
    from visemesh.speech.voice import to_pcm16

    session = tmp_path / "session"
    session.mkdir()
    write_wav(session / "heard.wav", to_pcm16(*read_audio(shared_data(*UTTERANCE))))
    # the timeline's own flicker rule (1.5 frames by default), as the take's cues must keep it
    (session / "session.toml").write_text(
        '[session]\nname = "talk"\n\n[speech]\naudio = "heard.wav"\n'
    )
    done = _visemesh(
        "live", "session", "--file", "session/heard.wav", "--print", "--record", "take",
        cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    printed = [line.split("\t") for line in done.stdout.splitlines()]
    assert printed and all(shape in "ABCDEFGHX" and len(shape) == 1 for _, shape in printed)
    times = [float(t) for t, _ in printed]
    assert times == sorted(times)
    take = tmp_path / "take"
    assert {"session.toml", "speech.wav", "phones.json", "mouth_cues.tsv", "live.json"} <= {
        p.name for p in take.iterdir()
    }
    assert not (tmp_path / "take.partial").exists()
    log = json.loads((take / "live.json").read_text())
    assert log["cues"] and not log["interrupted"]
    done = _visemesh("run", "take", "--only", "timeline", cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    rendered = tmp_path / "workspace" / "out" / "talk-take" / "mouth_cues.tsv"
    assert rendered.read_bytes() == (take / "mouth_cues.tsv").read_bytes()
    # and the session's own outputs are not the take's
    assert not (tmp_path / "workspace" / "out" / "talk").exists()


def test_recording_a_take_leaves_the_session_it_came_from_as_it_was(tmp_path):
    """The take's session.toml and speech.wav have the names of the session's own: they are
    written fresh, never through a link to the session's files."""
    import tomllib

    from visemesh.speech.audio import read_audio
    from visemesh.speech.voice import to_pcm16

    session = tmp_path / "session"
    (session / "scans").mkdir(parents=True)
    write_wav(session / "speech.wav", to_pcm16(*read_audio(shared_data(*UTTERANCE))))
    (session / "scans" / "sil.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    (session / "session.toml").write_text(
        '[session]\nname = "talk"\n\n[speech]\npronunciations = { zorblat = "Z AO R B L AE T" }\n'
    )
    before = {p: p.read_bytes() for p in session.rglob("*") if p.is_file()}
    done = _visemesh("live", "session", "--file", "session/speech.wav", "--print",
                     "--record", "take", cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert {p: p.read_bytes() for p in session.rglob("*") if p.is_file()} == before
    take = tmp_path / "take"
    assert (take / "scans" / "sil.ply").stat().st_ino != (
        session / "scans" / "sil.ply"
    ).stat().st_ino
    written = tomllib.loads((take / "session.toml").read_text())
    assert written["speech"]["pronunciations"] == {"zorblat": "Z AO R B L AE T"}
    assert written["speech"]["labels"] == "phones.json"
    # a folder that is not empty is refused before anything is heard
    done = _visemesh("live", "session", "--file", "session/speech.wav", "--print",
                     "--record", "take", cwd=tmp_path)  # fmt: skip
    assert done.returncode == 2 and "not empty" in done.stderr and done.stdout == ""


def test_the_words_of_a_text_an_utterance_holds_are_found_from_where_the_reading_is():
    from visemesh.speech.audio import read_audio
    from visemesh.speech.lexicon import tokenise
    from visemesh.speech.recogniser import make_decoder, spoken_prefix
    from visemesh.speech.voice import to_pcm16

    meta = json.loads(
        shared_data(*UTTERANCE[:2], UTTERANCE[2].replace(".wav", ".phones.json")).read_text()
    )
    pcm = to_pcm16(*read_audio(shared_data(*UTTERANCE)))
    spoken = tokenise(meta["transcript"])
    # the text goes on after what this utterance says
    text = spoken + tokenise("and the next sentence of the book was never read aloud")
    assert spoken_prefix(make_decoder(), pcm, text) == (0, len(spoken))
    # the place thought two words early: the reading is found where it begins
    early = tokenise("said nobody") + text
    assert spoken_prefix(make_decoder(), pcm, early, starts=4) == (2, len(spoken))


def test_after_a_lost_place_the_reading_resumes_after_the_last_word_heard():
    from visemesh.speech.refiner import resume_at

    text = "the cat sat on the mat and then it slept in the sun all day".split()
    assert resume_at(text, "cat sad on a mat".split(), 0) == 6  # after "mat"
    assert resume_at(text, "it slipped in".split(), 6) == 11  # after "in"
    assert resume_at(text, "nothing like this".split(), 11) == 11  # no word of it: stays


def test_ctrl_c_ends_the_take_with_what_was_heard():
    audio = shared_data(*UTTERANCE)

    def until_interrupted():
        for block, heard_s in file_blocks(audio, realtime=False):
            if heard_s > 1.5:
                raise KeyboardInterrupt
            yield block, heard_s

    take = run_take(until_interrupted(), _table())
    assert take.interrupted
    assert take.duration_s == pytest.approx(1.5, abs=0.011)
    assert take.phones[-1]["end_s"] == pytest.approx(take.duration_s, abs=1e-6)
    assert sum(p["phone"] != SILENCE for p in take.phones) >= 3


def test_a_file_holds_while_no_page_is_connected_and_resumes_where_it_was():
    import threading
    import time
    from types import SimpleNamespace

    from stages.live_command import paused_while

    server = SimpleNamespace(pages=1)
    args = SimpleNamespace(file="speech.wav")
    blocks = paused_while(iter([(b"a", 0.01), (b"b", 0.02), (b"c", 0.03)]), server, args)
    assert next(blocks) == (b"a", 0.01)
    server.pages = 0
    threading.Timer(0.3, lambda: setattr(server, "pages", 1)).start()
    start = time.monotonic()
    assert next(blocks) == (b"b", 0.02)  # the next block, after the page came back
    assert time.monotonic() - start >= 0.25
    assert list(blocks) == [(b"c", 0.03)]


def _utterance_and_pause() -> tuple[dict, np.ndarray]:
    from visemesh.speech.audio import read_audio
    from visemesh.speech.voice import to_pcm16

    meta = json.loads(
        shared_data(*UTTERANCE[:2], UTTERANCE[2].replace(".wav", ".phones.json")).read_text()
    )
    pcm = to_pcm16(*read_audio(shared_data(*UTTERANCE)))
    return meta, np.concatenate([pcm, np.zeros(8000, "<i2")])  # the pause that ends it


def _tails(stream, pcm: np.ndarray) -> list[dict]:
    out = []
    for start in range(0, len(pcm), 160):
        stream.feed(pcm[start : start + 160])
        if stream.tail is not None and (not out or stream.tail != out[-1]):
            out.append(stream.tail)
    return out


OTHER_TEXT = "completely different words about a mountain railway and the trains upon it"


def test_with_a_text_the_phone_spoken_now_is_one_the_text_says_comes_next():
    from visemesh.speech.lexicon import tokenise
    from visemesh.speech.streaming import PhoneStream

    meta, pcm = _utterance_and_pause()
    text = meta["transcript"] + " and the next sentence of the book was never read aloud"
    reading = PhoneStream(text=text)
    followed = _tails(reading, pcm)
    follower = reading._follower
    in_text = {p for word in tokenise(text) for p in follower._phones[word]}
    # every phone shown was one of the text's (its next words are looked ahead to); the place
    # moved past the words read
    assert len(followed) >= 10
    assert {t["phone"] for t in followed} <= in_text
    assert follower.cursor == len(tokenise(meta["transcript"]))
    # without the text the phone decoder chooses among all phones, and chooses others
    assert {t["phone"] for t in _tails(PhoneStream(), pcm)} - in_text


def test_speech_that_is_not_in_the_text_is_left_to_the_phone_decoder():
    from visemesh.speech.streaming import PhoneStream

    meta, pcm = _utterance_and_pause()
    for text, read in ((meta["transcript"] * 2, True), (OTHER_TEXT, False)):
        stream = PhoneStream(refine=True, text=text)
        try:
            _tails(stream, pcm)
            stream._refiner.wait(60)  # the refiner's word on the first utterance
            second = _tails(stream, pcm)
        finally:
            stream.finish()
        # the refiner said so of the first utterance (without its word, following stays on)
        assert stream._refiner.reading_of(0)[1] is read
        assert stream._follower.following is read
        if not read:
            # the phone decoder's guesses: the follower shows nothing, and the place stays
            assert second and stream._follower.tail(pcm[:2400], 0.0) is None
            assert stream._follower.cursor == 0


def test_the_refiner_tells_the_place_in_the_text_and_whether_it_was_read():
    from visemesh.speech.lexicon import tokenise
    from visemesh.speech.refiner import refine

    meta, pcm = _utterance_and_pause()
    answer = refine({"text": meta["transcript"] + " and then the next words"})({}, pcm)
    assert (answer["cursor"], answer["read"]) == (len(tokenise(meta["transcript"])), True)
    # another text: its words do not fit what the language model hears; no place in it
    answer = refine({"text": OTHER_TEXT})({}, pcm)
    assert (answer["cursor"], answer["read"]) == (0, False)


def test_with_a_text_the_face_begins_when_speech_does_not_on_the_breath_before_it():
    from visemesh.speech.streaming import PhoneStream

    meta, pcm = _utterance_and_pause()

    def first_phone_heard_s(stream: PhoneStream) -> float:
        for start in range(0, len(pcm), 160):
            stream.feed(pcm[start : start + 160])
            if stream.tail is not None:
                return (start + 160) / 16000
        raise AssertionError("no phone heard")

    # the text's phones are not forced onto the audio before the phone decoder hears speech
    guessed = first_phone_heard_s(PhoneStream())
    assert first_phone_heard_s(PhoneStream(text=meta["transcript"])) == guessed
