"""The range finder's serial protocol (VMRF/1) and the host-side driver.

The driver opens the port with pyserial's ``serial_for_url``, so a device path (/dev/ttyUSB0, a
pty), ``loop://`` and ``socket://host:port`` all work. The emulated device is studio/emulator.py.

Framing
-------
Every message, both ways, is one frame; integers little-endian::

    A5 5A | type u8 | seq u16 | length u16 | payload (length bytes) | crc u32

``crc`` is the CRC-32 (zlib) of type, seq, length and payload. A receiver hunts for the sync
bytes, so garbage between frames is skipped; a frame with a bad CRC is discarded whole.

Messages (host -> device, reply)
--------------------------------
IDENT    0x01  ()                              -> IDENT_OK 0x81: "VMRF", version u8, model,
                                                  serial, firmware (each u8 length + UTF-8),
                                                  max width u16, max height u16
SET_RES  0x02  (width u16, height u16)         -> RES_OK 0x82: (width u16, height u16)
SCAN     0x03  (pose: u8 length + UTF-8)       -> SCAN_OK 0x83: scan id u32, width u16,
                                                  height u16, fx, fy, cx, cy f32 (pixels),
                                                  depth unit f32 (metres per count),
                                                  encoding u8, stream bytes u32,
                                                  chunk bytes u16, chunks u32
SEND     0x04  (scan id u32, first chunk u32)  -> DATA 0x84 for each chunk from the first:
                                                  (scan id u32, chunk u32, bytes), seq = chunk
                                                  & 0xFFFF; then END 0x85: (scan id u32,
                                                  chunks u32, points u32, scan crc u32)
DONE     0x05  (scan id u32)                   -> DONE_OK 0x85 is not sent; the device forgets
                                                  the scan (fire and forget)
any            on a bad request                -> ERROR 0xEE: (code u8, UTF-8 message)

A scan is a range image: ``height x width`` depth counts u16 on the device's own pinhole grid
(pixel (col, row) looks along ((col - cx)/fx, -(row - cy)/fy, -1), scanner frame, depth along
-z), 0 = no return. That is 2 bytes a point instead of 12 for float32 XYZ. Encoding 0 sends the
counts raw (u16 LE, row-major); encoding 1 sends each row's first count and its differences as
int16, zlib-compressed: neighbouring depths on a face differ by a few counts, so this is ~2-3x
smaller again. ``scan crc`` is the CRC-32 of the decoded raw counts and ``points`` their number
of non-zero counts: the check of the whole scan.

Recovery
--------
A missing, corrupt or out-of-order chunk, or a silence longer than the timeout, makes the host
ask again with SEND from the first chunk it lacks (the device stops streaming when a request
arrives); chunks already received are kept. A port that drops (a socket closed) is reopened and
the transfer resumed. Each step is retried a bounded number of times without progress, then a
`DeviceError` says what failed. A scan is returned only complete and verified.
"""

from __future__ import annotations

import logging
import struct
import time
import zlib
from dataclasses import dataclass

import numpy as np

from pipeline import DeviceError

log = logging.getLogger(__name__)

SYNC = b"\xa5\x5a"
HEADER = struct.Struct("<BHH")  # type, seq, length
CRC = struct.Struct("<I")
MAGIC = b"VMRF"
PROTOCOL_VERSION = 1
MAX_PAYLOAD = 65535

IDENT, SET_RES, SCAN, SEND, DONE = 0x01, 0x02, 0x03, 0x04, 0x05
IDENT_OK, RES_OK, SCAN_OK, DATA, END, ERROR = 0x81, 0x82, 0x83, 0x84, 0x85, 0xEE

SCAN_OK_FMT = struct.Struct("<IHHfffffBIHI")
DATA_HEAD = struct.Struct("<II")
END_FMT = struct.Struct("<IIII")
SEND_FMT = struct.Struct("<II")

ENCODING_RAW, ENCODING_DELTA_ZLIB = 0, 1


class FrameError(Exception):
    """A frame could not be read: bad CRC, timeout, truncated. The driver retries these."""


def encode_frame(kind: int, seq: int, payload: bytes = b"") -> bytes:
    """One frame: sync, header, payload, CRC-32 of header and payload."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    head = HEADER.pack(kind, seq & 0xFFFF, len(payload))
    return SYNC + head + payload + CRC.pack(zlib.crc32(head + payload))


def take_frame(buf: bytearray) -> tuple[int, int, bytes] | None:
    """Pop the first well-formed frame from ``buf``: (type, seq, payload), or None until one
    has fully arrived. Garbage and corrupt frames are dropped from ``buf`` on the way."""
    while True:
        start = buf.find(SYNC)
        if start < 0:
            del buf[: max(0, len(buf) - 1)]  # keep a last byte that may begin a sync
            return None
        del buf[:start]
        if len(buf) < 2 + HEADER.size:
            return None
        kind, seq, length = HEADER.unpack_from(buf, 2)
        total = 2 + HEADER.size + length + CRC.size
        if len(buf) < total:
            return None
        head = bytes(buf[2 : 2 + HEADER.size])
        payload = bytes(buf[2 + HEADER.size : 2 + HEADER.size + length])
        (crc,) = CRC.unpack_from(buf, total - CRC.size)
        if zlib.crc32(head + payload) == crc:
            del buf[:total]
            return kind, seq, payload
        del buf[:2]  # not a frame after all: resync further on


def pack_text(text: str) -> bytes:
    data = text.encode("utf-8")[:255]
    return bytes([len(data)]) + data


def unpack_text(buf: bytes, pos: int) -> tuple[str, int]:
    n = buf[pos]
    return buf[pos + 1 : pos + 1 + n].decode("utf-8", "replace"), pos + 1 + n


def encode_range(counts: np.ndarray, encoding: int) -> bytes:
    """The byte stream of a (h, w) uint16 range image in the given encoding."""
    counts = np.ascontiguousarray(counts, dtype="<u2")
    if encoding == ENCODING_RAW:
        return counts.tobytes()
    if encoding == ENCODING_DELTA_ZLIB:
        rows = counts.astype(np.int32)
        delta = np.diff(rows, axis=1, prepend=0).astype("<i2")  # wraps mod 2**16: lossless
        return zlib.compress(delta.tobytes(), 6)
    raise ValueError(f"unknown range encoding {encoding}")


def decode_range(stream: bytes, encoding: int, width: int, height: int) -> np.ndarray:
    """Inverse of `encode_range`: (height, width) uint16. ValueError on a malformed stream."""
    if encoding == ENCODING_RAW:
        raw = stream
    elif encoding == ENCODING_DELTA_ZLIB:
        try:
            raw = zlib.decompress(stream)
        except zlib.error as exc:
            raise ValueError(f"compressed range stream is corrupt ({exc})") from None
    else:
        raise ValueError(f"unknown range encoding {encoding}")
    if len(raw) != 2 * width * height:
        raise ValueError(f"range stream holds {len(raw)} bytes, {2 * width * height} expected")
    if encoding == ENCODING_RAW:
        return np.frombuffer(raw, "<u2").reshape(height, width).copy()
    delta = np.frombuffer(raw, "<i2").reshape(height, width).astype(np.int64)
    return (np.cumsum(delta, axis=1) % 65536).astype(np.uint16)


def scan_check(counts: np.ndarray) -> tuple[int, int]:
    """The END check of a scan, computed the same on both ends: (points, crc) = the number of
    non-zero counts and the CRC-32 of the raw counts."""
    return int(np.count_nonzero(counts)), zlib.crc32(counts.tobytes())


def range_to_points(counts: np.ndarray, info: ScanInfo) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) float64 metres in the scanner frame for every non-zero count, and their
    (row, col) pixel indices (n, 2) int64, in row-major order."""
    rows, cols = np.nonzero(counts)
    d = counts[rows, cols].astype(np.float64) * info.depth_unit_m
    x = (cols - info.cx) / info.fx * d
    y = -(rows - info.cy) / info.fy * d
    return np.stack([x, y, -d], axis=1), np.stack([rows, cols], axis=1)


def grid_normals(counts: np.ndarray, info: ScanInfo) -> np.ndarray:
    """Per-pixel unit normals (n, 3) float32 for the non-zero counts, facing the scanner.

    Central differences on the range grid; where a neighbour is missing, the one-sided
    difference; where both are, the view direction (a best guess cleanup may refine).
    """
    h, w = counts.shape
    d = counts.astype(np.float64) * info.depth_unit_m
    rr, cc = np.mgrid[0:h, 0:w]
    pts = np.stack([(cc - info.cx) / info.fx * d, -(rr - info.cy) / info.fy * d, -d], -1)
    valid = counts > 0

    def diff(axis: int) -> np.ndarray:
        fwd = np.roll(pts, -1, axis) - pts
        bwd = pts - np.roll(pts, 1, axis)
        vf = valid & np.roll(valid, -1, axis)
        vb = valid & np.roll(valid, 1, axis)
        edge = np.zeros_like(valid)
        if axis == 0:
            edge[-1, :] = True
            vf &= ~edge
            edge[:] = False
            edge[0, :] = True
            vb &= ~edge
        else:
            edge[:, -1] = True
            vf &= ~edge
            edge[:] = False
            edge[:, 0] = True
            vb &= ~edge
        out = np.where(
            vf[..., None] & vb[..., None],
            (fwd + bwd) / 2,
            np.where(vf[..., None], fwd, np.where(vb[..., None], bwd, 0.0)),
        )
        return out

    n = np.cross(diff(1), -diff(0))  # columns go +x, rows go -y
    n = n[valid]
    view = -pts[valid]
    bad = np.linalg.norm(n, axis=1) < 1e-12
    n[bad] = view[bad]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    flip = np.einsum("ij,ij->i", n, view) < 0
    n[flip] *= -1
    return n.astype(np.float32)


@dataclass(frozen=True)
class Identity:
    """What the device says it is."""

    model: str
    serial: str
    firmware: str
    protocol: int
    max_width: int
    max_height: int


@dataclass(frozen=True)
class ScanInfo:
    """The header of one scan: its grid, projection, depth unit and how it travels."""

    scan_id: int
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_unit_m: float
    encoding: int
    stream_bytes: int
    chunk_bytes: int
    chunks: int


@dataclass(frozen=True)
class Scan:
    """A complete, verified scan."""

    pose: str
    info: ScanInfo
    counts: np.ndarray  # (height, width) uint16 depth counts, 0 = no return
    points: int
    crc32: int
    retries: int  # recoveries this transfer needed
    seconds: float  # wall time of the transfer
    stream_bytes: int


class RangeFinder:
    """Host-side driver of a VMRF/1 range finder on a pyserial URL.

    port      : a device path or pyserial URL.
    baudrate  : line rate; ignored by socket:// and loop://.
    timeout_s : the longest silence tolerated on any step.
    retries   : attempts per step without progress before giving up.
    """

    def __init__(
        self, port: str, baudrate: int = 921600, timeout_s: float = 1.0, retries: int = 5
    ) -> None:
        self.url = port
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.retries = retries
        self._serial = None
        self._seq = 0
        self._skipped = 0

    # -- the port ---------------------------------------------------------------------------

    def open(self) -> RangeFinder:
        import serial

        try:
            port = serial.serial_for_url(
                self.url,
                baudrate=self.baudrate,
                timeout=self.timeout_s,
                write_timeout=self.timeout_s,
                do_not_open=True,
            )
            port.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            reason = str(exc).split(":")[-1].strip() or type(exc).__name__
            raise DeviceError(
                f"{self.url}: nothing answers at this port ({reason}); plug in and "
                f"power the range finder, or set [capture] port in session.toml "
                f"(a device path or a pyserial URL)"
            ) from None
        self._serial = port
        try:
            port.reset_input_buffer()
        except Exception:  # noqa: BLE001 - not every URL handler supports it
            pass
        return self

    def close(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            finally:
                self._serial = None

    def __enter__(self) -> RangeFinder:
        return self.open() if self._serial is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    def _reopen(self) -> None:
        self.close()
        time.sleep(min(0.2, self.timeout_s))
        self.open()

    # -- frames -----------------------------------------------------------------------------

    def _send(self, kind: int, payload: bytes = b"") -> int:
        import serial

        self._seq = (self._seq + 1) & 0xFFFF
        try:
            self._serial.write(encode_frame(kind, self._seq, payload))
            self._serial.flush()
        except (serial.SerialException, OSError) as exc:
            raise ConnectionError(str(exc)) from None
        return self._seq

    def _read_exact(self, n: int, deadline: float) -> bytes:
        import serial

        buf = bytearray()
        while len(buf) < n:
            if time.monotonic() > deadline:
                raise FrameError(f"timed out with {len(buf)} of {n} bytes")
            try:
                chunk = self._serial.read(n - len(buf))
            except (serial.SerialException, OSError) as exc:
                raise ConnectionError(str(exc)) from None
            if not chunk:
                raise FrameError(f"timed out with {len(buf)} of {n} bytes")
            buf += chunk
        return bytes(buf)

    def _read_frame(self, timeout_s: float | None = None) -> tuple[int, int, bytes]:
        """The next frame with a good CRC: (type, seq, payload). FrameError on timeout or a
        corrupt frame, after skipping any bytes before the sync."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        # Bytes before the sync are skipped; how many tells "silent" from "speaks another
        # protocol" when identifying.
        self._skipped = -2
        prev = b""
        while True:
            byte = self._read_exact(1, deadline)
            self._skipped += 1
            if prev + byte == SYNC:
                break
            prev = byte
            if self._skipped > 4 * MAX_PAYLOAD:
                raise FrameError("no frame sync in the byte stream")
        head = self._read_exact(HEADER.size, deadline)
        kind, seq, length = HEADER.unpack(head)
        rest = self._read_exact(length + CRC.size, deadline)
        payload, (crc,) = rest[:length], CRC.unpack(rest[length:])
        if zlib.crc32(head + payload) != crc:
            raise FrameError(f"CRC mismatch in a frame of type 0x{kind:02x}")
        return kind, seq, payload

    def _request(self, kind: int, payload: bytes, want: int, what: str) -> bytes:
        """Send a request and return the payload of its reply, with bounded retries."""
        last = "no reply"
        for attempt in range(self.retries + 1):
            try:
                seq = self._send(kind, payload)
                while True:
                    rkind, rseq, body = self._read_frame()
                    if rseq != seq and rkind != ERROR:
                        continue  # a stale reply to an earlier attempt
                    break
            except FrameError as exc:
                last = str(exc)
                log.debug("%s: %s (attempt %d)", what, exc, attempt + 1)
                continue
            except ConnectionError as exc:
                last = f"connection lost ({exc})"
                self._reopen_or_fail(what, exc)
                continue
            if rkind == ERROR:
                code, msg = body[0], body[1:].decode("utf-8", "replace")
                raise DeviceError(
                    f"{self.url}: the range finder refused {what}: {msg} (error {code})"
                )
            if rkind != want:
                raise DeviceError(
                    f"{self.url}: unexpected reply 0x{rkind:02x} to {what}; "
                    f"is this a VMRF range finder? check [capture] port"
                )
            return body
        raise DeviceError(
            f"{self.url}: the range finder stopped answering ({what}: {last}, "
            f"{self.retries + 1} tries of {self.timeout_s:g} s); check its cable "
            f"and power"
        )

    def _reopen_or_fail(self, what: str, exc: Exception) -> None:
        try:
            self._reopen()
        except DeviceError:
            raise DeviceError(
                f"{self.url}: the range finder disconnected during {what} "
                f"({exc}) and did not come back; reconnect it and capture "
                f"again"
            ) from None

    # -- the protocol -----------------------------------------------------------------------

    def identify(self) -> Identity:
        """Ask the device who it is; DeviceError if nothing answers or it is no range finder."""
        last = "no reply"
        for _ in range(self.retries + 1):
            try:
                self._send(IDENT)
                kind, rseq, body = self._read_frame()
            except FrameError as exc:
                last = str(exc)
                if self._skipped > -2 or "CRC" in last or "sync" in last:
                    last = f"{last}; bytes came back but no valid VMRF frame"
                continue
            except ConnectionError as exc:
                raise DeviceError(
                    f"{self.url}: the port closed while identifying ({exc}); "
                    f"check the device and [capture] port"
                ) from None
            if kind != IDENT_OK or not body.startswith(MAGIC):
                raise DeviceError(
                    f"{self.url}: the device here is not a VMRF range finder "
                    f"(answered frame type 0x{kind:02x} to IDENT); check "
                    f"[capture] port"
                )
            version = body[4]
            if version != PROTOCOL_VERSION:
                raise DeviceError(
                    f"{self.url}: range finder speaks protocol {version}, this "
                    f"driver speaks {PROTOCOL_VERSION}; update visemesh or the "
                    f"device firmware"
                )
            model, pos = unpack_text(body, 5)
            serial_no, pos = unpack_text(body, pos)
            firmware, pos = unpack_text(body, pos)
            max_w, max_h = struct.unpack_from("<HH", body, pos)
            return Identity(model, serial_no, firmware, version, max_w, max_h)
        if "valid VMRF" in last:
            raise DeviceError(
                f"{self.url}: the device here is not a VMRF range finder ({last}); "
                f"check [capture] port"
            )
        raise DeviceError(
            f"{self.url}: nothing answers at this port (no reply to IDENT in "
            f"{self.retries + 1} tries of {self.timeout_s:g} s); power the range "
            f"finder on and check [capture] port"
        )

    def set_resolution(self, width: int, height: int) -> tuple[int, int]:
        body = self._request(
            SET_RES, struct.pack("<HH", width, height), RES_OK, f"SET_RES {width}x{height}"
        )
        return struct.unpack("<HH", body[:4])

    def scan(self, pose: str) -> Scan:
        """Trigger a scan of ``pose`` and transfer it; returns only a complete, verified scan."""
        t0 = time.monotonic()
        body = self._request(SCAN, pack_text(pose), SCAN_OK, f"SCAN {pose!r}")
        info = ScanInfo(*SCAN_OK_FMT.unpack(body[: SCAN_OK_FMT.size]))
        stream, end, retries = self._transfer(info, pose)
        _, chunks, points, crc = end
        try:
            counts = decode_range(stream, info.encoding, info.width, info.height)
        except ValueError as exc:
            raise DeviceError(
                f"{self.url}: scan {pose!r} arrived but does not decode ({exc}); capture again"
            ) from None
        got_points, got_crc = scan_check(counts)
        if got_crc != crc or got_points != points:
            raise DeviceError(
                f"{self.url}: scan {pose!r} failed its end check (crc "
                f"{got_crc:08x} vs {crc:08x}, {got_points} vs {points} points); "
                f"capture again"
            )
        try:
            self._send(DONE, struct.pack("<I", info.scan_id))
        except ConnectionError:
            pass
        return Scan(
            pose=pose,
            info=info,
            counts=counts,
            points=points,
            crc32=crc,
            retries=retries,
            seconds=time.monotonic() - t0,
            stream_bytes=info.stream_bytes,
        )

    def _transfer(self, info: ScanInfo, pose: str) -> tuple[bytes, tuple, int]:
        chunks: dict[int, bytes] = {}
        expected = 0
        retries = 0
        stalled = 0  # consecutive failures without a new chunk
        resync = False
        end = None
        request = True
        last = ""
        while end is None:
            if stalled > self.retries:
                if "CRC" in last or "out of order" in last:
                    raise DeviceError(
                        f"{self.url}: scan {pose!r} still corrupt at chunk "
                        f"{expected} of {info.chunks} after {self.retries} "
                        f"retries ({last}); check the cable, lower the baud rate "
                        f"or capture again"
                    )
                raise DeviceError(
                    f"{self.url}: the range finder stopped answering at chunk "
                    f"{expected} of {info.chunks} of scan {pose!r} ({last}, "
                    f"{self.retries} retries of {self.timeout_s:g} s); check its "
                    f"cable and power"
                )
            try:
                if request:
                    self._send(SEND, SEND_FMT.pack(info.scan_id, expected))
                    request = False
                kind, _, body = self._read_frame()
            except FrameError as exc:
                last = str(exc)
            except ConnectionError as exc:
                last = f"connection lost ({exc})"
                self._reopen_or_fail(f"the transfer of scan {pose!r}", exc)
            else:
                if kind == DATA:
                    scan_id, index = DATA_HEAD.unpack_from(body)
                    if scan_id != info.scan_id:
                        continue
                    if index == expected:
                        chunks[index] = body[DATA_HEAD.size :]
                        expected += 1
                        stalled = 0
                        resync = False
                        continue
                    if resync or index < expected:
                        continue  # in-flight frames from before the resume request
                    last = f"chunk {index} out of order (expected {expected})"
                elif kind == END and not resync:
                    values = END_FMT.unpack_from(body)
                    if values[0] == info.scan_id and expected == info.chunks == values[1]:
                        end = values
                        continue
                    last = f"END after {expected} of {info.chunks} chunks"
                elif kind == ERROR:
                    msg = body[1:].decode("utf-8", "replace")
                    raise DeviceError(
                        f"{self.url}: the range finder aborted scan {pose!r}: {msg}; capture again"
                    )
                else:
                    continue
            # Something went wrong: ask again from the first chunk we lack.
            log.debug("scan %s: %s; resuming at chunk %d", pose, last, expected)
            retries += 1
            stalled += 1
            resync = True
            request = True
            try:
                self._serial.reset_input_buffer()
            except Exception:  # noqa: BLE001
                pass
        stream = b"".join(chunks[i] for i in range(info.chunks))
        if len(stream) != info.stream_bytes:
            raise DeviceError(
                f"{self.url}: scan {pose!r} stream is {len(stream)} bytes, the "
                f"device announced {info.stream_bytes}; capture again"
            )
        return stream, end, retries
