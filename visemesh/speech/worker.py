"""A worker process for speech work: requests with audio in, JSON answers out, in order.

pocketsphinx holds Python's lock while it decodes, so a second decoder in a thread gains
nothing; a process does. The worker is started as ``python -m <module>`` (not forked: the
caller may be threaded; not spawned by multiprocessing, which re-imports the caller's main
module) and ignores Ctrl-C: the caller decides when it stops. Requests are answered one after
another by the one set of decoders the worker keeps, so the same requests give the same answers.

Protocol on the worker's stdin/stdout: first a JSON line, the setup; then per request a JSON
line ``{"id", "samples", ...}`` and that many int16 samples; each answer a JSON line
``{"id", ...}``. `Worker` is the caller's side, `serve` the worker's.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Callable

import numpy as np


class Worker:
    """module : the worker's module, whose ``__main__`` calls `serve`.  setup : its first line."""

    def __init__(self, module: str, setup: dict) -> None:
        self.results: dict[int, dict] = {}
        self._sent = 0
        self._finished = False  # the worker's answers have ended (it is gone)
        self._done = threading.Condition()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", module], stdin=subprocess.PIPE, stdout=subprocess.PIPE
            )
            self._process.stdin.write((json.dumps(setup) + "\n").encode())
            self._process.stdin.flush()
        except OSError:
            self._process = None
        self._reader = threading.Thread(target=self._read, name=f"{module}-reader", daemon=True)
        self._reader.start()
        # requests are written by a thread of their own: a pipe holds 64 kB, so writing the
        # second chunk's audio would wait for the worker to finish the first
        self._outbox: queue.Queue = queue.Queue()
        self._writer = threading.Thread(target=self._write, name=f"{module}-writer", daemon=True)
        self._writer.start()

    def submit(self, request: dict, pcm: np.ndarray) -> int:
        """Queue one request with its audio ((n,) int16); return its id at once."""
        index = self._sent
        self._sent += 1
        header = json.dumps(dict(request, id=index, samples=int(len(pcm)))) + "\n"
        self._outbox.put(header.encode() + np.asarray(pcm, "<i2").tobytes())
        return index

    def _write(self) -> None:
        while True:
            data = self._outbox.get()
            if data is None:
                break
            try:
                self._process.stdin.write(data)
                self._process.stdin.flush()
            except (AttributeError, BrokenPipeError, OSError):
                pass  # gone: `wait` returns without its answer
        try:
            self._process.stdin.close()
        except (AttributeError, OSError):
            pass

    def _read(self) -> None:
        if self._process is not None:
            for line in self._process.stdout:
                answer = json.loads(line)
                with self._done:
                    self.results[answer["id"]] = answer
                    self._done.notify_all()
        with self._done:
            self._finished = True
            self._done.notify_all()

    def wait(self, timeout_s: float | None = None) -> None:
        """Wait up to ``timeout_s`` for every request submitted (or for the worker's end)."""
        with self._done:
            self._done.wait_for(
                lambda: len(self.results) >= self._sent or self._finished,
                timeout=timeout_s,
            )

    def close(self) -> None:
        """Let the worker finish what it was given, then end it."""
        if self._writer.is_alive():
            self._outbox.put(None)
            self._writer.join()
        if self._process is None:
            return
        try:
            self._process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._process.kill()


def serve(handler: Callable[[dict], Callable[[dict, np.ndarray], dict]]) -> None:
    """The worker's loop: ``handler(setup)`` gives the function that answers each request."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    source, out = sys.stdin.buffer, sys.stdout
    answer = handler(json.loads(source.readline()))
    while True:
        line = source.readline()
        if not line:
            return
        request = json.loads(line)
        pcm = np.frombuffer(source.read(2 * request["samples"]), dtype="<i2").astype(np.int16)
        out.write(json.dumps(dict(answer(request, pcm), id=request["id"])) + "\n")
        out.flush()
