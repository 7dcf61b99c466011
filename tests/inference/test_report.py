"""inference/report.py without a browser: the drive report page is one self-contained file whose numbers are
the step log's (tests/web opens the pages in Chromium)."""
import json
import re

from inference.geodesy import LocalFrame
from inference.report import write_drive_report

LAT0, LON0 = -35.36, 149.16


def _steps():
    lf = LocalFrame(LAT0, LON0)
    steps = []
    for i in range(60):
        lat, lon = lf.to_geodetic(0.0, 0.5 * i)
        code = 2 if i < 30 else 3 if i < 45 else None
        steps.append({"t_s": 0.05 * i, "lat_deg": lat, "lon_deg": lon, "command": code, "speed_mps": 2.0,
                      "sent": {"steer": -0.3 if code == 3 else 0.0, "throttle": 0.2, "engaged": i >= 5},
                      "ms": {"latency": 3.0 + (i % 7), "inference": 1.0, "step": 1.5},
                      "reason": "stale frame (0.2 s)" if i < 5 else ""})
    return steps, [lf.to_geodetic(0.0, 0.0), lf.to_geodetic(0.0, 40.0)]


def test_drive_report_page_is_self_contained_and_counts_the_steps(tmp_path):
    steps, route = _steps()
    summary = {"goal_reached": False, "reason": "duration", "distance_driven_m": 29.5, "duration_s": 3.0,
               "steps": 60, "engaged_steps": 55, "latency_ms": {"p50": 6.0, "p99": 9.0}, "town": "t", "model": "m.onnx"}
    page = write_drive_report(tmp_path, steps, route, summary).read_text()
    assert "<script" not in page and "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")
    rows = dict(re.findall(r'<span class="cmd-(?:FOLLOW|LEFT|NONE)">(\w+)</span></td><td class="num">(\d+)</td>', page))
    assert rows == {"FOLLOW": "30", "LEFT": "15", "none": "15"}
    assert page.count("<polyline") >= 3  # route + a FOLLOW and a LEFT stretch
    assert "stale frame</td><td class=\"num\">1</td>" in page  # one episode of that reason
    assert ">29.5 m<" in page and ">55 of 60<" in page
    json.dumps(summary)  # unchanged input
