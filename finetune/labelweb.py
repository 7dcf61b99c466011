"""``finetune label RUN --web [HOST:]PORT``: label a recorded run's high-level commands in a browser.

  finetune label runs/run_000 --web 8090                                 http://127.0.0.1:8090/
  finetune label runs/run_000 --web 8090 --propose mission.waypoints     the route's proposals as a lane

The page scrubs the frames (slider, arrow keys), shows the GPS track on a map coloured by command, the
proposals of ``--propose ROUTE`` (the same replay through ``inference.route`` as the CLI's) as a separate
lane that is only written where the user accepts it, marks frames without a command, selects ranges with
the mouse or Shift+arrows, sets FOLLOW/LEFT/RIGHT/STRAIGHT, undoes, and saves: the save goes through
``finetune.label.LabelFile`` (only the command cells change, the file is replaced atomically), so the
labels.csv is the one ``finetune label --set`` writes. Without ``--web`` this is ``finetune.label.main``.

The server binds to localhost unless told otherwise; the one writing request (POST /save) must carry the
``X-Branchpilot`` header, which a cross-site page cannot send without a preflight this server never grants.
"""
import json
import logging
import math
import threading
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from finetune import label
from inference.errors import UserError
from inference.types import CommandCode
from inference.web import StaticHandler, make_server, parse_address, static_file, url_of

log = logging.getLogger(__name__)

PAGE = Path(__file__).resolve().parent / "static" / "label.html"
HEADER = "X-Branchpilot"
MAX_BODY = 8 << 20  # a save of 100k frames is ~0.5 MB of JSON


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
            if code is not None and code not in set(int(c) for c in CommandCode):
                raise UserError("frame %d: command %r is not one of 2..5" % (frame, code))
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
        session = self

        class Handler(StaticHandler):
            def cacheable(self, path: str) -> bool:
                return path.startswith("/frame/")

            def route(self, path: str, query: Dict[str, str]) -> Optional[Tuple[bytes, str]]:
                if path in ("/", "/index.html"):
                    return PAGE.read_bytes(), "text/html; charset=utf-8"
                if path == "/run.json":
                    return json.dumps(session.doc).encode(), "application/json"
                if path.startswith("/frame/") and path.endswith(".jpg"):
                    try:
                        n = int(path[len("/frame/"):-len(".jpg")])
                    except ValueError:
                        return None
                    jpg = session.frame_jpeg(n)
                    return (jpg, "image/jpeg") if jpg is not None else None
                if path == "/static/bp.css":
                    return static_file("bp.css"), "text/css"
                return None

            def do_POST(self) -> None:  # noqa: N802
                path, _ = self._query()
                if path != "/save":
                    self._send(404, b"not found\n", "text/plain")
                    return
                if self.headers.get(HEADER) != "label":
                    self._send(403, b"missing the X-Branchpilot header\n", "text/plain")
                    return
                n = int(self.headers.get("Content-Length") or 0)
                if not 0 < n <= MAX_BODY:
                    self._send(413, b"bad body size\n", "text/plain")
                    return
                try:
                    body = json.loads(self.rfile.read(n).decode("utf-8"))
                    commands = {int(f): (None if c is None else int(c))
                                for f, c in zip(body["frames"], body["commands"])}
                    result = session.save(commands)
                    self._send(200, json.dumps(result).encode(), "application/json")
                except (ValueError, KeyError, TypeError) as exc:
                    self._send(400, ("bad save request: %s\n" % exc).encode(), "text/plain")
                except UserError as exc:
                    self._send(400, (str(exc) + "\n").encode(), "text/plain")
                except OSError as exc:
                    self._send(500, ("could not write labels.csv: %s\n" % exc).encode(), "text/plain")

        return Handler


def serve(session: LabelSession, host: str, port: int):
    server = make_server(host, port, session.handler())
    return server, url_of(server)


def main(argv: List[str]) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if not args.web:
        return label.main(argv)
    from inference.cliutil import setup_logging

    setup_logging(args.verbose)
    if args.set or args.clear or args.sheets is not None or args.list_unlabelled or args.dry_run or args.overwrite:
        raise UserError("--web labels in the page: drop --set/--clear/--sheets/--list-unlabelled/--dry-run/"
                        "--overwrite (or run them without --web)")
    host, port = parse_address(args.web)
    session = LabelSession(Path(args.run), args.propose, args.vehicle)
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
