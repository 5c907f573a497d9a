"""The emulated range finder: the VMRF/1 protocol (stages/rangefinder.py) served on a pty or a
loopback socket, measuring the synthetic subject, with fault injection for tests.

    with Emulator() as emu:
        port = emu.start_pty()            # "/dev/pts/7": a real OS serial device
        # or: url = emu.start_socket()    # "socket://127.0.0.1:40123"
        ...                               # the driver talks to it
    # stopped cleanly on exit

The pose of a SCAN request is a viseme of the subject (studio/subject.py); the range image is
rendered from the ground-truth mesh on the device's grid, with its noise, outliers and holes, and
quantised to depth counts. ``baudrate`` paces the output as a real serial line would (10 bits per
byte); a pty alone has no line rate. Faults (`Fault`) corrupt or interrupt chosen DATA chunks:
dropped bytes, a flipped bit, garbage before a frame, a stall, a disconnect, or the device going
silent for good.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import struct
import threading
import time
import tty
from dataclasses import dataclass, field

import numpy as np

from visemesh.devices import rangefinder as rf

log = logging.getLogger(__name__)

DEPTH_UNIT_M = 2e-5  # 20 um per count: 0..1.31 m in 16 bits, far below the noise
MODEL, SERIAL, FIRMWARE = "VM-RF200 emulated", "EMU-0001", "1.2.0"
MAX_WIDTH, MAX_HEIGHT = 1024, 1024


@dataclass
class Fault:
    """One injected fault on DATA chunk ``chunk``.

    kind  : "drop" (lose bytes mid-frame), "flip" (one bit of the payload), "garbage" (noise
            before the frame), "stall" (pause ``stall_s`` before the frame), "disconnect"
            (close the connection; a pty closes for good), "silent" (never answer again).
    times : how many transfers of that chunk it hits; -1 = every one.
    """

    kind: str
    chunk: int = 0
    times: int = 1
    stall_s: float = 1.0
    fired: int = field(default=0, compare=False)

    def hits(self, chunk: int) -> bool:
        return chunk == self.chunk and (self.times < 0 or self.fired < self.times)


class _Closed(Exception):
    """The connection went away (or the emulator is stopping)."""


class Emulator:
    """A VMRF/1 range finder in a thread.

    grid      : the default range grid (studio.scanner.ScannerGrid); SET_RES scales it.
    faults    : faults to inject.
    baudrate  : pace output at this line rate; None = as fast as the transport goes.
    encoding  : range stream encoding (rf.ENCODING_RAW or rf.ENCODING_DELTA_ZLIB).
    chunk_bytes : DATA payload size.
    seed      : the subject's scan noise seed.
    """

    def __init__(
        self,
        faults: list[Fault] | tuple = (),
        baudrate: int | None = None,
        encoding: int = rf.ENCODING_DELTA_ZLIB,
        chunk_bytes: int = 2048,
        grid=None,
        seed: int = 0,
    ) -> None:
        from studio.scanner import ScannerGrid

        self.faults = list(faults)
        self.baudrate = baudrate
        self.encoding = encoding
        self.chunk_bytes = chunk_bytes
        self.base_grid = grid or ScannerGrid()
        self.grid = self.base_grid
        self.seed = seed
        self.scans: dict[int, tuple[bytes, int, int]] = {}
        self._cache: dict[tuple, np.ndarray] = {}
        self._next_id = 1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._silent = False
        self._master = self._slave = None
        self._server: socket.socket | None = None
        self._conn: socket.socket | None = None
        self.port: str | None = None

    # -- lifecycle --------------------------------------------------------------------------

    def start_pty(self) -> str:
        """Serve on a new pseudo-terminal; returns the device path the driver opens."""
        master, slave = os.openpty()
        tty.setraw(slave)  # raw bytes both ways: no echo, no line editing
        tty.setraw(master)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.port = os.ttyname(slave)
        self._start(self._serve_pty)
        return self.port

    def start_socket(self, host: str = "127.0.0.1", port: int = 0) -> str:
        """Serve on a loopback TCP socket; returns the pyserial URL (socket://host:port)."""
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((host, port))
        server.listen(1)
        server.settimeout(0.1)
        self._server = server
        self.port = f"socket://{host}:{server.getsockname()[1]}"
        self._start(self._serve_socket)
        return self.port

    def _start(self, target) -> None:
        self._thread = threading.Thread(target=target, name="rangefinder-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and release the pty or socket; safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        for sock in (self._conn, self._server):
            if sock is not None:
                sock.close()
        self._conn = self._server = None

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- transports -------------------------------------------------------------------------

    def _serve_pty(self) -> None:
        io = _PtyIO(self._master, self._stop)
        try:
            self._session(io)
        except _Closed:
            pass
        if not self._stop.is_set() and io.closed_by_fault:
            # A disconnect on a pty: the device is gone, as when a USB adapter is pulled.
            for fd in (self._master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._master = self._slave = None

    def _serve_socket(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conn = conn
            try:
                self._session(_SocketIO(conn, self._stop))
            except _Closed:
                pass
            finally:
                conn.close()
                self._conn = None

    # -- the device -------------------------------------------------------------------------

    def _session(self, io) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            data = io.read(0.05)
            if self._silent:
                continue
            buf += data
            while True:
                frame = rf.take_frame(buf)
                if frame is None:
                    break
                kind, seq, payload = frame
                self._handle(io, kind, seq, payload, buf)

    def _reply(self, io, kind: int, seq: int, payload: bytes = b"") -> None:
        io.write(rf.encode_frame(kind, seq, payload))

    def _handle(self, io, kind: int, seq: int, payload: bytes, buf: bytearray) -> None:
        if kind == rf.IDENT:
            body = (
                rf.MAGIC
                + bytes([rf.PROTOCOL_VERSION])
                + rf.pack_text(MODEL)
                + rf.pack_text(SERIAL)
                + rf.pack_text(FIRMWARE)
                + struct.pack("<HH", MAX_WIDTH, MAX_HEIGHT)
            )
            self._reply(io, rf.IDENT_OK, seq, body)
        elif kind == rf.SET_RES:
            w, h = struct.unpack_from("<HH", payload)
            if not (16 <= w <= MAX_WIDTH and 16 <= h <= MAX_HEIGHT):
                self._reply(
                    io,
                    rf.ERROR,
                    seq,
                    bytes([2])
                    + f"resolution {w}x{h} outside 16x16..{MAX_WIDTH}x{MAX_HEIGHT}".encode(),
                )
                return
            from studio.scanner import ScannerGrid

            scale = w / self.base_grid.width
            self.grid = ScannerGrid(
                width=w, height=h, fx=self.base_grid.fx * scale, fy=self.base_grid.fy * scale
            )
            self._reply(io, rf.RES_OK, seq, struct.pack("<HH", w, h))
        elif kind == rf.SCAN:
            pose, _ = rf.unpack_text(payload, 0)
            from studio.mouth import MOUTH_SHAPES

            if pose not in MOUTH_SHAPES:
                self._reply(
                    io,
                    rf.ERROR,
                    seq,
                    bytes([3])
                    + f"unknown pose {pose!r}; poses are {', '.join(MOUTH_SHAPES)}".encode(),
                )
                return
            counts = self.counts(pose)
            stream = rf.encode_range(counts, self.encoding)
            chunks = max(1, -(-len(stream) // self.chunk_bytes))
            scan_id = self._next_id
            self._next_id += 1
            self.scans[scan_id] = (stream, *rf.scan_check(counts))
            g = self.grid
            self._reply(
                io,
                rf.SCAN_OK,
                seq,
                rf.SCAN_OK_FMT.pack(
                    scan_id,
                    g.width,
                    g.height,
                    g.fx,
                    g.fy,
                    g.cx,
                    g.cy,
                    DEPTH_UNIT_M,
                    self.encoding,
                    len(stream),
                    self.chunk_bytes,
                    chunks,
                ),
            )
        elif kind == rf.SEND:
            scan_id, first = rf.SEND_FMT.unpack_from(payload)
            if scan_id not in self.scans:
                self._reply(io, rf.ERROR, seq, bytes([4]) + f"no scan {scan_id}".encode())
                return
            self._stream(io, scan_id, first, buf)
        elif kind == rf.DONE:
            (scan_id,) = struct.unpack_from("<I", payload)
            self.scans.pop(scan_id, None)
        else:
            self._reply(io, rf.ERROR, seq, bytes([1]) + f"unknown request 0x{kind:02x}".encode())

    def counts(self, pose: str) -> np.ndarray:
        """The range image of a pose on the current grid, as depth counts (h, w) uint16."""
        from studio.scanner import range_image

        key = (pose, self.grid)
        if key not in self._cache:
            depth = range_image(pose, self.grid, seed=self.seed)
            self._cache[key] = np.clip(np.round(depth / DEPTH_UNIT_M), 0, 65535).astype(np.uint16)
        return self._cache[key]

    def _stream(self, io, scan_id: int, first: int, buf: bytearray) -> None:
        stream, points, crc = self.scans[scan_id]
        chunks = max(1, -(-len(stream) // self.chunk_bytes))
        t0, sent = time.monotonic(), 0
        rate = None if self.baudrate is None else self.baudrate / 10.0
        for index in range(first, chunks):
            if io.pending():
                return  # a new request: the host wants something else
            part = stream[index * self.chunk_bytes : (index + 1) * self.chunk_bytes]
            frame = rf.encode_frame(rf.DATA, index, rf.DATA_HEAD.pack(scan_id, index) + part)
            for fault in self.faults:
                if not fault.hits(index):
                    continue
                fault.fired += 1
                log.debug("fault %s at chunk %d", fault.kind, index)
                if fault.kind == "drop":
                    cut = len(frame) // 2
                    frame = frame[:cut] + frame[cut + 7 :]
                elif fault.kind == "flip":
                    body = bytearray(frame)
                    body[rf.HEADER.size + 2 + rf.DATA_HEAD.size + len(part) // 3] ^= 0x10
                    frame = bytes(body)
                elif fault.kind == "garbage":
                    frame = bytes(range(7, 7 + 23)) + b"\xa5" + frame
                elif fault.kind == "stall":
                    self._stop.wait(fault.stall_s)
                elif fault.kind == "disconnect":
                    io.write(frame[: len(frame) // 2])
                    io.close_by_fault()
                    raise _Closed()
                elif fault.kind == "silent":
                    self._silent = True
                    return
            io.write(frame)
            sent += len(frame)
            if rate:
                ahead = t0 + sent / rate - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
        end = rf.END_FMT.pack(scan_id, chunks, points, crc)
        io.write(rf.encode_frame(rf.END, chunks, end))


class _PtyIO:
    def __init__(self, fd: int, stop: threading.Event) -> None:
        self.fd, self.stop = fd, stop
        self.closed_by_fault = False

    def read(self, timeout: float) -> bytes:
        if self.stop.is_set() or self.closed_by_fault:
            raise _Closed()
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if not ready:
            return b""
        try:
            return os.read(self.fd, 65536)
        except BlockingIOError:
            return b""
        except OSError:
            raise _Closed() from None

    def pending(self) -> bool:
        ready, _, _ = select.select([self.fd], [], [], 0)
        return bool(ready)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            if self.stop.is_set():
                raise _Closed()
            _, ready, _ = select.select([], [self.fd], [], 0.1)
            if not ready:
                continue
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                continue
            except OSError:
                raise _Closed() from None
            view = view[n:]

    def close_by_fault(self) -> None:
        self.closed_by_fault = True


class _SocketIO:
    def __init__(self, conn: socket.socket, stop: threading.Event) -> None:
        self.conn, self.stop = conn, stop
        conn.settimeout(0.05)

    def read(self, timeout: float) -> bytes:
        if self.stop.is_set():
            raise _Closed()
        try:
            data = self.conn.recv(65536)
        except (TimeoutError, socket.timeout):
            return b""
        except OSError:
            raise _Closed() from None
        if not data:
            raise _Closed()
        return data

    def pending(self) -> bool:
        ready, _, _ = select.select([self.conn], [], [], 0)
        return bool(ready)

    def write(self, data: bytes) -> None:
        try:
            self.conn.settimeout(5.0)
            self.conn.sendall(data)
        except OSError:
            raise _Closed() from None
        finally:
            self.conn.settimeout(0.05)

    def close_by_fault(self) -> None:
        try:
            self.conn.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
