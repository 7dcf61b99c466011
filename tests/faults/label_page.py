"""The labelling page's server (``finetune label --web``) in this process on a synthetic recorded run, and a
raw HTTP client: each exchange is one connection that sends exactly the given bytes, half-closes, and
parses what comes back. Exceptions that reach the server's ``handle_error`` (what http.server prints as a
traceback) are kept in ``errors``."""
import http.client
import io
import socket
import sys
import threading
from pathlib import Path
from typing import List, NamedTuple, Optional, Sequence, Tuple

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "finetune"))
from ft_synth import write_run  # noqa: E402

from finetune import labelweb  # noqa: E402

# The run: 12 frames; a few labelled so that a save has something to change back.
COMMANDS = [2, 2, 3, 3, None, None, 4, 4, 5, 5, None, 2]


class Reply(NamedTuple):
    status: int
    headers: List[Tuple[str, str]]
    body: bytes


class _Unclosable(io.BytesIO):
    def close(self) -> None:  # HTTPResponse closes its file after a Connection: close reply
        pass


class _Bytes:
    def __init__(self, fp: io.BytesIO) -> None:
        self._fp = fp

    def makefile(self, *_: object, **__: object) -> io.BytesIO:
        return self._fp


def parse_replies(raw: bytes, first_method: str) -> Tuple[List[Reply], bytes]:
    """The responses in ``raw`` (the first to a ``first_method`` request, any later ones to GETs), and what
    is left that does not parse as one. Raises http.client errors on a malformed first response."""
    fp = _Unclosable(raw)
    out: List[Reply] = []
    while fp.tell() < len(raw):
        start = fp.tell()
        resp = http.client.HTTPResponse(_Bytes(fp), method=first_method if not out else "GET")
        try:
            resp.begin()
            body = resp.read()
        except (http.client.HTTPException, ValueError):
            if not out:
                raise
            return out, raw[start:]
        out.append(Reply(resp.status, resp.getheaders(), body))
    return out, b""


class LabelPage:
    """``finetune.labelweb`` serving a fresh run under ``root``; ``close()`` stops it."""

    def __init__(self, root: Path, host: str = "127.0.0.1", commands: Sequence[Optional[int]] = COMMANDS) -> None:
        self.run = write_run(root / "run", list(commands))
        self.labels = self.run / "labels.csv"
        self.session = labelweb.LabelSession(self.run)
        self.server, self.url = labelweb.serve(self.session, host, 0)
        self.port = self.server.server_address[1]
        self.errors: List[BaseException] = []
        self.server.handle_error = self._handle_error  # what would be a traceback on stderr
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._thread.start()

    @property
    def host(self) -> str:
        return "127.0.0.1:%d" % self.port

    def _handle_error(self, request: object, client_address: object) -> None:
        self.errors.append(sys.exc_info()[1])

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(5)

    def exchange(self, data: bytes, method: str = "POST", timeout_s: float = 10.0) -> Tuple[List[Reply], bytes]:
        """Send ``data`` on one connection, half-close, read to the end: (replies, unparsed rest)."""
        with socket.create_connection(("127.0.0.1", self.port), timeout=timeout_s) as s:
            try:
                s.sendall(data)
                s.shutdown(socket.SHUT_WR)
            except (BrokenPipeError, ConnectionResetError):
                pass  # it answered and closed before taking everything: the answer is still to be read
            chunks = []
            while True:
                try:
                    chunk = s.recv(65536)
                except ConnectionResetError:
                    break
                if not chunk:
                    break
                chunks.append(chunk)
        return parse_replies(b"".join(chunks), method)

    def post(self, body: bytes, headers: Optional[Sequence[Tuple[str, str]]] = None, path: str = "/save",
             method: str = "POST") -> Reply:
        """One request with these headers (default: what the page sends, Content-Length of ``body``)."""
        if headers is None:
            headers = self.page_headers(body)
        head = "%s %s HTTP/1.1\r\n" % (method, path) + "".join("%s: %s\r\n" % kv for kv in headers) + "\r\n"
        replies, _ = self.exchange(head.encode("latin-1") + body, method)
        assert replies, "no response at all"
        return replies[0]

    def page_headers(self, body: bytes, **over: Optional[str]) -> List[Tuple[str, str]]:
        """The headers the page's save sends; ``over`` replaces (None: drops) one, ``_`` for ``-``."""
        h = {"Host": self.host, "Origin": "http://" + self.host, "X-Branchpilot": "label",
             "Content-Type": "application/json", "Content-Length": str(len(body))}
        for k, v in over.items():
            k = k.replace("_", "-")
            if v is None:
                h.pop(k, None)
            else:
                h[k] = v
        return list(h.items())
