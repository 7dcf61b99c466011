"""``finetune label RUN --web [HOST:]PORT``: label a recorded run's high-level commands in a browser.

  finetune label runs/run_000 --web 8090                                 http://127.0.0.1:8090/
  finetune label runs/run_000 --web 8090 --propose mission.waypoints     the route's proposals as a lane
  finetune label sel.json --web 8090                                     a finetune select selection's frames

The page scrubs the frames (slider, arrow keys), shows the GPS track on a map coloured by command, the
proposals of ``--propose ROUTE`` (the same replay through ``inference.route`` as the CLI's) as a separate
lane that is only written where the user accepts it, marks frames without a command, selects ranges with
the mouse or Shift+arrows, sets FOLLOW/LEFT/RIGHT/STRAIGHT, undoes, and saves: the save goes through
``finetune.label.LabelFile`` (only the command cells change, the file is replaced atomically), so the
labels.csv is the one ``finetune label --set`` writes. Without ``--web`` this is ``finetune.label.main``.

The server binds to localhost unless told otherwise. It answers only requests whose Host names it and
whose Origin is its own page (``inference.web.HostRule``: a DNS-rebinding page is refused with 403), and
the one writing request (POST /save) must also carry the ``X-Branchpilot`` header, which a cross-site page
cannot send without a preflight this server never grants. A save's body is JSON
``{"frames": [int, ...], "commands": [2..5 or null, ...]}`` of at most ``MAX_BODY`` bytes, checked before
anything is written (``parse_save``): anything else is a 4xx naming the field, and labels.csv is untouched.
"""
import json
import logging
import math
import re
import threading
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from finetune import label
from inference.errors import UserError
from inference.types import CommandCode
from inference.web import StaticHandler, make_server, parse_address, static_file, url_of

log = logging.getLogger(__name__)

PAGE = Path(__file__).resolve().parent / "static" / "label.html"
HEADER = "X-Branchpilot"
MAX_BODY = 8 << 20  # a save of 100k frames is ~1 MB of JSON
CODES = tuple(int(c) for c in CommandCode)
_CODES_TEXT = ", ".join("%d %s" % (int(c), c.name) for c in CommandCode)
# A frame number or command code has a few digits; a longer integer is refused before it is converted
# (int() of a megabyte of digits is seconds of CPU).
_MAX_DIGITS = 18


class BadSave(ValueError):
    """A save request refused before anything was written: ``status`` and one line naming the field."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


def _no_constant(name: str) -> Any:
    raise BadSave("%s is not JSON: frames and commands are integers (or null)" % name)


def _short_int(text: str) -> int:
    if len(text.lstrip("-")) > _MAX_DIGITS:
        raise BadSave("an integer of %d digits is no frame number or command code" % len(text))
    return int(text)


def _unique_keys(pairs: List[Tuple[str, Any]]) -> Dict[str, Any]:
    doc: Dict[str, Any] = {}
    for k, v in pairs:
        if k in doc:
            raise BadSave("key %s appears twice in one object" % _short(k))
        doc[k] = v
    return doc


def _short(value: Any, n: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= n else text[:n - 3] + "..."


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def parse_save(data: bytes, frames: Sequence[int]) -> Dict[int, Optional[int]]:
    """A save request's body -> {frame: command or None}, or BadSave naming the first thing wrong.

    The body is ``{"frames": [...], "commands": [...]}`` of equal length, each frame one of ``frames`` (the
    run's) at most once, each command one of the CARLA codes 2..5 or null. Nothing else is taken: no
    floats (2.9 is not 2), no booleans, no strings, no NaN/Infinity, no other keys."""
    body = _save_body(data)
    got_frames, got_codes = body["frames"], body["commands"]
    if len(got_frames) != len(got_codes):
        raise BadSave("frames and commands differ in length (%d and %d): send one command per frame"
                      % (len(got_frames), len(got_codes)))
    known = set(frames)
    out: Dict[int, Optional[int]] = {}
    for i, (frame, code) in enumerate(zip(got_frames, got_codes)):
        if not _is_int(frame):
            raise BadSave("frames[%d]: %s is not a frame number" % (i, _short(frame)))
        if frame not in known:
            raise BadSave("frames[%d]: %d is not a frame of this run: reload the page" % (i, frame))
        if frame in out:
            raise BadSave("frames[%d]: frame %d appears twice" % (i, frame))
        if code is not None and not (_is_int(code) and code in CODES):
            raise BadSave("commands[%d]: %s is not a command code: %s, or null (unlabelled)"
                          % (i, _short(code), _CODES_TEXT))
        out[frame] = code
    return out


def _save_body(data: bytes) -> Dict[str, List[Any]]:
    """The body as a JSON object holding exactly the lists frames and commands, or BadSave."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadSave("the body is not UTF-8 (byte %d): send JSON" % exc.start) from None
    try:
        body = json.loads(text, parse_constant=_no_constant, parse_int=_short_int, object_pairs_hook=_unique_keys)
    except BadSave:
        raise
    except RecursionError:
        raise BadSave("the body nests too deeply: send {\"frames\": [...], \"commands\": [...]}") from None
    except ValueError as exc:
        raise BadSave("the body is not JSON (%s)" % exc) from None
    if not isinstance(body, dict):
        raise BadSave("the body is a JSON %s: send an object {\"frames\": [...], \"commands\": [...]}"
                      % type(body).__name__)
    extra = sorted(set(body) - {"frames", "commands"})
    if extra:
        raise BadSave("unknown key %s: a save has frames and commands only" % _short(extra[0]))
    for key in ("frames", "commands"):
        if key not in body:
            raise BadSave("%s is missing: a save has frames and commands" % key)
        if not isinstance(body[key], list):
            raise BadSave("%s is a JSON %s: send a list" % (key, type(body[key]).__name__))
    return body


def build_parser():
    p = label.build_parser()
    p.add_argument("--web", metavar="[HOST:]PORT",
                   help="label in the browser: serve the labelling page on localhost:PORT or HOST:PORT "
                        "(0 = a free port); --propose ROUTE shows the route's commands as a lane")
    return p


def _num(v: str) -> Optional[float]:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def proposals(run: Path, route: str, vehicle: Optional[str]) -> List[Optional[int]]:
    """The command ``--propose`` would write on every row (None: no fix / no route there); nothing written."""
    scratch = label.LabelFile(run)
    for ln in scratch.rows():
        scratch.set_command(ln, None)
    label.propose(scratch, route, vehicle, overwrite=True)
    return [scratch.command_of(ln) for ln in scratch.rows()]


class LabelSession:
    """One run being labelled: the document the page loads, frames, and the save."""

    def __init__(self, run: Path, propose_route: Optional[str] = None, vehicle: Optional[str] = None) -> None:
        self.run = Path(run)
        lf = label.LabelFile(self.run)
        self.reader = lf.reader
        rows = lf.rows()
        if not rows:
            raise UserError("%s has no rows: nothing to label" % lf.path)
        self.frames = [ln.frame for ln in rows]
        self.saves = 0
        self._lock = threading.Lock()
        proposed = proposals(self.run, propose_route, vehicle) if propose_route else None
        self.doc = self._document(lf, rows, proposed, propose_route)

    def _document(self, lf: label.LabelFile, rows: List[Any], proposed: Optional[List[Optional[int]]],
                  route: Optional[str]) -> Dict[str, Any]:
        from inference.geodesy import LocalFrame

        recs = [dict(zip(lf.header, ln.cells)) for ln in rows]
        fixes = [(_num(r.get("lat_deg")), _num(r.get("lon_deg"))) for r in recs]
        origin = next(((a, b) for a, b in fixes if a is not None and b is not None), None)
        track: List[Optional[List[float]]] = []
        if origin is not None:
            frame = LocalFrame(origin[0], origin[1])
            for a, b in fixes:
                track.append([round(v, 2) for v in frame.to_enu(a, b)] if a is not None and b is not None else None)
        route_en: List[List[float]] = []
        if route and origin is not None:
            from inference.routefile import read_route

            r = read_route(route)
            route_en = [[round(v, 2) for v in frame.to_enu(w.lat_deg, w.lon_deg)] for w in r.waypoints]
        return {
            "run": self.run.name, "path": str(lf.path), "frames": self.frames,
            "commands": [lf.command_of(ln) for ln in rows], "proposed": proposed, "propose_route": route or "",
            "t_s": [_num(r.get("t_s")) for r in recs], "steer": [_num(r.get("steer")) for r in recs],
            "speed_mps": [_num(r.get("speed_mps")) for r in recs], "source": [r.get("source", "") for r in recs],
            "track": track, "route": route_en,
            "codes": {c.name: int(c) for c in CommandCode},
        }

    def frame_jpeg(self, frame: int) -> Optional[bytes]:
        p = self.reader.frame_path(frame)
        return p.read_bytes() if p.is_file() else None

    def save(self, commands: Dict[int, Optional[int]]) -> Dict[str, Any]:
        """Write these frame -> command (None = unlabelled) into labels.csv through LabelFile (atomic)."""
        for frame, code in commands.items():
            if code is not None and not (_is_int(code) and code in CODES):
                raise UserError("frame %s: command %s is not one of %s" % (frame, _short(code), _CODES_TEXT))
        with self._lock:
            lf = label.LabelFile(self.run)  # fresh: whatever else changed in the file since is kept
            changed = 0
            for ln in lf.rows():
                if ln.frame in commands:
                    changed += lf.set_command(ln, commands[ln.frame])
            if changed:
                lf.save()
            self.saves += 1
            unl = sum(1 for ln in lf.rows() if lf.command_of(ln) is None)
            return {"changed": changed, "path": str(lf.path), "unlabelled": unl, "frames": len(lf.rows())}

    def handler(self) -> type:
        """The request handler class of this session's server."""
        return handler_for(self)


def handler_for(session: Any) -> type:
    """A LabelHandler class serving ``session`` (a LabelSession or a selection's SelectionSession)."""
    return type("Handler", (LabelHandler,), {"session": session})


class LabelHandler(StaticHandler):
    """The labelling page's requests: the page, run.json, frames and POST /save. ``session``: the
    LabelSession (or anything with its ``doc``, ``frames``, ``frame_jpeg`` and ``save``) it serves."""

    session: Any = None

    def cacheable(self, path: str) -> bool:
        return path.startswith("/frame/")

    def route(self, path: str, query: Dict[str, str]) -> Optional[Tuple[bytes, str]]:
        if path in ("/", "/index.html"):
            return PAGE.read_bytes(), "text/html; charset=utf-8"
        if path == "/run.json":
            return json.dumps(self.session.doc).encode(), "application/json"
        if path.startswith("/frame/") and path.endswith(".jpg"):
            try:
                n = int(path[len("/frame/"):-len(".jpg")])
            except ValueError:
                return None
            jpg = self.session.frame_jpeg(n)
            return (jpg, "image/jpeg") if jpg is not None else None
        if path == "/static/bp.css":
            return static_file("bp.css"), "text/css"
        return None

    def do_POST(self) -> None:  # noqa: N802
        if not self.check_origin(writing=True):
            return
        path, _ = self._query()
        if path != "/save":
            self._refuse_request(404, "not found: the page saves to POST /save")
            return
        if self.headers.get(HEADER) != "label":
            self._refuse_request(403, "refused: missing the %s header: save from the page" % HEADER)
            return
        try:
            n = self._body_length()
            data = self.rfile.read(n)  # socket.timeout past BODY_TIMEOUT_S: http.server drops it
            if len(data) != n:
                raise BadSave("the body was cut short: %d of %d bytes" % (len(data), n))
            commands = parse_save(data, self.session.frames)
        except BadSave as exc:
            self._refuse_request(exc.status, "bad save request: %s" % exc)
            return
        self._save(commands)

    def _save(self, commands: Dict[int, Optional[int]]) -> None:
        try:
            result = self.session.save(commands)
        except UserError as exc:
            self._send(400, (str(exc) + "\n").encode(), "text/plain; charset=utf-8")
            return
        except OSError as exc:
            self._send(500, ("could not write labels.csv: %s\n" % exc).encode(), "text/plain; charset=utf-8")
            return
        self._send(200, json.dumps(result).encode(), "application/json")

    def _body_length(self) -> int:
        if "Transfer-Encoding" in self.headers:
            raise BadSave("Transfer-Encoding is not read here: send the body with a Content-Length", 411)
        lengths = self.headers.get_all("Content-Length") or []
        if not lengths:
            raise BadSave("no Content-Length: send the body with one", 411)
        text = lengths[0].strip()
        if len(lengths) > 1 or not re.fullmatch(r"[0-9]{1,12}", text):
            raise BadSave("Content-Length %s is not one byte count"
                          % _short(", ".join(lengths)))
        n = int(text)
        if n == 0:
            raise BadSave("the body is empty: send {\"frames\": [...], \"commands\": [...]}")
        if n > MAX_BODY:
            raise BadSave("a body of %d bytes is over the %d-byte limit of a save" % (n, MAX_BODY), 413)
        return n


def serve(session: Any, host: str, port: int):
    server = make_server(host, port, handler_for(session))
    return server, url_of(server)


def main(argv: List[str]) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    from finetune.selection import open_labels, open_session  # a run, or a finetune select selection's frames

    if not args.web:
        return label.main(argv, open_labels)
    from inference.cliutil import setup_logging

    setup_logging(args.verbose)
    if args.set or args.clear or args.sheets is not None or args.list_unlabelled or args.dry_run or args.overwrite:
        raise UserError("--web labels in the page: drop --set/--clear/--sheets/--list-unlabelled/--dry-run/"
                        "--overwrite (or run them without --web)")
    host, port = parse_address(args.web)
    session = open_session(Path(args.run), args.propose, args.vehicle) or \
        LabelSession(Path(args.run), args.propose, args.vehicle)
    server, url = serve(session, host, port)
    print("labelling %s (%d frames) at %s  (Ctrl+C to stop; save in the page)"
          % (session.run, len(session.frames), url), flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
