"""A small HTTP/1.1 fault-injecting TCP proxy for tests and benchmarks of the S3 lake.

It sits between boto3 and a real S3-compatible server (moto's server mode on 127.0.0.1) and, per
request, either forwards it untouched or injects one of the faults a real network and a busy object
store produce, which a well-behaved local server never does:

- ``reset_before``: the connection is cut after the request head arrived; nothing reaches the server.
- ``reset_after``: the request reaches the server and is executed, but the connection is cut before
  the answer: the client cannot tell whether the write happened.
- ``stall``: the request is held for ``stall_s`` seconds, then the connection is cut (the client's
  read timeout fires first when it is shorter).
- ``http_503`` / ``http_500``: an S3-style error answer (``SlowDown`` / ``InternalError``), the
  request never forwarded. ``burst`` makes a 5xx fault repeat for that many consecutive requests.

Faults are drawn from a seeded RNG at ``rate`` per request (or forced with :meth:`FaultProxy.force`),
and every injection is counted in :attr:`FaultProxy.counts`. Every loop is bounded: request and
response sizes by the declared lengths, waits by socket timeouts. Only 127.0.0.1 is ever contacted.
"""

from __future__ import annotations

import contextlib
import random
import socket
import threading
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

FAULTS = ("reset_before", "reset_after", "stall", "http_503", "http_500")
_MAX_HEAD = 64 * 1024
_IO_TIMEOUT_S = 30.0
_ERROR_BODY = (
    '<?xml version="1.0" encoding="UTF-8"?>\n<Error><Code>{code}</Code><Message>{msg}</Message>'
    "<RequestId>fault-proxy</RequestId></Error>"
)


class _Closed(Exception):
    """The peer closed the connection (or sent something this proxy cannot frame)."""


def _read_head(sock: socket.socket, buf: bytearray) -> bytes:
    """Read up to and including the blank line ending an HTTP head; ``buf`` keeps what follows."""
    while b"\r\n\r\n" not in buf:
        if len(buf) > _MAX_HEAD:
            raise _Closed("head too large")
        chunk = sock.recv(65536)
        if not chunk:
            raise _Closed("eof in head")
        buf += chunk
    end = buf.index(b"\r\n\r\n") + 4
    head = bytes(buf[:end])
    del buf[:end]
    return head


def _headers(head: bytes) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in head.split(b"\r\n")[1:]:
        if b":" in line:
            k, v = line.split(b":", 1)
            out[k.strip().lower().decode("latin-1")] = v.strip().decode("latin-1")
    return out


def _read_exact(sock: socket.socket, buf: bytearray, n: int) -> bytes:
    while len(buf) < n:
        chunk = sock.recv(min(1 << 20, n - len(buf) + 65536))
        if not chunk:
            raise _Closed("eof in body")
        buf += chunk
    out = bytes(buf[:n])
    del buf[:n]
    return out


def _read_line(sock: socket.socket, buf: bytearray) -> bytes:
    while b"\r\n" not in buf:
        if len(buf) > _MAX_HEAD:
            raise _Closed("chunk line too long")
        chunk = sock.recv(65536)
        if not chunk:
            raise _Closed("eof in chunk line")
        buf += chunk
    end = buf.index(b"\r\n") + 2
    line = bytes(buf[:end])
    del buf[:end]
    return line


def _read_chunked(sock: socket.socket, buf: bytearray) -> bytes:
    """A chunked body, as sent (sizes, chunks, trailers), so it can be forwarded byte for byte."""
    out = bytearray()
    for _ in range(1_000_000):  # bounded: a body of at most a million chunks
        line = _read_line(sock, buf)
        out += line
        size = int(line.split(b";", 1)[0].strip() or b"0", 16)
        if size == 0:
            for _ in range(1000):  # trailers, then the blank line
                t = _read_line(sock, buf)
                out += t
                if t == b"\r\n":
                    return bytes(out)
            raise _Closed("too many trailers")
        out += _read_exact(sock, buf, size + 2)
    raise _Closed("too many chunks")


def _read_body(sock: socket.socket, buf: bytearray, headers: dict[str, str]) -> bytes:
    if "chunked" in headers.get("transfer-encoding", "").lower():
        return _read_chunked(sock, buf)
    return _read_exact(sock, buf, int(headers.get("content-length", "0") or 0))


def _read_to_close(sock: socket.socket, buf: bytearray) -> bytes:
    out = bytes(buf)
    buf.clear()
    for _ in range(1 << 20):  # bounded by size: at most 64 GiB in 64 KiB reads
        chunk = sock.recv(65536)
        if not chunk:
            return out
        out += chunk
    raise _Closed("response too large")


@dataclass
class FaultProxy:
    """``FaultProxy(upstream="http://127.0.0.1:PORT", rate=0.05, seed=0).start()``; ``url`` is where
    clients connect. ``faults`` are the kinds drawn from; ``stall_s`` how long a stall holds."""

    upstream: str
    rate: float = 0.0
    seed: int = 0
    faults: Sequence[str] = FAULTS
    stall_s: float = 3.0
    burst: int = 1
    counts: Counter[str] = field(default_factory=Counter)
    requests: int = 0

    def __post_init__(self) -> None:
        unknown = [f for f in self.faults if f not in FAULTS]
        if unknown:
            raise ValueError(f"unknown faults {unknown}; known: {list(FAULTS)}")
        host_port = self.upstream.split("://", 1)[-1].rstrip("/")
        host, _, port = host_port.partition(":")
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the fault proxy only forwards to 127.0.0.1, not {host!r}")
        self._up = ("127.0.0.1", int(port or 80))
        self._rng = random.Random(self.seed)
        self._lock = threading.Lock()
        self._forced: list[str] = []
        self._burst_left = 0
        self._burst_kind = ""
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._threads: list[threading.Thread] = []

    # -- control ------------------------------------------------------------------------------
    def start(self) -> FaultProxy:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", 0))
        s.listen(128)
        s.settimeout(0.2)
        self._sock = s
        t = threading.Thread(target=self._accept_loop, name="fault-proxy", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    @property
    def url(self) -> str:
        assert self._sock is not None, "start() the proxy first"
        return f"http://127.0.0.1:{self._sock.getsockname()[1]}"

    def force(self, *kinds: str) -> None:
        """Inject exactly these faults, in order, on the next requests (then back to ``rate``);
        ``"pass"`` lets one request through untouched."""
        unknown = [k for k in kinds if k not in (*FAULTS, "pass")]
        if unknown:
            raise ValueError(f"unknown faults {unknown}; known: {[*FAULTS, 'pass']}")
        with self._lock:
            self._forced.extend(kinds)

    def reset(self, rate: float = 0.0) -> None:
        """Forget forced faults and counts; inject at ``rate`` from now on."""
        with self._lock:
            self._forced.clear()
            self._burst_left = 0
            self.counts.clear()
            self.requests = 0
            self.rate = rate

    def stop(self) -> None:
        self._stop.set()
        if self._sock is not None:
            self._sock.close()
        for t in self._threads:
            t.join(timeout=5)

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- work ---------------------------------------------------------------------------------
    def _draw(self) -> str | None:
        with self._lock:
            self.requests += 1
            if self._forced:
                kind = self._forced.pop(0)
                if kind == "pass":
                    return None
            elif self._burst_left > 0:
                self._burst_left -= 1
                kind = self._burst_kind
            elif self.rate > 0 and self._rng.random() < self.rate:
                kind = self._rng.choice(list(self.faults))
                if kind.startswith("http_5") and self.burst > 1:
                    self._burst_left, self._burst_kind = self.burst - 1, kind
            else:
                return None
            self.counts[kind] += 1
            return kind

    def _accept_loop(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()

    def _serve(self, client: socket.socket) -> None:
        client.settimeout(_IO_TIMEOUT_S)
        buf = bytearray()
        try:
            for _ in range(100_000):  # bounded: requests per client connection
                if self._stop.is_set():
                    return
                head = _read_head(client, buf)
                headers = _headers(head)
                kind = self._draw()
                if kind == "reset_before":
                    return
                if headers.get("expect", "").lower() == "100-continue":
                    client.sendall(b"HTTP/1.1 100 Continue\r\n\r\n")  # the body follows at once
                body = _read_body(client, buf, headers)
                if kind == "stall":
                    self._stop.wait(self.stall_s)
                    return
                if kind in ("http_503", "http_500"):
                    code, msg = (
                        ("SlowDown", "Please reduce your request rate.")
                        if kind == "http_503"
                        else (
                            "InternalError",
                            "We encountered an internal error. Please try again.",
                        )
                    )
                    payload = _ERROR_BODY.format(code=code, msg=msg).encode()
                    status = b"503 Slow Down" if kind == "http_503" else b"500 Internal Server Error"
                    client.sendall(
                        b"HTTP/1.1 " + status + b"\r\nContent-Type: application/xml\r\n"
                        b"Content-Length: "
                        + str(len(payload)).encode()
                        + b"\r\nConnection: close\r\n\r\n"
                        + payload
                    )
                    return
                method = head.split(b" ", 1)[0].upper()
                answer = self._forward(head + body, method == b"HEAD")
                if kind == "reset_after":
                    return
                client.sendall(answer)
        except (_Closed, OSError):
            return
        finally:
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_RDWR)
            client.close()

    def _forward(self, request: bytes, head_only: bool) -> bytes:
        """Send one request to the upstream server on a fresh connection; return its whole answer."""
        with socket.create_connection(self._up, timeout=_IO_TIMEOUT_S) as up:
            up.sendall(request)
            buf = bytearray()
            for _ in range(100):  # skip interim 1xx answers (100 Continue), at most 100
                head = _read_head(up, buf)
                status = int(head.split(b" ", 2)[1])
                if status >= 200 or status == 101:
                    break
            headers = _headers(head)
            if head_only or status in (204, 304):
                return head
            if "chunked" in headers.get("transfer-encoding", "").lower():
                return head + _read_chunked(up, buf)
            if "content-length" in headers:
                return head + _read_exact(up, buf, int(headers["content-length"]))
            return head + _read_to_close(up, buf)
