"""Byte transports under the MAVLink codec: serial, UDP, TCP and an in-memory pipe.

A transport moves bytes and nothing else; ``pymavlink``'s ``MAVLink`` codec object writes packed
frames into it and the link feeds what it reads to ``parse_buffer``. ``read`` waits at most
``timeout_s`` and returns ``b""`` when nothing came, so a caller's loop is always bounded.
Connection strings follow pymavlink: ``/dev/ttyTHS2[:baud]``, ``udp:HOST:PORT`` (listen; locks onto
the autopilot once the link confirms it, see ``UdpTransport``), ``udpin:``, ``udpout:HOST:PORT``,
``tcp:HOST:PORT``, ``tcpin:HOST:PORT``. UDP is for the simulator; the truck uses the serial port.
"""
import collections
import logging
import os
import random
import select
import socket
import threading
import time
from typing import Deque, Optional, Tuple

from firmware_bridge.errors import UserError

log = logging.getLogger(__name__)

# Largest UDP datagram; MAVLink frames are <= 280 bytes but a sender may batch several.
_UDP_MAX = 65535
# Serial/TCP read chunk: a few frames; larger reads only add latency on a 921600-baud UART.
_READ_CHUNK = 4096
# A listening UDP transport locked onto the autopilot's address ignores other senders until the autopilot
# has been silent this long (default; VehicleLink sets its heartbeat timeout): a restarted SITL on a new
# port is picked up again, but a junk sender can never take over a live link.
_UDP_RELOCK_AFTER_S = 3.0
# Reconnect attempts of a dropped tcp: client are spaced by this much (a rebooting autopilot or
# SITL takes seconds to come back; hammering connect() only fills the log).
_TCP_RETRY_S = 1.0


class Transport:
    """Interface: ``write(data)``, ``read(timeout_s) -> bytes`` (b"" on timeout), ``close()``, ``name``."""

    name = "transport"

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def read(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def confirm_source(self) -> None:
        """The link says: the bytes of the last ``read`` came from the autopilot. A transport with several
        possible senders (UDP listen) keeps to that one from now on; others ignore it."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


def _split_host_port(conn: str, rest: str) -> Tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not (0 <= int(port) <= 65535):
        raise UserError(
            f"MAVLink connection {conn!r}: expected HOST:PORT after the scheme, e.g. udp:127.0.0.1:14550"
        )
    return host or "0.0.0.0", int(port)


class UdpTransport(Transport):
    """``udp:``/``udpin:`` listen on HOST:PORT; ``udpout:`` sends to HOST:PORT from an ephemeral port and
    reads the replies.

    Listening, it replies to whoever sent last only until the link calls ``confirm_source()`` (a heartbeat
    of the autopilot it connected to arrived): from then on it sends only to that address and drops
    datagrams from any other (``foreign_dropped``), unless the autopilot's address has been silent for
    ``relock_after_s`` (it restarted elsewhere; the link sets it to its heartbeat timeout, so nobody takes
    over a live link); then others are read again until one is confirmed.
    """

    def __init__(self, host: str, port: int, listen: bool, name: str = "") -> None:
        self.name = name or f"udp:{host}:{port}"
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._peer: Optional[Tuple[str, int]] = None
        self._listen = listen
        self._last_addr: Optional[Tuple[str, int]] = None
        self._locked: Optional[Tuple[str, int]] = None
        self._locked_rx_s = 0.0
        self.relock_after_s = _UDP_RELOCK_AFTER_S  # VehicleLink sets its heartbeat_timeout_s
        self.foreign_dropped = 0
        try:
            if listen:
                self._sock.bind((host, port))
            else:
                self._peer = (socket.gethostbyname(host), port)
        except OSError as exc:
            self._sock.close()
            raise UserError(f"MAVLink {self.name}: cannot open ({exc}): pick a free port or another host") from None
        self._sock.setblocking(False)

    @property
    def local_address(self) -> Tuple[str, int]:
        return self._sock.getsockname()

    @property
    def peer(self) -> Optional[Tuple[str, int]]:
        return self._peer

    def write(self, data: bytes) -> None:
        if self._peer is None:
            return  # listening and nobody has spoken yet: nowhere to send
        try:
            self._sock.sendto(data, self._peer)
        except (BlockingIOError, InterruptedError):
            log.debug("%s: send buffer full, frame dropped", self.name)
        except OSError as exc:  # e.g. ECONNREFUSED from an ICMP port-unreachable: peer not up yet
            log.debug("%s: send failed: %s", self.name, exc)

    def read(self, timeout_s: float) -> bytes:
        try:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
            if not ready:
                return b""
            data, addr = self._sock.recvfrom(_UDP_MAX)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            log.debug("%s: recv failed: %s", self.name, exc)
            return b""
        if self._listen:
            if self._locked is None:
                self._peer = addr
            elif addr == self._locked:
                self._locked_rx_s = time.monotonic()
            elif time.monotonic() - self._locked_rx_s <= self.relock_after_s:
                self.foreign_dropped += 1
                return b""
            self._last_addr = addr
        return data

    def confirm_source(self) -> None:
        addr = self._last_addr
        if not self._listen or addr is None:
            return
        if addr != self._locked:
            log.info("%s: locked onto the autopilot at %s:%d%s", self.name, addr[0], addr[1],
                     "" if self._locked is None else " (was %s:%d)" % self._locked)
        self._locked = self._peer = addr
        self._locked_rx_s = time.monotonic()

    def close(self) -> None:
        self._sock.close()


class TcpTransport(Transport):
    """``tcp:HOST:PORT`` connects (and reconnects when the far end drops); ``tcpin:HOST:PORT`` listens
    and serves the most recent client."""

    def __init__(self, host: str, port: int, listen: bool, name: str = "") -> None:
        self.name = name or f"{'tcpin' if listen else 'tcp'}:{host}:{port}"
        self._addr = (host, port)
        self._listen = listen
        self._conn: Optional[socket.socket] = None
        self._server: Optional[socket.socket] = None
        self._next_retry = 0.0
        self._lock = threading.Lock()
        if listen:
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                srv.bind(self._addr)
                srv.listen(1)
            except OSError as exc:
                srv.close()
                raise UserError(f"MAVLink {self.name}: cannot listen ({exc}): pick a free port") from None
            srv.setblocking(False)
            self._server = srv
        elif not self._connect():
            raise UserError(f"MAVLink {self.name}: connection refused: start the autopilot/SITL first or fix HOST:PORT")

    @property
    def local_address(self) -> Tuple[str, int]:
        sock = self._server or self._conn
        return sock.getsockname() if sock is not None else ("", 0)

    def _connect(self) -> bool:
        self._next_retry = time.monotonic() + _TCP_RETRY_S
        try:
            sock = socket.create_connection(self._addr, timeout=2.0)
        except OSError as exc:
            log.debug("%s: connect failed: %s", self.name, exc)
            return False
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._conn = sock
        return True

    def _drop(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def write(self, data: bytes) -> None:
        with self._lock:
            conn = self._conn
            if conn is None:
                return
            try:
                conn.sendall(data)
            except (BlockingIOError, InterruptedError):
                log.debug("%s: send buffer full, frame dropped", self.name)
            except OSError as exc:
                log.info("%s: connection lost on send: %s", self.name, exc)
                self._drop()

    def read(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + max(0.0, timeout_s)
        if self._conn is None:
            if self._server is not None:
                try:
                    ready, _, _ = select.select([self._server], [], [], max(0.0, timeout_s))
                    if not ready:
                        return b""
                    accepted, addr = self._server.accept()
                except (BlockingIOError, InterruptedError, OSError):
                    return b""
                accepted.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                accepted.setblocking(False)
                with self._lock:
                    self._conn = accepted
                log.info("%s: client %s:%d connected", self.name, addr[0], addr[1])
            elif time.monotonic() < self._next_retry or not self._connect():
                time.sleep(max(0.0, min(deadline - time.monotonic(), 0.05)))
                return b""
        conn = self._conn
        if conn is None:
            return b""
        remaining = max(0.0, deadline - time.monotonic())
        try:
            socks = [conn] if self._server is None else [conn, self._server]
            ready, _, _ = select.select(socks, [], [], remaining)
            if self._server is not None and self._server in ready:
                newc, addr = self._server.accept()  # a newer client replaces the old one
                newc.setblocking(False)
                with self._lock:
                    self._drop()
                    self._conn = newc
                log.info("%s: client %s:%d replaced the previous one", self.name, addr[0], addr[1])
                return b""
            if not ready:
                return b""
            data = conn.recv(_READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            log.info("%s: connection lost: %s", self.name, exc)
            with self._lock:
                self._drop()
            return b""
        if not data:
            log.info("%s: peer closed the connection", self.name)
            with self._lock:
                self._drop()
        return data

    def close(self) -> None:
        with self._lock:
            self._drop()
        if self._server is not None:
            self._server.close()


class SerialTransport(Transport):
    """A UART (``/dev/ttyTHS2`` on the TX2 to the Pixhawk's TELEM2) in raw 8N1 mode via termios, so no
    pyserial is needed on the vehicle."""

    def __init__(self, device: str, baud: int) -> None:
        import termios  # POSIX only; imported here so Windows can still import this module

        self.name = f"{device}:{baud}"
        speed = getattr(termios, f"B{baud}", None)
        if speed is None:
            raise UserError(f"MAVLink {device}: baud {baud} is not supported by this OS: use e.g. 57600, 115200, 921600")
        try:
            self._fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise UserError(
                f"MAVLink serial {device}: cannot open ({exc.strerror}): check the cable, the device name and that you are in the dialout group"
            ) from None
        try:
            attrs = termios.tcgetattr(self._fd)
            # raw mode: cfmakeraw equivalent (iflag, oflag, cflag, lflag, ispeed, ospeed, cc)
            attrs[0] = 0
            attrs[1] = 0
            attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL
            attrs[3] = 0
            attrs[4] = speed
            attrs[5] = speed
            attrs[6][termios.VMIN] = 0
            attrs[6][termios.VTIME] = 0
            termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
            termios.tcflush(self._fd, termios.TCIOFLUSH)
        except termios.error as exc:
            os.close(self._fd)
            raise UserError(f"MAVLink serial {device}: not a serial port ({exc}): pass the UART device, e.g. /dev/ttyTHS2") from None
        self._lock = threading.Lock()

    def write(self, data: bytes) -> None:
        with self._lock:
            view = memoryview(data)
            # Finish a frame once started (a half frame also costs the next one its sync), but give up
            # after 5 ms rather than stall the loop: 5 ms is ~460 bytes at 921600 baud.
            deadline = time.monotonic() + 0.005
            while view:
                try:
                    n = os.write(self._fd, view)
                    view = view[n:]
                except (BlockingIOError, InterruptedError):
                    if time.monotonic() > deadline:
                        log.debug("%s: UART output full, frame truncated", self.name)
                        return
                    select.select([], [self._fd], [], 0.001)
                except OSError as exc:
                    log.warning("%s: write failed: %s", self.name, exc)
                    return

    def read(self, timeout_s: float) -> bytes:
        try:
            ready, _, _ = select.select([self._fd], [], [], max(0.0, timeout_s))
            if not ready:
                return b""
            return os.read(self._fd, _READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:  # USB CDC (/dev/ttyACM0) vanishes while the Pixhawk reboots
            log.warning("%s: read failed: %s", self.name, exc)
            time.sleep(max(0.0, min(timeout_s, 0.1)))
            return b""

    def close(self) -> None:
        try:
            os.close(self._fd)
        except OSError:
            pass


def open_transport(conn: str, baud: int = 921600) -> Transport:
    """Open ``conn`` as pymavlink spells it. UserError naming the string on anything malformed."""
    conn = conn.strip()
    for scheme, kind, listen in (
        ("udpin:", "udp", True),
        ("udpout:", "udp", False),
        ("udp:", "udp", True),
        ("tcpin:", "tcp", True),
        ("tcp:", "tcp", False),
    ):
        if conn.startswith(scheme):
            host, port = _split_host_port(conn, conn[len(scheme):])
            if kind == "udp":
                return UdpTransport(host, port, listen=listen, name=conn)
            return TcpTransport(host, port, listen=listen, name=conn)
    if conn.startswith("/dev/") or conn.upper().startswith("COM"):
        device, sep, tail = conn.rpartition(":")
        if sep and tail.isdigit():
            return SerialTransport(device, int(tail))
        return SerialTransport(conn, baud)
    raise UserError(
        f"MAVLink connection {conn!r}: unknown form: use /dev/ttyXXX[:baud], udp:HOST:PORT, udpout:HOST:PORT, "
        "tcp:HOST:PORT or tcpin:HOST:PORT"
    )


class MemoryTransport(Transport):
    """One end of :func:`memory_pair`. Each ``write`` is one packet; faults apply to this end's writes:
    ``drop_rate`` loses the whole packet, ``garbage_rate`` replaces it with random bytes,
    ``truncate_rate`` cuts it short. ``drop_filter(data) -> bool`` drops chosen packets."""

    def __init__(self, name: str, rx: Deque[bytes], rx_cond: threading.Condition, seed: int) -> None:
        self.name = name
        self._rx = rx
        self._rx_cond = rx_cond
        self.peer: Optional[MemoryTransport] = None
        self.drop_rate = 0.0
        self.garbage_rate = 0.0
        self.truncate_rate = 0.0
        self.drop_filter = None
        self.closed = False
        self.bytes_written = 0
        self._rng = random.Random(seed)

    def write(self, data: bytes) -> None:
        peer = self.peer
        if self.closed or peer is None or peer.closed:
            return
        data = bytes(data)
        self.bytes_written += len(data)
        if self.drop_filter is not None and self.drop_filter(data):
            return
        if self.drop_rate and self._rng.random() < self.drop_rate:
            return
        if self.garbage_rate and self._rng.random() < self.garbage_rate:
            data = bytes(self._rng.getrandbits(8) for _ in range(len(data)))
        elif self.truncate_rate and self._rng.random() < self.truncate_rate:
            data = data[: self._rng.randrange(0, max(1, len(data)))]
        with peer._rx_cond:
            peer._rx.append(data)
            peer._rx_cond.notify_all()

    def read(self, timeout_s: float) -> bytes:
        with self._rx_cond:
            if not self._rx and timeout_s > 0 and not self.closed:
                self._rx_cond.wait(timeout_s)
            if not self._rx:
                return b""
            out = b"".join(self._rx)
            self._rx.clear()
            return out

    def pending(self) -> int:
        with self._rx_cond:
            return sum(len(b) for b in self._rx)

    def close(self) -> None:
        self.closed = True
        with self._rx_cond:
            self._rx_cond.notify_all()


def memory_pair(
    drop_rate: float = 0.0, garbage_rate: float = 0.0, truncate_rate: float = 0.0, seed: int = 0
) -> Tuple[MemoryTransport, MemoryTransport]:
    """Two connected in-process transports (``a.write`` -> ``b.read`` and back) for tests and the
    lockstep simulator. The fault rates apply to both directions; set them per end afterwards."""
    qa: Deque[bytes] = collections.deque()
    qb: Deque[bytes] = collections.deque()
    a = MemoryTransport("memory:a", qa, threading.Condition(), seed)
    b = MemoryTransport("memory:b", qb, threading.Condition(), seed + 1)
    a.peer, b.peer = b, a
    for end in (a, b):
        end.drop_rate, end.garbage_rate, end.truncate_rate = drop_rate, garbage_rate, truncate_rate
    return a, b
