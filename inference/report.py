"""Run report pages: ``index.html`` in a ``drive --sim`` report folder and in a ``sitl bench`` folder.

Static HTML, no server and no script needed: the trajectory as inline SVG over the town map (a small
JPEG, inline for a drive, one file per town for a benchmark), the latency histogram, the steps per
command, the neutral reasons, and for a benchmark the success table with a link to each episode's page
(``episodes/NNN.html``: that episode's trajectory and steps). Coordinates are local ENU metres (east,
north); the drive's GPS log is converted with the map's home, the benchmark's poses already are.
"""
import base64
import html
import json
import math
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from inference.types import CommandCode

STATIC = Path(__file__).resolve().parent / "static"
COLOURS = {2: "#c9ced6", 3: "#ff9a2e", 4: "#4d8dff", 5: "#3ccf6e", None: "#6b7280"}
MAP_MAX_PX = 900  # the report's map JPEG: enough for the page, ~100-200 kB
OUTCOME_BADGE = {"success": "ok", "timeout": "warn", "stopped": "warn", "offroad": "bad", "collision": "bad"}

Point = Tuple[float, float]


def esc(x: Any) -> str:
    return html.escape(str(x))


def page(title: str, body: str, subtitle: str = "") -> str:
    css = (STATIC / "bp.css").read_text(encoding="utf-8")
    return ("<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>%s</title>"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><style>%s\n%s</style></head>"
            "<body><header><h1>branchpilot <span>%s</span></h1><span class=\"spacer\"></span>"
            "<span class=\"meta\">%s</span></header><main>%s</main></body></html>\n"
            % (esc(title), css, _CSS, esc(title), esc(subtitle), body))


_CSS = """
.row2 { display: grid; grid-template-columns: minmax(0, 1.4fr) minmax(0, 1fr); gap: 10px; align-items: start; }
.stack { display: grid; gap: 10px; align-content: start; }
.cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(150px, 1fr)); gap: 8px; margin-bottom: 10px; }
.card { background: var(--panel); border: 1px solid var(--line); border-radius: 6px; padding: 8px 10px; }
.card span { color: var(--dim); font-size: 11px; text-transform: uppercase; letter-spacing: .6px; }
.card b { display: block; font-size: 20px; font-variant-numeric: tabular-nums; margin-top: 2px; }
svg.traj { width: 100%; display: block; background: #101318; border-radius: 4px; }
svg.hist { width: 100%; display: block; }
.legend { font-size: 11px; color: var(--dim); margin-top: 6px; }
.legend i { display: inline-block; width: 10px; height: 10px; border-radius: 2px; margin: 0 4px 0 10px; vertical-align: -1px; }
table.kv td a { text-decoration: none; }
"""


def map_jpeg(map_dir: Path) -> Optional[Tuple[bytes, Dict[str, float], Dict[str, Any]]]:
    """The town map of a report folder (``sitl map``'s map.png + map.json) as a small JPEG, its extent and
    map.json itself."""
    import cv2

    png, meta = map_dir / "map.png", map_dir / "map.json"
    if not (png.is_file() and meta.is_file()):
        return None
    geo = json.loads(meta.read_text())
    img = cv2.imread(str(png))
    if img is None:
        return None
    return encode_map(img, geo["origin_east_m"], geo["origin_north_m"], geo["m_per_px"]) + (geo,)


def encode_map(img: np.ndarray, east0_m: float, north0_m: float, m_per_px: float) -> Tuple[bytes, Dict[str, float]]:
    """A BGR top view whose bottom-left pixel is at (east0_m, north0_m) -> (JPEG bytes, extent)."""
    import cv2

    h, w = img.shape[:2]
    scale = min(1.0, MAP_MAX_PX / float(max(h, w)))
    if scale < 1.0:
        img = cv2.resize(img, (max(1, int(w * scale)), max(1, int(h * scale))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), 72])
    extent = {"east0_m": east0_m, "north0_m": north0_m, "width_m": w * m_per_px, "height_m": h * m_per_px}
    return buf.tobytes(), extent


def _runs(codes: Sequence[Optional[int]]) -> List[Tuple[int, int, Optional[int]]]:
    out: List[Tuple[int, int, Optional[int]]] = []
    for i, c in enumerate(codes):
        if out and out[-1][2] == c:
            out[-1] = (out[-1][0], i, c)
        else:
            out.append((i, i, c))
    return out


def trajectory_svg(route: Sequence[Point], path: Sequence[Point], codes: Sequence[Optional[int]],
                   extent: Optional[Dict[str, float]] = None, map_href: str = "", pad_m: float = 12.0) -> str:
    """Route (grey), the drive coloured by command, start and end; over the map where given."""
    pts = list(route) + list(path)
    if extent is not None and map_href:
        e0, n0, w, h = extent["east0_m"], extent["north0_m"], extent["width_m"], extent["height_m"]
    elif pts:
        es, ns = [p[0] for p in pts], [p[1] for p in pts]
        e0, n0 = min(es) - pad_m, min(ns) - pad_m
        w, h = max(es) - e0 + pad_m, max(ns) - n0 + pad_m
    else:
        e0, n0, w, h = -10.0, -10.0, 20.0, 20.0
    k = max(w, h) / 500.0

    def xy(p: Point) -> str:
        return "%.2f,%.2f" % (p[0] - e0, h - (p[1] - n0))

    parts = ['<svg class="traj" viewBox="0 0 %.2f %.2f" style="aspect-ratio:%.4f" xmlns="http://www.w3.org/2000/svg">'
             % (w, h, w / h)]
    if extent is not None and map_href:
        parts.append('<image href="%s" x="0" y="0" width="%.2f" height="%.2f" preserveAspectRatio="none" '
                     'opacity=".8"/>' % (map_href, w, h))
    if route:
        parts.append('<polyline points="%s" fill="none" stroke="#ffd21f" stroke-opacity=".55" stroke-width="%.2f" '
                     'stroke-linejoin="round"/>' % (" ".join(xy(p) for p in route), 5 * k))
    for lo, hi, c in _runs(codes):
        seg = path[lo:min(len(path), hi + 2)]
        if len(seg) > 1:
            parts.append('<polyline points="%s" fill="none" stroke="%s" stroke-width="%.2f" stroke-linejoin="round" '
                         'stroke-linecap="round"/>' % (" ".join(xy(p) for p in seg), COLOURS.get(c, "#6b7280"), 2.4 * k))
    if route:
        for p, colour in ((route[0], "#3ccf6e"), (route[-1], "#ff5a5a")):
            x, y = xy(p).split(",")
            parts.append('<circle cx="%s" cy="%s" r="%.2f" fill="%s" stroke="#000" stroke-width="%.2f"/>'
                         % (x, y, 5 * k, colour, k))
    if path:
        x, y = xy(path[-1]).split(",")
        parts.append('<circle cx="%s" cy="%s" r="%.2f" fill="#fff" stroke="#000" stroke-width="%.2f"/>' % (x, y, 3.5 * k, k))
    parts.append("</svg>")
    return "".join(parts)


def legend() -> str:
    items = "".join('<i style="background:%s"></i>%s' % (COLOURS[int(c)], c.name) for c in CommandCode)
    return ('<div class="legend">%s<i style="background:#ffd21f;opacity:.6"></i>route'
            '<i style="background:#3ccf6e;border-radius:50%%"></i>start<i style="background:#ff5a5a;border-radius:50%%"></i>goal'
            '<i style="background:#fff;border-radius:50%%"></i>end of the drive</div>' % items)


def histogram_svg(values: Sequence[float], unit: str = "ms", bins: int = 40) -> str:
    if not values:
        return '<div class="dim">no samples</div>'
    v = np.asarray(values, float)
    hi = max(float(np.percentile(v, 99.5)) * 1.1, 1e-3)
    counts, _ = np.histogram(np.clip(v, 0, hi), bins=bins, range=(0, hi))
    W, H, L, B, R = 600.0, 200.0, 34.0, 22.0, 22.0
    top = float(max(1, counts.max()))
    bw = (W - L - R) / bins
    parts = ['<svg class="hist" viewBox="0 0 %d %d" xmlns="http://www.w3.org/2000/svg">' % (W, H)]
    for i, c in enumerate(counts):
        bh = (H - B - 10) * c / top
        parts.append('<rect x="%.1f" y="%.1f" width="%.1f" height="%.1f" fill="#4d8dff"/>'
                     % (L + i * bw, H - B - bh, max(0.5, bw - 1), bh))
    for q, colour, dy in ((50, "#3ccf6e", 12), (99, "#ff5a5a", 24)):
        x = L + (W - L - R) * float(np.percentile(v, q)) / hi
        parts.append('<line x1="%.1f" x2="%.1f" y1="4" y2="%.1f" stroke="%s" stroke-width="1.5" stroke-dasharray="4 3"/>'
                     '<text x="%.1f" y="%d" style="fill:%s">p%d %.1f %s</text>'
                     % (x, x, H - B, colour, x + 4, dy, colour, q, np.percentile(v, q), unit))
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        x = L + (W - L - R) * frac
        parts.append('<text x="%.1f" y="%.1f" text-anchor="middle">%.1f</text>' % (x, H - 6, hi * frac))
    parts.append('<text x="%.1f" y="%.1f" text-anchor="end">%s</text>' % (W - 2, H - B + 4, unit))
    parts.append('<text x="4" y="14">%d</text><text x="4" y="%.1f">0</text>' % (top, H - B))
    parts.append('<line x1="%.1f" x2="%.1f" y1="%.1f" y2="%.1f" stroke="#343a46"/>' % (L, W - R, H - B, H - B))
    parts.append("</svg>")
    return "".join(parts)


def _cards(items: Iterable[Tuple[str, str]]) -> str:
    return '<div class="cards">%s</div>' % "".join('<div class="card"><span>%s</span><b>%s</b></div>'
                                                   % (esc(k), v) for k, v in items)


def _table(head: Sequence[str], rows: Iterable[Sequence[Any]], num_from: int = 1) -> str:
    th = "".join('<th class="%s">%s</th>' % ("num" if i >= num_from else "", esc(h)) for i, h in enumerate(head))
    body = "".join("<tr>%s</tr>" % "".join('<td class="%s">%s</td>' % ("num" if i >= num_from else "", c)
                                           for i, c in enumerate(r)) for r in rows)
    return '<table class="kv"><tr>%s</tr>%s</table>' % (th, body)


def _name(code: Optional[int]) -> str:
    return CommandCode(code).name if code in (2, 3, 4, 5) else "none"


def _cmd_cell(code: Optional[int]) -> str:
    return '<span class="cmd-%s">%s</span>' % (_name(code).upper() if code in (2, 3, 4, 5) else "NONE", _name(code))


def per_command_rows(codes: Sequence[Optional[int]], engaged: Sequence[bool], speeds: Sequence[Optional[float]],
                     steers: Sequence[Optional[float]], period_s: float) -> List[List[str]]:
    rows = []
    for code in [2, 3, 4, 5, None]:
        idx = [i for i, c in enumerate(codes) if c == code]
        if not idx:
            continue
        sp = [v for v in (speeds[i] for i in idx) if v is not None and math.isfinite(v)]
        st = [abs(v) for v in (steers[i] for i in idx) if v is not None and math.isfinite(v)]
        rows.append([_cmd_cell(code), str(len(idx)), str(sum(1 for i in idx if engaged[i])),
                     "%.1f" % (len(idx) * period_s), "%.2f" % (sum(sp) / len(sp)) if sp else "–",
                     "%.3f" % (sum(st) / len(st)) if st else "–"])
    return rows


PER_COMMAND_HEAD = ["command", "steps", "engaged", "≈ s", "mean speed m/s", "mean |steer|"]


# --------------------------------------------------------------------------- drive --sim

def write_drive_report(out: Path, steps: List[Dict[str, Any]], route_latlon: List[Tuple[float, float]],
                       summary: Dict[str, Any]) -> Path:
    """``out/index.html`` for a ``drive --sim`` run from its step log, route and summary."""
    from inference.geodesy import LocalFrame

    m = map_jpeg(out)
    if m is not None:
        jpg, extent, geo = m
        frame = LocalFrame(geo["home_lat_deg"], geo["home_lon_deg"])
        href = "data:image/jpeg;base64," + base64.b64encode(jpg).decode()
    else:
        extent, href = None, ""
        first = route_latlon[0] if route_latlon else next(((s["lat_deg"], s["lon_deg"]) for s in steps
                                                           if s.get("lat_deg") is not None), (0.0, 0.0))
        frame = LocalFrame(first[0], first[1])
    route = [frame.to_enu(a, b) for a, b in route_latlon]
    located = [s for s in steps if s.get("lat_deg") is not None and s.get("lon_deg") is not None]
    path = [frame.to_enu(s["lat_deg"], s["lon_deg"]) for s in located]
    codes = [s.get("command") if s.get("command") in (2, 3, 4, 5) else None for s in located]
    lat = [s["ms"]["latency"] for s in steps if s.get("ms", {}).get("latency") is not None]
    times = [s["t_s"] for s in steps if s.get("t_s") is not None]
    period = (times[-1] - times[0]) / max(1, len(times) - 1) if len(times) > 1 else 0.05
    all_codes = [s.get("command") if s.get("command") in (2, 3, 4, 5) else None for s in steps]
    rows = per_command_rows(all_codes, [bool(s.get("sent", {}).get("engaged")) for s in steps],
                            [s.get("speed_mps") for s in steps], [s.get("sent", {}).get("steer") for s in steps], period)
    reasons: Dict[str, List[Any]] = {}
    prev = ""
    for s in steps:
        r = s.get("reason") or ""
        if r and r != prev:
            base = r.split(" (")[0]
            reasons.setdefault(base, [0, s.get("t_s")])[0] += 1
        prev = r
    goal = bool(summary.get("goal_reached"))
    lat_ms = summary.get("latency_ms", {})
    cards = _cards([
        ("result", '<span class="badge %s">%s</span>' % ("ok" if goal else "warn", "GOAL REACHED" if goal
                                                          else esc(summary.get("reason", "not reached")).upper())),
        ("distance", "%.1f m" % summary.get("distance_driven_m", 0.0)),
        ("duration", "%.1f s" % (summary.get("duration_s") or 0.0)),
        ("loop rate", "%s Hz" % summary.get("loop_rate_hz", "–")),
        ("latency p50 / p99", "%s / %s ms" % tuple("%.1f" % v if isinstance(v, (int, float)) else "–"
                                                   for v in (lat_ms.get("p50"), lat_ms.get("p99")))),
        ("overruns", str(summary.get("overruns", "–"))),
        ("engaged steps", "%s of %s" % (summary.get("engaged_steps", "–"), summary.get("steps", len(steps)))),
    ])
    timing_rows = []
    for key in ("latency_ms", "inference_ms", "step_ms"):
        d = summary.get(key) or {}
        timing_rows.append([esc(key.replace("_ms", "")), str(d.get("p50", "–")), str(d.get("p99", "–"))])
    reason_rows = [[esc(k), str(v[0]), "%.1f" % v[1] if v[1] is not None else "–"] for k, v in
                   sorted(reasons.items(), key=lambda kv: -kv[1][0])]
    files = [f for f in ("summary.json", "drive.jsonl", "trajectory.png", "latency.png", "route.waypoints", "sitl.log")
             if (out / f).exists()]
    body = (cards + '<div class="row2"><section class="panel"><h2>Trajectory <small class="dim">%d GPS fixes</small></h2>%s%s'
            '</section><div class="stack"><section class="panel"><h2>Latency <small class="dim">capture → MAVLink sent, '
            '%d frames</small></h2>%s</section><section class="panel"><h2>Steps per command</h2>%s</section>'
            '<section class="panel"><h2>Timing, ms</h2>%s</section><section class="panel"><h2>Neutral / release '
            'reasons</h2>%s</section><section class="panel"><h2>Files</h2>%s</section></div></div>'
            % (len(path), trajectory_svg(route, path, codes, extent, href), legend(), len(lat), histogram_svg(lat),
               _table(PER_COMMAND_HEAD, rows), _table(["", "p50", "p99"], timing_rows),
               _table(["reason", "times", "first at s"], reason_rows) if reason_rows else '<div class="dim">none</div>',
               " · ".join('<a href="%s">%s</a>' % (esc(f), esc(f)) for f in files)))
    sub = "%s · %s · route %s · model %s" % (summary.get("town", ""), summary.get("weather", ""),
                                              summary.get("route", ""), Path(str(summary.get("model", ""))).name)
    path_out = out / "index.html"
    path_out.write_text(page("drive --sim report", body, sub), encoding="utf-8")
    return path_out


# --------------------------------------------------------------------------- sitl bench

def write_bench_report(out: Path, doc: Dict[str, Any], traces: Sequence[Dict[str, Any]],
                       maps: Dict[str, Tuple[bytes, Dict[str, float]]]) -> Path:
    """``out/index.html`` (table + episode list) and ``out/episodes/NNN.html`` from bench.json's document,
    per-episode traces (``route``, ``path``, ``codes``, ``engaged``, ``speed``, ``steer``, ``period_s``) and a map
    JPEG per town (written as ``map_<town>.jpg``)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "episodes").mkdir(exist_ok=True)
    for town, (jpg, _) in maps.items():
        (out / ("map_%s.jpg" % town)).write_bytes(jpg)
    eps = doc.get("episodes", [])
    table_rows = []
    for r in doc.get("table", []):
        table_rows.append([esc(r["task"]), esc(r["town"]), esc(r["weather"]), str(r["episodes"]), str(r["success"]),
                           "%.0f%%" % (100 * r["success_rate"]), str(r["offroad"]), str(r.get("collision", 0)),
                           str(r["timeout"]), str(r["stopped"])])
    ep_rows = []
    for i, e in enumerate(eps):
        name = "episodes/%03d.html" % i
        has = i < len(traces) and traces[i] is not None
        ep_rows.append(['<a href="%s">%03d</a>' % (name, i) if has else "%03d" % i, esc(e["task"]), esc(e["town"]),
                        esc(e["weather"]), "%s → %s" % (esc(e["start"]), esc(e["goal"])),
                        '<span class="badge %s">%s</span>' % (OUTCOME_BADGE.get(e["outcome"], "off"), esc(e["outcome"])),
                        "%.0f / %.0f" % (e["progress_m"], e["route_length_m"]), "%.1f" % e["sim_s"]])
        if has:
            _write_episode(out / name, i, e, traces[i], maps.get(e["town"]), len(eps))
    total = len(eps)
    ok = sum(1 for e in eps if e.get("success"))
    cards = _cards([("episodes", str(total)), ("success", "%d (%.0f%%)" % (ok, 100.0 * ok / total if total else 0)),
                    ("real-time factor", "%.1fx" % doc.get("realtime_factor", 0.0)),
                    ("suite", esc(doc.get("suite", "")))])
    body = (cards + '<section class="panel"><h2>Success per task, town and weather</h2>%s</section>'
            '<section class="panel" style="margin-top:10px"><h2>Episodes <small class="dim">each links to its '
            'trajectory</small></h2>%s</section>'
            % (_table(["task", "town", "weather", "episodes", "success", "rate", "off-road", "collision", "timeout",
                       "stopped"], table_rows, 3),
               _table(["#", "task", "town", "weather", "start → goal", "outcome", "progress m", "sim s"], ep_rows, 6)))
    path = out / "index.html"
    path.write_text(page("sitl bench report", body, "model %s · %s" % (Path(str(doc.get("model", ""))).name,
                                                                      doc.get("created", ""))), encoding="utf-8")
    return path


def _write_episode(path: Path, i: int, e: Dict[str, Any], tr: Dict[str, Any],
                   town_map: Optional[Tuple[bytes, Dict[str, float]]], n: int) -> None:
    extent, href = (town_map[1], "../map_%s.jpg" % e["town"]) if town_map is not None else (None, "")
    rows = per_command_rows(tr["codes"], tr["engaged"], tr["speed"], tr["steer"], tr["period_s"])
    nav = " · ".join(x for x in (
        '<a href="%03d.html">← %03d</a>' % (i - 1, i - 1) if i > 0 else "",
        '<a href="../index.html">all episodes</a>',
        '<a href="%03d.html">%03d →</a>' % (i + 1, i + 1) if i + 1 < n else "") if x)
    cards = _cards([("outcome", '<span class="badge %s">%s</span>' % (OUTCOME_BADGE.get(e["outcome"], "off"),
                                                                     esc(e["outcome"]).upper())),
                    ("progress", "%.0f of %.0f m" % (e["progress_m"], e["route_length_m"])),
                    ("simulated", "%.1f s (limit %.0f)" % (e["sim_s"], e["time_limit_s"])),
                    ("engaged steps", "%d of %d" % (e["engaged_steps"], e["steps"]))])
    body = ('<div style="margin-bottom:8px">%s</div>%s<div class="row2"><section class="panel"><h2>Trajectory</h2>%s%s'
            '</section><div class="stack"><section class="panel"><h2>Steps per command</h2>%s</section>'
            '<section class="panel"><h2>Episode</h2>%s</section></div></div>'
            % (nav, cards, trajectory_svg(tr["route"], tr["path"], tr["codes"], extent, href), legend(),
               _table(PER_COMMAND_HEAD, rows),
               _table(["", ""], [[esc(k), esc(e.get(k, ""))] for k in ("task", "town", "weather", "start", "goal",
                                                                         "stop_reason")], 2)))
    path.write_text(page("episode %03d · %s" % (i, e["task"]), body, "%s %s · %s → %s" % (
        e["town"], e["weather"], e["start"], e["goal"])), encoding="utf-8")
