"""The live mode's second opinion: each finished utterance segmented as the offline stage does.

The phone decoder that drives the live face has no words to lean on; once an utterance ends,
`Refiner` hands its audio to a worker process that recognises its words with the language model
and aligns their phones (`visemesh.speech.alignment.segment_audio`, the segment stage's method
without a transcript), and the take keeps those phones instead. The worker is a process of its
own, started as ``python -m visemesh.speech.refiner`` (not forked: the caller may be threaded;
not spawned by multiprocessing, which re-imports the caller's main module), so the live loop
never waits for it and the two use both cores. Utterances are done in the order they were
heard, by one pair of decoders, so the same stream gives the same phones. The worker ignores
Ctrl-C: the caller decides when it stops (`close`), and a take interrupted keeps what was done.

With a text the speaker reads (``text``), each utterance is aligned with the words of the text
it holds, as the segment stage aligns a transcript: which words those are is decoded under a
grammar of every first part of the text's next words, from where the last utterance ended
(`spoken_prefix`, cheaper than recognising the words); where that finds nothing or the words
do not align, the utterance's words are recognised as without a text, and the place in the
text found again from them (`resume_at`).

Protocol on the worker's stdin/stdout: first a JSON line ``{"text"}`` (null for none); then per
utterance a JSON line ``{"id", "samples"}`` and that many int16 samples; the answer a JSON line
``{"id", "phones"}`` (times from the utterance's first sample).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading

import numpy as np

READ_AHEAD_WORDS = 60  # the most words of the text one utterance is looked for in


class Refiner:
    def __init__(self, text: str | None = None) -> None:
        self._process = subprocess.Popen(
            [sys.executable, "-m", "visemesh.speech.refiner"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        self._process.stdin.write((json.dumps({"text": text}) + "\n").encode())
        self.results: dict[int, list[dict]] = {}
        self._sent = 0
        self._done = threading.Condition()
        self._reader = threading.Thread(target=self._read, name="visemesh-refiner", daemon=True)
        self._reader.start()

    def submit(self, pcm: np.ndarray) -> int:
        """Queue one utterance ((n,) int16 at 16 kHz); return its id."""
        index = self._sent
        self._sent += 1
        header = json.dumps({"id": index, "samples": int(len(pcm))}) + "\n"
        try:
            self._process.stdin.write(header.encode() + np.asarray(pcm, "<i2").tobytes())
            self._process.stdin.flush()
        except (BrokenPipeError, OSError):
            pass  # the worker is gone: the utterance keeps the phone decoder's phones
        return index

    def _read(self) -> None:
        for line in self._process.stdout:
            answer = json.loads(line)
            with self._done:
                self.results[answer["id"]] = answer["phones"]
                self._done.notify_all()
        with self._done:
            self._done.notify_all()

    def wait(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for every utterance submitted."""
        with self._done:
            self._done.wait_for(
                lambda: len(self.results) >= self._sent or self._process.poll() is not None,
                timeout=timeout_s,
            )

    def close(self) -> None:
        try:
            self._process.stdin.close()
        except OSError:
            pass
        try:
            self._process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._process.kill()


def resume_at(words: list[str], heard: list[str], cursor: int, reach: int = 8) -> int:
    """Where the text goes on after an utterance whose words were recognised as ``heard``:
    just after the last of them that matches, in order, one of the text's next
    ``2 * len(heard) + reach`` words; ``cursor`` where none does."""
    from difflib import SequenceMatcher

    window = words[cursor : cursor + 2 * len(heard) + reach]
    blocks = SequenceMatcher(None, heard, window, autojunk=False).get_matching_blocks()
    matched = [b for b in blocks if b.size]
    return cursor + matched[-1].b + matched[-1].size if matched else cursor


def serve() -> None:
    """The worker: read utterances from stdin, answer their phones on stdout."""
    from visemesh.speech.alignment import Params, kept_decoder, segment_audio
    from visemesh.speech.lexicon import pronounce, tokenise
    from visemesh.speech.recogniser import spoken_prefix

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    source, out = sys.stdin.buffer, sys.stdout
    params, decoders = Params(), {}
    text = json.loads(source.readline())["text"]
    words, cursor = (tokenise(text) if text else []), 0
    if words:
        decoder = kept_decoder(decoders, with_lm=False)
        for word, phones in sorted(pronounce(words, decoder.lookup_word, {})[0].items()):
            decoder.add_word(word, phones, True)
    while True:
        line = source.readline()
        if not line:
            return
        request = json.loads(line)
        raw = source.read(2 * request["samples"])
        pcm = np.frombuffer(raw, dtype="<i2").astype(np.int16)
        phones = None
        if cursor < len(words):
            ahead = words[cursor : cursor + READ_AHEAD_WORDS]
            count = spoken_prefix(kept_decoder(decoders, with_lm=False), pcm, ahead)
            if count:
                aligned, how = segment_audio(
                    pcm, params, " ".join(ahead[:count]), decoders=decoders
                )
                # a chunk aligned only at the widest beam (a hoarse voice) still aligned
                if all(c["result"] != "spread evenly" for c in how["chunks"]):
                    phones, cursor = aligned, cursor + count
        if phones is None:
            phones, report = segment_audio(pcm, params, decoders=decoders)
            if cursor < len(words) and report["recognised"]:
                # lost the place (a word the reader skipped, one the prefix missed): found
                # again after the last recognised word that the text's next words hold
                cursor = resume_at(words, report["recognised"].split(), cursor)
        spoken = [
            {"start_s": p["start_s"], "end_s": p["end_s"], "phone": p["phone"]}
            for p in phones
            if p["phone"] != "sil"
        ]
        out.write(json.dumps({"id": request["id"], "phones": spoken}) + "\n")
        out.flush()


if __name__ == "__main__":
    serve()
