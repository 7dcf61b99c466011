"""The live view (``drive --web``, inference/web.py) against hostile clients (issue 27, items 6 and 10):
half-open and trickling connections are closed at the header deadline and never hold more than
MAX_CONNECTIONS threads (the rest are answered 503 without one), the page keeps being served meanwhile,
and a request for another Host (DNS rebinding) or from another Origin is refused with 403. Runs on the
vehicle's Python 3.8 (stdlib sockets only)."""
import json
import select
import socket
import threading
import time
import urllib.error
import urllib.request

import pytest

from inference import web
from inference.config import load_vehicle_config
from inference.web import LiveView


@pytest.fixture
def view():
    v = LiveView(load_vehicle_config("sim", []), None, host="127.0.0.1", port=0).start()
    try:
        yield v
    finally:
        v.close()


def _port(v):
    return v._server.server_address[1]


def _get(url, headers=None, timeout=5):
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def _closed_by_server(s, until):
    """Whether the server closed ``s`` (EOF or reset) before ``until`` (monotonic): what it sent first."""
    s.settimeout(max(0.01, until - time.monotonic()))
    got = b""
    try:
        while True:
            chunk = s.recv(4096)
            if not chunk:
                return True, got
            got += chunk
    except socket.timeout:
        return False, got
    except ConnectionResetError:
        return True, got


def _wait(cond, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def _page_requests(port, n=3):
    """``n`` state requests on one kept-alive connection, as the page polls: their statuses."""
    out = []
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        f = s.makefile("rb")
        for _ in range(n):
            s.sendall(b"GET /state.json HTTP/1.1\r\nHost: 127.0.0.1:%d\r\n\r\n" % port)
            status = f.readline()
            length = 0
            while True:
                h = f.readline()
                if h in (b"\r\n", b""):
                    break
                if h.lower().startswith(b"content-length:"):
                    length = int(h.split(b":")[1])
            assert json.loads(f.read(length))["steps"] == 0
            out.append(int(status.split()[1]))
    return out


def test_half_open_connections_are_closed_and_never_exhaust_the_threads(view):
    port = _port(view)
    base = threading.active_count()
    t0 = time.monotonic()
    held = []
    for i in range(50):  # half of them say nothing, half stop in the middle of their headers
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        if i % 2:
            s.sendall(b"GET /state.json HTTP/1.1\r\nHost: 127.0.0.1")
        held.append(s)
    assert _page_requests(port) == [200, 200, 200]  # the page is still served while they hang
    # each is closed at the header deadline, and its thread ends
    for s in held:
        closed, _ = _closed_by_server(s, t0 + 8.0)
        assert closed, "a silent connection was still open %.1f s after it opened" % (time.monotonic() - t0)
        s.close()
    took = time.monotonic() - t0
    assert web.HEADER_TIMEOUT_S - 0.5 <= took <= web.HEADER_TIMEOUT_S + 2.0, took
    assert _wait(lambda: threading.active_count() <= base, 3.0), threading.active_count() - base
    # past the cap: answered 503 at once, without a thread
    extra = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(web.MAX_CONNECTIONS + 30)]
    answered = {}
    end = time.monotonic() + 1.5
    while time.monotonic() < end and len(answered) < 30:
        ready, _, _ = select.select([s for s in extra if s not in answered], [], [], 0.05)
        for s in ready:
            answered[s] = _closed_by_server(s, time.monotonic() + 0.2)
    busy = sum(1 for closed, got in answered.values() if closed and got.startswith(b"HTTP/1.1 503"))
    assert busy == 30 == view._server.refused_busy, (busy, view._server.refused_busy)
    assert threading.active_count() - base <= web.MAX_CONNECTIONS
    for s in extra:
        s.close()
    assert _wait(lambda: threading.active_count() <= base, 3.0), threading.active_count() - base
    assert _page_requests(port, 1) == [200]


def test_a_trickling_client_is_cut_off_at_the_deadline(view, monkeypatch):
    monkeypatch.setattr(web, "HEADER_TIMEOUT_S", 1.0, raising=False)
    port = _port(view)
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    t0 = time.monotonic()
    line = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 1000
    sent = 0
    try:
        while sent < len(line) and time.monotonic() - t0 < 4.0:  # a byte every 0.1 s: each read is quick
            s.sendall(line[sent:sent + 1])
            sent += 1
            time.sleep(0.1)
            s.settimeout(0.001)
            try:
                if s.recv(1) == b"":
                    break
            except socket.timeout:
                pass
            except ConnectionResetError:
                break
    except (BrokenPipeError, ConnectionResetError):
        pass
    took = time.monotonic() - t0
    s.close()
    assert took < 2.5, "the trickle went on for %.1f s (%d bytes)" % (took, sent)


def test_a_rebinding_host_or_a_foreign_origin_is_refused(view):
    port = _port(view)
    for path in ("", "state.json", "frame.jpg", "route.json"):
        status, body = _get(view.url + path, {"Host": "attacker.example:%d" % port})
        assert status == 403 and b"Host 'attacker.example:" in body and b"http://127.0.0.1:%d/" % port in body
        assert body.count(b"\n") == 1, body
    status, body = _get(view.url + "state.json", {"Origin": "http://attacker.example"})
    assert status == 403 and b"Origin 'http://attacker.example'" in body
    for host in ("127.0.0.1:%d" % port, "localhost:%d" % port, "[::1]:%d" % port, "localhost:9000"):
        assert _get(view.url + "state.json", {"Host": host, "Origin": "http://" + host})[0] == 200, host
    # writes stay refused, from anywhere
    req = urllib.request.Request(view.url + "state.json", data=b"x", method="POST")
    with pytest.raises(urllib.error.HTTPError) as exc:
        urllib.request.urlopen(req, timeout=5)
    assert exc.value.code == 405
