"""Fuzz of the labelling page's server (hypothesis): random methods, paths, Host / Origin / Referer /
X-Branchpilot headers, Content-Lengths (right, wrong, not numbers, doubled, missing) and bodies (saves with
random JSON values, NaN and Infinity, deep nesting, raw bytes), each on its own connection. Every request
gets a well-formed HTTP response (status line, Content-Length that matches, a one-line text body for an
error), no exception reaches the server (what http.server prints as a traceback) and nothing is logged as
an error; labels.csv changes only on a 200 to a POST /save from this server's own page, stays a valid
labels.csv with CRLF rows, and no file appears anywhere but there."""
import json
import os
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from label_page import COMMANDS, LabelPage

from inference.recording import RunReader

N_FRAMES = len(COMMANDS)
SAVE_KEYS = ("frames", "commands")


def _tree(root: Path):
    return sorted((str(p.relative_to(root)), p.is_dir()) for p in root.rglob("*"))


json_scalar = st.one_of(
    st.none(), st.booleans(), st.integers(-3, N_FRAMES + 3), st.sampled_from([2, 3, 4, 5]), st.integers(),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6))
json_value = st.recursive(json_scalar, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=4), inner, max_size=3)), max_leaves=12)


@st.composite
def save_body(draw) -> bytes:
    kind = draw(st.sampled_from(["save", "save", "json", "deep", "bytes"]))
    if kind == "save":  # the page's shape, with random cells: mostly valid, sometimes one bad value
        n = draw(st.integers(0, N_FRAMES + 1))
        frames = draw(st.lists(st.one_of(st.integers(0, N_FRAMES - 1), json_scalar), min_size=n, max_size=n))
        codes = draw(st.lists(st.one_of(st.sampled_from([2, 3, 4, 5, None]), json_scalar), min_size=n,
                              max_size=draw(st.sampled_from([n, n, n + 1]))))
        doc = {"frames": frames, "commands": codes}
        if draw(st.booleans()):
            doc[draw(st.sampled_from(SAVE_KEYS + ("extra",)))] = draw(json_value)
        return json.dumps(doc).encode()  # allow_nan: writes NaN / Infinity, as a hostile client would
    if kind == "json":
        return json.dumps(draw(json_value)).encode()
    if kind == "deep":
        k = draw(st.sampled_from([1000, 5000, 100000]))
        return draw(st.sampled_from([b"[", b'{"a":'])) * k
    return draw(st.binary(max_size=64))


@st.composite
def request(draw, page: LabelPage):
    """(bytes to send, method, whether the page itself could have sent it). Half the requests are the
    page's own save with one or two of its parts replaced, the rest are drawn part by part."""
    me = page.host
    mutate = set(draw(st.lists(st.sampled_from(["method", "path", "host", "origin", "referer", "header",
                                                "length", "chunked"]), max_size=2)))
    wild = draw(st.booleans())

    def part(name, page_value, strategy):
        return draw(strategy) if wild or name in mutate else page_value

    method = part("method", "POST", st.sampled_from(["POST"] * 4 + ["GET", "HEAD", "PUT", "DELETE", "OPTIONS",
                                                                    "PATCH", "BREW"]))
    path = part("path", "/save", st.one_of(
        st.sampled_from(["/save"] * 4 + ["/save?x=1", "//save", "/", "/run.json", "/frame/3.jpg",
                                         "/frame/../../labels.csv.jpg", "/%2e%2e/run/labels.csv", "*",
                                         "/static/bp.css"]),
        st.text(st.characters(min_codepoint=33, max_codepoint=126), max_size=12).map(lambda t: "/" + t)))
    body = draw(save_body())
    headers = []
    host = part("host", me, st.sampled_from([me, "localhost:%d" % page.port, "[::1]:%d" % page.port,
                                             "attacker.example:%d" % page.port, "attacker.example",
                                             "127.0.0.1.nip.io", "", "[::1", "127.0.0.1:http", None, "twice"]))
    if host == "twice":
        headers += [("Host", me), ("Host", "attacker.example")]
    elif host is not None:
        headers.append(("Host", host))
    origin = part("origin", "same", st.sampled_from([None, "same", "http://attacker.example", "null",
                                                     "https://" + me, "http://" + me + ".evil", "garbage"]))
    if origin is not None:
        headers.append(("Origin", "http://" + (host if host not in (None, "twice") else me)
                        if origin == "same" else origin))
    referer = part("referer", None, st.sampled_from([None, "http://attacker.example/", "http://%s/" % me]))
    if referer is not None:
        headers.append(("Referer", referer))
    header = part("header", "label", st.sampled_from(["label", None, "LABEL", ""]))
    if header is not None:
        headers.append(("X-Branchpilot", header))
    length = part("length", "right", st.sampled_from(["right", None, "abc", "-1", "0", "+5", "1e3", " 7 ",
                                                      "shorter", "longer", "huge", "twice"]))
    n = len(body)
    value = {"right": str(n), "shorter": str(max(0, n - 3)), "longer": str(n + 10), "huge": "99999999999",
             "twice": None}.get(length, length)
    if length == "twice":
        headers += [("Content-Length", str(n)), ("Content-Length", str(n + 1))]
    elif value is not None:
        headers.append(("Content-Length", value))
    chunked = part("chunked", False, st.booleans())
    if chunked:
        headers.append(("Transfer-Encoding", "chunked"))
    head = "%s %s HTTP/1.1\r\n" % (method, path) + "".join("%s: %s\r\n" % kv for kv in headers) + "\r\n"
    legit = (method == "POST" and path.partition("?")[0] == "/save" and header == "label"
             and host in (me, "localhost:%d" % page.port, "[::1]:%d" % page.port)
             and (origin == "same" or (origin is None and referer in (None, "http://%s/" % me)))
             and length in ("right", " 7 " if n == 7 else "right") and not chunked)
    return head.encode("latin-1") + body, method, legit


def test_fuzz_label_page_requests(tmp_path, caplog, monkeypatch):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)  # a relative write anywhere would land here
    page = LabelPage(tmp_path / "page")
    outside = _tree(tmp_path)
    stats = {}
    try:
        @settings(max_examples=200, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(req=request(page))
        def one(req):
            data, method, legit = req
            before = page.labels.read_bytes()
            replies, rest = page.exchange(data, method)
            assert not page.errors, "exception in the server: %r" % page.errors
            assert replies, "no response to %r" % data[:200]
            first = replies[0]
            stats[first.status] = stats.get(first.status, 0) + 1
            assert 200 <= first.status < 600
            hdrs = {k.lower(): v for k, v in first.headers}
            if method != "HEAD":
                assert int(hdrs["content-length"]) == len(first.body)
            if first.status >= 400 and method != "HEAD" and not hdrs.get("content-type", "").startswith("text/html"):
                text = first.body.decode("utf-8")
                assert text.endswith("\n") and text.count("\n") == 1 and "Traceback" not in text, text
            assert "Traceback" not in first.body.decode("utf-8", "replace")
            assert rest == b"" or rest.startswith(b"HTTP/1."), rest[:200]
            after = page.labels.read_bytes()
            if after != before:
                assert first.status == 200 and legit, (first, data[:300])
                rows = RunReader(page.run).rows
                assert len(rows) == N_FRAMES and all(r.command in (None, 2, 3, 4, 5) for r in rows)
                assert after.count(b"\r\n") == after.count(b"\n") == N_FRAMES + 1
            if first.status == 200 and method == "POST":
                assert legit, data[:300]
            assert [q.name for q in page.run.iterdir() if q.name.startswith("labels.csv")] == ["labels.csv"]

        one()
    finally:
        page.close()
    assert _tree(tmp_path) == outside and os.listdir(cwd) == []
    assert not [r for r in caplog.records if r.levelname in ("ERROR", "CRITICAL")]
    assert stats.get(200) and stats.get(400) and stats.get(403), stats  # it did reach the save and its refusals
    print("label page fuzz: replies by status", dict(sorted(stats.items())))
