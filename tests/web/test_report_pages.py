"""``sitl bench``'s report page (index.html in the bench folder, no server) in a real headless Chromium:
the table matches bench.json, and every episode links to its own trajectory page."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent
TINY = ROOT / "tests" / "data" / "tiny_cil.onnx"


def test_bench_report_page_links_every_episode(browser, tmp_path, artefacts):
    out = tmp_path / "bench"
    r = subprocess.run([sys.executable, "-m", "sitl", "bench", "--model", str(TINY), "--towns", "town1",
                        "--weathers", "clear_noon", "--tasks", "straight,one_turn", "--episodes-per-task", "1",
                        "--time-limit", "4", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((out / "bench.json").read_text())
    assert (out / "map_town1.jpg").stat().st_size > 0
    browser.get((out / "index.html").as_uri())
    rows = browser.js("return [...document.querySelectorAll('table')[0].querySelectorAll('tr')].slice(1)"
                      ".map((r) => [...r.children].map((c) => c.textContent))")
    assert [(row[0], row[3], row[4]) for row in rows] == [(t["task"], str(t["episodes"]), str(t["success"]))
                                                          for t in doc["table"]]
    links = browser.js("return [...document.querySelectorAll('table')[1].querySelectorAll('a')].map((a) => a.href)")
    assert len(links) == len(doc["episodes"]) == 2
    browser.screenshot(artefacts / "report_bench.png")
    for i, link in enumerate(links):
        browser.get(link)
        browser.wait("return document.querySelector('svg.traj') !== null")
        ep = doc["episodes"][i]
        got = browser.js("""return {title: document.title, outcome: document.querySelector('.card .badge').textContent,
                                    lines: document.querySelectorAll('svg.traj polyline').length,
                                    map: document.querySelector('svg.traj image').getBBox().width,
                                    steps: [...document.querySelectorAll('table')[0].querySelectorAll('tr')].slice(1)
                                           .reduce((n, r) => n + +r.children[1].textContent, 0)};""")
        assert got["title"].startswith("episode %03d" % i) and got["outcome"] == ep["outcome"].upper()
        assert got["lines"] >= 2 and got["map"] > 0  # route + path over the map (found relative to the page)
        assert got["steps"] == ep["steps"]
    browser.screenshot(artefacts / "report_episode.png")
