"""The labelling page (``finetune label --web``) against hostile requests (issue 27, items 6, 8 and 10): a
DNS-rebinding Host or a foreign Origin is refused with 403, a body that is not a save (NaN / Infinity, deep
nesting, a Content-Length that is not a number, a command 2.9) is a 4xx naming what is wrong, the server
never prints a traceback, and a refused request leaves labels.csv byte for byte as it was. A save keeps the
file's CRLF line endings (the recorder writes them)."""
import json

import pytest
from label_page import LabelPage

from finetune.cli import main as cli_main
from inference.recording import RunReader


@pytest.fixture
def page(tmp_path, caplog):
    p = LabelPage(tmp_path)
    try:
        yield p
    finally:
        p.close()
    assert not p.errors, "exceptions reached the server: %r" % p.errors
    assert not [r for r in caplog.records if r.levelname in ("ERROR", "CRITICAL")]


def _save(frames, commands):
    return json.dumps({"frames": frames, "commands": commands}).encode()


def _commands(run):
    return [r.command for r in RunReader(run).rows]


def _refused(page, reply, status, *words):
    """The reply is ``status`` with one line of text naming ``words``; labels.csv is untouched."""
    text = reply.body.decode("utf-8")
    assert reply.status == status, (reply.status, text)
    assert text.endswith("\n") and text.count("\n") == 1 and "Traceback" not in text, text
    for w in words:
        assert w in text, (w, text)
    return text


def test_a_rebinding_host_or_a_foreign_origin_cannot_save(page):
    before = page.labels.read_bytes()
    body = _save([4, 5], [3, 3])
    evil = "attacker.example:%d" % page.port
    text = _refused(page, page.post(body, page.page_headers(body, Host=evil, Origin="http://" + evil)), 403,
                    "Host 'attacker.example:%d'" % page.port, "http://127.0.0.1:%d/" % page.port)
    assert "rebinding" in text
    _refused(page, page.post(body, page.page_headers(body, Origin="http://attacker.example")), 403,
             "Origin 'http://attacker.example'")
    _refused(page, page.post(body, page.page_headers(body, Origin="null")), 403, "Origin 'null'")
    # no Origin: the Referer must be this page
    _refused(page, page.post(body, page.page_headers(body, Origin=None, Referer="http://attacker.example/x")),
             403, "Referer")
    # one that looks like us but is not: another scheme, a user part, a second Host
    _refused(page, page.post(body, page.page_headers(body, Origin="https://" + page.host)), 403, "Origin")
    _refused(page, page.post(body, page.page_headers(body, Origin="http://x@" + page.host)), 403, "Origin")
    two = page.page_headers(body) + [("Host", evil)]
    _refused(page, page.post(body, two), 400, "Host")
    # the same request from the page itself saves
    assert page.labels.read_bytes() == before
    ok = page.post(body)
    assert ok.status == 200, ok.body
    assert _commands(page.run)[4:6] == [3, 3]
    # the loopback names and a tunnelled port (ssh -L 9000:localhost:PORT) are this server too
    for host in ("localhost:%d" % page.port, "[::1]:%d" % page.port, "LOCALHOST:9000", "127.0.0.1"):
        r = page.post(body, page.page_headers(body, Host=host, Origin="http://" + host))
        assert r.status == 200, (host, r.body)
    # GETs are checked too: the rebinding page cannot read the run either
    _refused(page, page.post(b"", [("Host", evil)], path="/run.json", method="GET"), 403, "Host")
    assert page.post(b"", [("Host", page.host)], path="/run.json", method="GET").status == 200


def test_served_on_every_interface_the_lan_names_work_and_others_do_not(tmp_path):
    from inference.web import HostRule  # inside: the other tests run (and fail) on a tree without it

    page = LabelPage(tmp_path, host="0.0.0.0")
    try:
        page.server.host_rule = HostRule("0.0.0.0", hostname="truck")  # as on the truck
        body = _save([4], [5])
        for host in ("truck.local:%d" % page.port, "truck:%d" % page.port, "192.168.1.77:%d" % page.port,
                     "[fe80::1]:%d" % page.port, "localhost:%d" % page.port):
            r = page.post(body, page.page_headers(body, Host=host, Origin="http://" + host))
            assert r.status == 200, (host, r.body)
        for host in ("attacker.example", "truck.example.com", "192.168.1.77.nip.io", "truck.local.evil"):
            r = page.post(body, page.page_headers(body, Host=host, Origin="http://" + host))
            assert r.status == 403 and b"truck.local" in r.body, (host, r.body)
        assert not page.errors
    finally:
        page.close()


def test_host_rule_per_bound_address():
    from inference.web import HostRule

    lo = HostRule("127.0.0.1", hostname="truck")
    assert all(lo.allows(h) for h in ("127.0.0.1", "localhost", "::1"))
    assert not any(lo.allows(h) for h in ("truck", "truck.local", "10.0.0.2", "attacker.example"))
    one = HostRule("192.168.1.5", hostname="truck")
    assert all(one.allows(h) for h in ("192.168.1.5", "truck", "truck.local"))
    assert not any(one.allows(h) for h in ("192.168.1.6", "localhost", "attacker.example"))
    named = HostRule("truck.lan", hostname="truck")
    assert named.allows("truck.lan") and named.allows("truck.local") and not named.allows("10.1.1.1")
    anyip = HostRule("::", hostname="truck.example.org")
    assert all(anyip.allows(h) for h in ("10.1.1.1", "fe80::1", "localhost", "truck.example.org", "truck.local"))
    assert not anyip.allows("example.org") and not anyip.allows("truck.example.org.evil")


@pytest.mark.parametrize("body, words", [
    (b'{"frames": [4], "commands": [Infinity]}', ["Infinity is not JSON"]),
    (b'{"frames": [Infinity], "commands": [3]}', ["Infinity is not JSON"]),
    (b'{"frames": [4], "commands": [NaN]}', ["NaN is not JSON"]),
    (b'{"frames": [-Infinity], "commands": [2]}', ["-Infinity is not JSON"]),
    (b"[" * 100000, ["nests too deeply"]),
    (b'{"frames": ' + b"[" * 100000 + b"]" * 100000 + b"}", ["nests too deeply"]),
    (b'{"frames": [4], "commands": [2.9]}', ["commands[0]", "2.9", "2 FOLLOW"]),
    (b'{"frames": [4, 5], "commands": [3, 7]}', ["commands[1]", "7 is not a command code"]),
    (b'{"frames": [4], "commands": [true]}', ["commands[0]", "True"]),
    (b'{"frames": [4], "commands": ["3"]}', ["commands[0]", "'3'"]),
    (b'{"frames": [4.0], "commands": [3]}', ["frames[0]", "4.0 is not a frame number"]),
    (b'{"frames": [999], "commands": [3]}', ["frames[0]", "999 is not a frame of this run"]),
    (b'{"frames": [4, 4], "commands": [3, 2]}', ["frames[1]", "appears twice"]),
    (b'{"frames": [4, 5], "commands": [3]}', ["differ in length (2 and 1)"]),
    (b'{"frames": [4], "commands": [3], "extra": 1}', ["unknown key 'extra'"]),
    (b'{"frames": [4], "frames": [5], "commands": [3]}', ["'frames' appears twice"]),
    (b'{"commands": [3]}', ["frames is missing"]),
    (b'{"frames": 4, "commands": [3]}', ["frames is a JSON int"]),
    (b'[4, 3]', ["JSON list"]),
    (b'{"frames": [' + b"9" * 5000 + b'], "commands": [3]}', ["an integer of 5000 digits is no frame number"]),
    (b"\xff\xfe{}", ["not UTF-8"]),
    (b"{frames: [4]}", ["not JSON"]),
])
def test_a_body_that_is_not_a_save_is_a_400_naming_it(page, body, words):
    before = page.labels.read_bytes()
    _refused(page, page.post(body), 400, "bad save request", *words)
    assert page.labels.read_bytes() == before


@pytest.mark.parametrize("length, status, words", [
    ("abc", 400, ["Content-Length 'abc'"]),
    ("-5", 400, ["Content-Length '-5'"]),
    ("1_0", 400, ["Content-Length '1_0'"]),
    ("0x10", 400, ["Content-Length"]),
    ("", 400, ["Content-Length ''"]),
    ("0", 400, ["body is empty"]),
    (None, 411, ["no Content-Length"]),
    ("99999999999", 413, ["over the 8388608-byte limit"]),
    (str((8 << 20) + 1), 413, ["8388609 bytes is over the 8388608-byte limit"]),
    ("100", 400, ["cut short: 32 of 100 bytes"]),
])
def test_content_length_that_is_not_a_byte_count_is_a_4xx(page, length, status, words):
    before = page.labels.read_bytes()
    body = _save([4], [3])
    assert len(body) == 32
    _refused(page, page.post(body, page.page_headers(body, Content_Length=length)), status, *words)
    assert page.labels.read_bytes() == before


def test_chunked_or_doubled_lengths_are_refused(page):
    before = page.labels.read_bytes()
    body = _save([4], [3])
    chunked = b"%x\r\n%s\r\n0\r\n\r\n" % (len(body), body)
    _refused(page, page.post(chunked, page.page_headers(body, Content_Length=None, Transfer_Encoding="chunked")),
             411, "Transfer-Encoding")
    _refused(page, page.post(body, page.page_headers(body) + [("Content-Length", "5")]), 400, "Content-Length")
    assert page.labels.read_bytes() == before


def test_refusals_close_the_connection_so_a_body_is_never_a_request(page):
    """A refused POST's unread body must not be parsed as the next request on the kept-alive connection."""
    inner = b"POST /save HTTP/1.1\r\nHost: %s\r\nX-Branchpilot: label\r\nContent-Length: 32\r\n\r\n%s" % (
        page.host.encode(), _save([4], [5]))
    head = "POST /save HTTP/1.1\r\n" + "".join("%s: %s\r\n" % kv for kv in page.page_headers(
        inner, Host="attacker.example")) + "\r\n"
    before = page.labels.read_bytes()
    replies, rest = page.exchange(head.encode() + inner)
    assert [r.status for r in replies] == [403] and rest == b""
    assert page.labels.read_bytes() == before


def test_a_save_keeps_the_crlf_line_endings(page):
    before = page.labels.read_bytes()
    assert before.count(b"\r\n") == 13 and before.count(b"\n") == 13  # the recorder's csv writer: CRLF rows
    r = page.post(_save([4, 5, 10], [3, 4, 5]))
    assert r.status == 200 and json.loads(r.body)["changed"] == 3
    after = page.labels.read_bytes()
    assert after.count(b"\r\n") == 13 and after.count(b"\n") == 13
    changed = [(a, b) for a, b in zip(before.split(b"\r\n"), after.split(b"\r\n")) if a != b]
    assert [b.split(b",")[0] for a, b in changed] == [b"4", b"5", b"10"]
    for a, b in changed:  # only the command cell differs
        assert a.split(b",")[:6] == b.split(b",")[:6] and a.split(b",")[7:] == b.split(b",")[7:]
    assert _commands(page.run) == [2, 2, 3, 3, 3, 4, 4, 4, 5, 5, 5, 2]


def test_cli_set_keeps_crlf_and_a_mixed_file_keeps_each_lines_ending(tmp_path):
    page = LabelPage(tmp_path)
    page.close()
    p = page.labels
    assert cli_main(["label", str(page.run), "--set", "LEFT", "4:5"]) == 0
    data = p.read_bytes()
    assert data.count(b"\r\n") == data.count(b"\n") == 13
    lines = data.split(b"\r\n")
    p.write_bytes(b"\r\n".join(lines[:6]) + b"\n" + b"\r\n".join(lines[6:]))  # one LF row among CRLF ones
    assert cli_main(["label", str(page.run), "--set", "RIGHT", "0:11"]) == 0
    data = p.read_bytes()
    assert data.count(b"\n") == 13 and data.count(b"\r\n") == 12
    assert data.split(b"\n")[5].endswith(b",expert,0,0") and _commands(page.run) == [4] * 12
