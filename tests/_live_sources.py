"""Real local camera stand-ins for the source and worker tests.

- :class:`MjpegServer`: an HTTP MJPEG camera (``multipart/x-mixed-replace``) on 127.0.0.1 that
  serves generated frames, and can go away, come back on the same port, or stall (keep the
  connection open and send nothing);
- :class:`RtspServer`: the same as an RTSP camera (RTSP over TCP, RTP/JPEG per RFC 2435 in
  interleaved channels), as FFmpeg's RTSP client in OpenCV reads it from real IP cameras;
- :class:`CounterProcessor`: a tiny real processor for the worker tests;
- :func:`write_video`: a small MJPG AVI whose frames carry their index;
- :func:`encode_counter` / :func:`decode_counter`: a frame number drawn as black/white blocks
  that survive JPEG, so a test can tell exactly which frame it was handed.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import cv2
import numpy as np

W, H, BLOCK, BITS = 64, 48, 8, 16


def encode_counter(n: int, level: int = 0) -> np.ndarray:
    """A 64x48 BGR frame with ``n`` (16 bits) as blocks in its top two block rows; ``level`` fills the rest."""
    img = np.full((H, W, 3), level, np.uint8)
    bits = (n >> np.arange(BITS)) & 1
    for k in np.flatnonzero(bits):
        r, c = divmod(int(k), W // BLOCK)
        img[r * BLOCK : (r + 1) * BLOCK, c * BLOCK : (c + 1) * BLOCK] = 255
    return img


def decode_counter(img: np.ndarray) -> int:
    gray = img.mean(axis=2) if img.ndim == 3 else img
    blocks = gray[: 2 * BLOCK, :W].reshape(2, BLOCK, W // BLOCK, BLOCK).mean(axis=(1, 3)).ravel()[:BITS]
    return int(np.sum((blocks > 127).astype(np.int64) << np.arange(BITS)))


def write_video(path: Path, n: int, fps: float, level: int = 0) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    if not writer.isOpened():
        raise RuntimeError(f"cannot write {path}")
    for i in range(n):
        writer.write(encode_counter(i, level))
    writer.release()
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MjpegServer:
    """An MJPEG camera on 127.0.0.1 whose frame ``k`` shows counter ``k`` (counting across connections)."""

    def __init__(self, fps: float = 25.0, port: int | None = None, level: int = 0) -> None:
        self.fps = fps
        self.port = port or free_port()
        self.level = level
        self.connections = 0
        self.sent = 0
        self._counter = 0
        self.sent_at: dict[int, float] = {}  # frame number -> wall-clock time it was taken
        self._lock = threading.Lock()
        self._stalled_upto = 0  # connections numbered up to this stay open but send nothing
        self._alive = threading.Event()
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._socks: list[socket.socket] = []

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/stream.mjpg"

    def _next_jpeg(self) -> bytes:
        with self._lock:
            n = self._counter
            self._counter += 1
            self.sent_at[n] = time.time()  # wall clock: when frame n was taken, for the receivers' times
        ok, buf = cv2.imencode(".jpg", encode_counter(n, self.level), [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        return buf.tobytes()

    def start(self) -> MjpegServer:
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                outer.connections += 1
                number = outer.connections
                outer._socks.append(self.connection)
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                period = 1.0 / outer.fps
                next_t = time.monotonic()
                while outer._alive.is_set():
                    if number <= outer._stalled_upto:
                        time.sleep(0.05)
                        continue
                    body = outer._next_jpeg()
                    try:
                        self.wfile.write(
                            b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(body)
                            + body
                            + b"\r\n"
                        )
                        self.wfile.flush()
                    except OSError:
                        return
                    outer.sent += 1
                    next_t += period
                    time.sleep(max(0.0, next_t - time.monotonic()))

            def log_message(self, *args: object) -> None:
                pass

        ThreadingHTTPServer.allow_reuse_address = True
        self._server = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        self._server.daemon_threads = True
        self._alive.set()
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """The camera goes away: listening socket closed and every connection cut."""
        self._alive.clear()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()
        self._socks.clear()

    def stall(self) -> None:
        """Every open connection goes silent but stays open (a hung camera); new connections work."""
        self._stalled_upto = self.connections

    def __enter__(self) -> MjpegServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class CounterResult:
    """The shape of ``service.pipeline.FrameResult`` (state, alerts, danger_map, annotated)."""

    def __init__(self, state: Any, alerts: list[Any], danger_map: dict | None, annotated: np.ndarray | None) -> None:
        self.state, self.alerts, self.danger_map, self.annotated = state, alerts, danger_map, annotated


class CounterProcessor:
    """A tiny real processor for worker tests: it reads the counter drawn in each frame.

    It raises an alert for every frame whose counter is a multiple of ``EVERY``, with the id
    ``"<camera>-<counter>"``, and reports the config's speed limit in its danger map, so a test can
    see which config version a frame was processed with.  The id of
    every alert it produced is appended to the file ``CRASHCAST_TEST_ALERT_LOG`` names (if set),
    so a test knows exactly which alerts must reach Redis.
    """

    EVERY = 5

    def __init__(self, config: Any) -> None:
        self.every = self.EVERY
        self.speed_limit = config.speed_limit_kmh
        self.name = config.name or "cam"
        self.log_path = os.environ.get("CRASHCAST_TEST_ALERT_LOG")

    def process(self, frame: np.ndarray, t: float, frame_idx: int) -> CounterResult:
        from service.schemas import Alert, FrameState

        n = decode_counter(frame)
        alerts = []
        if n % self.every == 0:
            alerts.append(
                Alert(id=f"{self.name}-{n}", type="stopped_vehicle", frame=frame_idx, t=t, vehicles=[n],
                      location_m=(0.0, 0.0), severity=0.5, measures={"counter": float(n)})
            )  # fmt: skip
            if self.log_path:
                with open(self.log_path, "a") as fh:
                    fh.write(f"{self.name}-{n}\n")
        danger = {"counter": n, "speed_limit_kmh": self.speed_limit, "frame": frame_idx}
        return CounterResult(FrameState(frame=frame_idx, t=t), alerts, danger, None)


# ---- an RTSP camera (RTSP over TCP, RTP/JPEG per RFC 2435, interleaved) ----------------------


def jpeg_rtp_payloads(jpeg: bytes, max_payload: int = 1400) -> list[bytes]:
    """RFC 2435 payloads (JPEG header + quantisation tables in the first) for one baseline JPEG."""
    qtables: dict[int, bytes] = {}
    rtp_type = width = height = None
    scan = b""
    i = 2  # after SOI
    while i + 4 <= len(jpeg):
        if jpeg[i] != 0xFF:
            raise ValueError("malformed JPEG: expected a marker")
        marker = jpeg[i + 1]
        seglen = int.from_bytes(jpeg[i + 2 : i + 4], "big")
        seg = jpeg[i + 4 : i + 2 + seglen]
        if marker == 0xDB:  # DQT: one or more tables
            j = 0
            while j < len(seg):
                precision, table = seg[j] >> 4, seg[j] & 15
                size = 64 * (2 if precision else 1)
                qtables[table] = seg[j + 1 : j + 1 + size]
                j += 1 + size
        elif marker == 0xC0:  # SOF0
            height, width = int.from_bytes(seg[1:3], "big"), int.from_bytes(seg[3:5], "big")
            rtp_type = {0x21: 0, 0x22: 1}.get(seg[7])  # luma sampling 2x1 (4:2:2) or 2x2 (4:2:0)
        elif marker == 0xDA:  # SOS: the entropy-coded data follows up to EOI
            scan = jpeg[i + 2 + seglen :]
            scan = scan[:-2] if scan.endswith(b"\xff\xd9") else scan
            break
        i += 2 + seglen
    if rtp_type is None or width is None or height is None or sorted(qtables) != [0, 1]:
        raise ValueError("JPEG not expressible as RTP/JPEG (need baseline 4:2:0/4:2:2 with two 8-bit tables)")
    qheader = bytes([0, 0]) + (128).to_bytes(2, "big") + qtables[0] + qtables[1]
    payloads, off = [], 0
    while off < len(scan) or not payloads:
        head = bytes([0]) + off.to_bytes(3, "big") + bytes([rtp_type, 255, width // 8, height // 8])
        extra = qheader if off == 0 else b""
        chunk = scan[off : off + max_payload - len(head) - len(extra)]
        payloads.append(head + extra + chunk)
        off += len(chunk)
    return payloads


class RtspServer:
    """A real RTSP camera on 127.0.0.1 (TCP-interleaved RTP/JPEG); frame ``k`` shows counter ``k``.

    Same controls as :class:`MjpegServer`: ``stop()`` / ``start()`` (goes away, comes back on the
    same port) and ``stall()`` (open sessions stop sending media but stay connected).
    """

    def __init__(self, fps: float = 25.0, port: int | None = None, level: int = 0) -> None:
        self.fps = fps
        self.port = port or free_port()
        self.level = level
        self.connections = 0
        self.sent = 0
        self._counter = 0
        self.sent_at: dict[int, float] = {}  # frame number -> wall-clock time it was taken
        self._stalled_upto = 0
        self._lock = threading.Lock()
        self._alive = threading.Event()
        self._listener: socket.socket | None = None
        self._socks: list[socket.socket] = []

    @property
    def url(self) -> str:
        return f"rtsp://127.0.0.1:{self.port}/live"

    def start(self) -> RtspServer:
        lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        lsock.bind(("127.0.0.1", self.port))
        lsock.listen(8)
        lsock.settimeout(0.1)
        self._listener = lsock
        self._alive.set()
        threading.Thread(target=self._accept, args=(lsock,), daemon=True).start()
        return self

    def stop(self) -> None:
        self._alive.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()
        self._socks.clear()

    def stall(self) -> None:
        self._stalled_upto = self.connections

    def __enter__(self) -> RtspServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _accept(self, lsock: socket.socket) -> None:
        while self._alive.is_set():
            try:
                conn, _ = lsock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.connections += 1
            self._socks.append(conn)
            threading.Thread(target=self._session, args=(conn, self.connections), daemon=True).start()

    def _next_jpeg(self) -> bytes:
        with self._lock:
            n = self._counter
            self._counter += 1
            self.sent_at[n] = time.time()  # wall clock: when frame n was taken, for the receivers' times
        ok, buf = cv2.imencode(".jpg", encode_counter(n, self.level), [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        return buf.tobytes()

    def _session(self, conn: socket.socket, number: int) -> None:
        send_lock = threading.Lock()
        playing = threading.Event()

        def send(data: bytes) -> None:
            with send_lock:
                conn.sendall(data)

        def reply(cseq: str, extra: str = "", body: bytes = b"") -> None:
            head = f"RTSP/1.0 200 OK\r\nCSeq: {cseq}\r\n{extra}"
            if body:
                head += f"Content-Length: {len(body)}\r\n"
            send((head + "\r\n").encode() + body)

        def stream() -> None:
            seq, ssrc, t0 = 0, 0x1234ABCD, time.monotonic()
            next_t = t0
            while self._alive.is_set() and playing.is_set():
                if number <= self._stalled_upto:
                    time.sleep(0.05)
                    continue
                ts = int((time.monotonic() - t0) * 90000) & 0xFFFFFFFF
                payloads = jpeg_rtp_payloads(self._next_jpeg())
                try:
                    for k, pl in enumerate(payloads):
                        marker = 0x80 if k == len(payloads) - 1 else 0
                        rtp = bytes([0x80, marker | 26]) + seq.to_bytes(2, "big") + ts.to_bytes(4, "big")
                        rtp += ssrc.to_bytes(4, "big") + pl
                        seq = (seq + 1) & 0xFFFF
                        send(b"$\x00" + len(rtp).to_bytes(2, "big") + rtp)
                except OSError:
                    return
                self.sent += 1
                next_t += 1.0 / self.fps
                time.sleep(max(0.0, next_t - time.monotonic()))

        buf = b""
        try:
            while self._alive.is_set():
                data = conn.recv(65536)
                if not data:
                    return
                buf += data
                while buf:
                    if buf[0] == 0x24:  # interleaved RTCP from the client: skip it
                        if len(buf) < 4 or len(buf) < 4 + int.from_bytes(buf[2:4], "big"):
                            break
                        buf = buf[4 + int.from_bytes(buf[2:4], "big") :]
                        continue
                    end = buf.find(b"\r\n\r\n")
                    if end < 0:
                        break
                    lines = buf[:end].decode("latin-1").split("\r\n")
                    headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
                    body_len = int(headers.get("content-length", "0"))
                    if len(buf) < end + 4 + body_len:
                        break
                    buf = buf[end + 4 + body_len :]
                    method, cseq = lines[0].split(" ")[0], headers.get("cseq", "0")
                    if method == "OPTIONS":
                        reply(cseq, "Public: OPTIONS, DESCRIBE, SETUP, PLAY, TEARDOWN, GET_PARAMETER\r\n")
                    elif method == "DESCRIBE":
                        sdp = (
                            b"v=0\r\no=- 0 0 IN IP4 127.0.0.1\r\ns=crashcast test camera\r\nc=IN IP4 0.0.0.0\r\n"
                            b"t=0 0\r\nm=video 0 RTP/AVP 26\r\na=rtpmap:26 JPEG/90000\r\na=control:track0\r\n"
                        )
                        reply(cseq, f"Content-Base: {self.url}/\r\nContent-Type: application/sdp\r\n", sdp)
                    elif method == "SETUP":
                        if "interleaved" not in headers.get("transport", ""):
                            send(f"RTSP/1.0 461 Unsupported Transport\r\nCSeq: {cseq}\r\n\r\n".encode())
                            continue
                        reply(cseq, "Transport: RTP/AVP/TCP;unicast;interleaved=0-1\r\nSession: 4242;timeout=60\r\n")
                    elif method == "PLAY":
                        reply(cseq, "Session: 4242\r\nRange: npt=0.000-\r\n")
                        if not playing.is_set():
                            playing.set()
                            threading.Thread(target=stream, daemon=True).start()
                    elif method == "TEARDOWN":
                        reply(cseq, "Session: 4242\r\n")
                        return
                    else:  # GET_PARAMETER keep-alives and anything else
                        reply(cseq, "Session: 4242\r\n")
        except OSError:
            return
        finally:
            playing.clear()
            with contextlib.suppress(OSError):
                conn.close()
