"""The live mode's server on 127.0.0.1: the player page over HTTP, its cues over a WebSocket.

`LiveServer` serves a session's published folder (``out/<session>/``: index.html, player.js,
player_data.js, the report's images) and ``/live``, a WebSocket on which it sends JSON
messages to every page connected:

- ``{"type": "hello", "start_ms", "fps", "interpolation", "visemes", "cues"}`` on connecting:
  the wall-clock time (ms since the epoch) of the stream's first sample and the cues so far, so
  a page that connects late, or again after losing the connection, shows the present at once;
- ``{"type": "cue", "id", "time_s", "viseme", "phone", "closure", "heard_s", "sent_ms"}``: from
  ``time_s`` of the audio the face shows ``viseme`` (`visemesh.speech.live_cues`);
- ``{"type": "end"}`` when the stream has ended.

A page answers each cue with ``{"type": "ack", "id", "received_ms"}`` (its own clock, the same
machine's), which `acks` collects: the latency measured end to end. Tornado (a dependency of
dask.distributed) runs in a thread of its own; `send` may be called from any thread.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from pathlib import Path

from pipeline import InputError


class LiveServer:
    """folder : the page's folder.  hello : fps, interpolation, visemes for the hello message.
    port   : 0 picks a free one (`port` says which after `start`)."""

    def __init__(self, folder: Path, hello: dict, port: int = 0) -> None:
        self.folder = Path(folder)
        self.hello = dict(hello, type="hello")
        self.port = port
        self.start_ms: float | None = None
        self.cues: list[dict] = []
        self.acks: list[dict] = []
        self.pages = 0  # pages connected now
        self._sockets: set = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._lock = threading.Lock()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/index.html?live"

    def start(self) -> int:
        """Start serving; return the port."""
        error: list[BaseException] = []

        def serve() -> None:
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            self._loop = loop
            try:
                self.port = self._listen()
            except OSError as exc:
                error.append(exc)
                self._ready.set()
                return
            self._ready.set()
            loop.run_forever()
            loop.close()

        self._thread = threading.Thread(target=serve, name="visemesh-live", daemon=True)
        self._thread.start()
        self._ready.wait()
        if error:
            raise InputError(
                f"127.0.0.1:{self.port}: cannot listen ({error[0].strerror or error[0]}); "
                f"pass another --port, or 0 for any free one"
            )
        return self.port

    def _listen(self) -> int:
        import tornado.httpserver
        import tornado.netutil
        import tornado.web
        import tornado.websocket

        server = self

        class Live(tornado.websocket.WebSocketHandler):
            def check_origin(self, origin: str) -> bool:
                # the page may come from this server or from disk (origin "null"); the socket
                # listens on 127.0.0.1 only
                return True

            def open(self) -> None:
                with server._lock:
                    server._sockets.add(self)
                    server.pages = len(server._sockets)
                    hello = dict(server.hello, start_ms=server.start_ms, cues=list(server.cues))
                self.write_message(json.dumps(hello))

            def on_message(self, message) -> None:
                try:
                    data = json.loads(message)
                except ValueError:
                    return
                if isinstance(data, dict) and data.get("type") == "ack":
                    with server._lock:
                        server.acks.append(data)

            def on_close(self) -> None:
                with server._lock:
                    server._sockets.discard(self)
                    server.pages = len(server._sockets)

        class Page(tornado.web.StaticFileHandler):
            def set_extra_headers(self, path: str) -> None:
                self.set_header("Cache-Control", "no-store")

        app = tornado.web.Application(
            [
                (r"/live", Live),
                (r"/(.*)", Page, {"path": str(self.folder), "default_filename": "index.html"}),
            ]
        )
        sockets = tornado.netutil.bind_sockets(self.port, address="127.0.0.1")
        tornado.httpserver.HTTPServer(app).add_sockets(sockets)
        return sockets[0].getsockname()[1]

    def begin(self, start_ms: float) -> None:
        """The stream's first sample was heard at ``start_ms`` (ms since the epoch)."""
        self.start_ms = start_ms
        self._broadcast({"type": "clock", "start_ms": self.start_ms})

    def send(self, cue: dict) -> None:
        """Send one cue to every page (from any thread)."""
        with self._lock:
            message = dict(cue, type="cue", id=len(self.cues), sent_ms=time.time() * 1000)
            self.cues.append(message)
        self._broadcast(message)

    def end(self) -> None:
        self._broadcast({"type": "end"})

    def _broadcast(self, message: dict) -> None:
        text = json.dumps(message)

        def write() -> None:
            for socket in list(self._sockets):
                try:
                    socket.write_message(text)
                except Exception:  # a page gone between the copy and the write: it reconnects
                    pass

        if self._loop is not None:
            self._loop.call_soon_threadsafe(write)

    def stop(self) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=5)


class LiveListener:
    """A client of `LiveServer` that answers every cue as the page does, in a thread of its own:
    for programs that want the cues (and for the benchmark and tests, a page without a
    browser). `received` maps each cue's id to when it arrived (ms since the epoch); `ended` is
    set when the server says the stream ended or goes away."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.received: dict[int, float] = {}
        self.cues: list[dict] = []
        self.ended = threading.Event()
        self._thread = threading.Thread(target=self._run, name="visemesh-listener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        asyncio.run(self._listen())

    async def _listen(self) -> None:
        from tornado.websocket import websocket_connect

        try:
            socket = await websocket_connect(f"ws://127.0.0.1:{self.port}/live")
            while True:
                text = await socket.read_message()
                if text is None:
                    return
                message = json.loads(text)
                if message["type"] == "cue":
                    now = time.time() * 1000
                    self.received[message["id"]] = now
                    self.cues.append(message)
                    await socket.write_message(
                        json.dumps({"type": "ack", "id": message["id"], "received_ms": now})
                    )
                elif message["type"] == "end":
                    return
        finally:
            self.ended.set()
