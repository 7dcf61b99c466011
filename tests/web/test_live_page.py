"""The live view in a real headless Chromium, against a running ``sitl`` + ``drive`` (``drive --sim``
starts the simulator as its own process and the live view on a free port, printing its URL); then the
same run's report page (index.html, opened from the file system)."""
import json
import re
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import pytest
from waiting import wait_until

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def live_drive(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("live") / "run"
    proc = subprocess.Popen([sys.executable, "-m", "branchpilot.drive", "--sim", "--web", "127.0.0.1:0",
                             "--duration", "30", "--out", str(out)], cwd=root, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    lines = []
    found = threading.Event()

    def read():
        for line in proc.stderr:
            lines.append(line)
            if "live view at" in line:
                found.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        assert found.wait(120), "".join(lines[-20:])
        url = re.search(r"live view at (http://\S+)", "".join(lines)).group(1)
        yield url, proc, lines, out
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def root():
    from pathlib import Path

    return Path(__file__).resolve().parent.parent.parent


def _shown(browser):
    return browser.js("""
        const t = (id) => document.getElementById(id).textContent;
        const img = document.getElementById('frame');
        const note = document.getElementById('branches-note');
        return {t: t('t-s'), frame: t('frame-id'), steps: t('steps'), speed: t('speed-measured'),
                note: note ? note.textContent : null,
                cmd: t('cmd-name'), dist: t('cmd-dist'), steer: t('steer-sent'), engaged: t('engaged'),
                trail: +(document.getElementById('trail').dataset.n || 0),
                img_w: img.naturalWidth, img_src: img.src,
                branches: [...document.querySelectorAll('.branch')].map((b) => b.querySelector('.name span').textContent),
                active: [...document.querySelectorAll('.branch.active')].map((b) => b.id),
                truck: document.getElementById('truck').getAttribute('transform'),
                lat: t('lat-pct'), rate: t('rate-pct'), crop: t('crop-note')};""")


def test_live_page_follows_the_drive(browser, live_drive, artefacts):
    url, proc, lines, _ = live_drive
    browser.get(url)
    browser.wait("return /^\\d+$/.test(document.getElementById('frame-id').textContent) && "
                 "document.getElementById('frame').naturalWidth > 0", 60)
    # A step in which the policy did not run (no valid route command yet, the mission being re-read, a held
    # frame) shows "the policy did not run this step (why)" instead of the branches: take the first snapshot
    # in which it ran, read in one script so the page cannot redraw between the check and the read. The
    # bundled model has a branches output, so no step may claim it has none.
    deadline = time.monotonic() + 60
    first = _shown(browser)
    notes = [first["note"]]
    while not first["branches"] and time.monotonic() < deadline:
        time.sleep(0.1)
        first = _shown(browser)
        notes.append(first["note"])
    assert all(n is None or n.startswith("the policy did not run this step (") for n in notes), set(notes)
    # the page shows what the server says, and the server what the loop did
    state = json.loads(urllib.request.urlopen(url + "state.json", timeout=5).read())
    assert first["cmd"] == state["command"]["name"]
    assert first["branches"] == ["FOLLOW", "LEFT", "RIGHT", "STRAIGHT"]
    assert first["active"] == ["branch-" + state["command"]["name"]] or not state["engagement"]["engaged"]
    assert first["crop"].startswith("policy input: rows 46")  # the sim vehicle's crop_top
    browser.wait("return document.getElementById('engaged').textContent === 'ENGAGED'", 60)
    t_engaged = float(_shown(browser)["t"])

    def four_seconds_on():  # of driving, by the drive's own clock as the page shows it
        shown = _shown(browser)
        return shown if float(shown["t"]) >= t_engaged + 4.0 else None

    later = wait_until(four_seconds_on, 60.0, "the page 4 s of driving after ENGAGED", detail=lambda: _shown(browser)["t"])
    browser.screenshot(artefacts / "live.png")
    assert float(later["t"]) > float(first["t"]) + 2.0
    assert int(later["frame"]) > int(first["frame"])
    assert int(later["steps"]) > int(first["steps"])
    assert later["img_src"] != first["img_src"]  # new frames keep coming
    assert later["speed"] != first["speed"] and later["speed"].endswith("m/s")
    assert later["trail"] > first["trail"] and later["truck"] != first["truck"]
    assert later["dist"] != first["dist"] and later["dist"].endswith(" m")
    assert re.match(r"p50 \d+\.\d · p99 \d+\.\d", later["lat"]) and re.match(r"p50 \d+\.\d", later["rate"])
    # read-only: the server refuses anything but GET/HEAD
    req = urllib.request.Request(url + "state.json", data=b"{}", method="POST")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=5)
    assert err.value.code == 405
    assert proc.poll() is None, "".join(lines[-20:])


def test_drive_report_page(browser, live_drive, artefacts):
    _, proc, lines, out = live_drive
    proc.wait(150)  # the drive ends by its --duration and writes the report
    summary = json.loads((out / "summary.json").read_text())
    browser.get((out / "index.html").as_uri())
    browser.wait("return document.querySelector('svg.traj polyline') !== null")
    got = browser.js("""
        const cards = {};
        document.querySelectorAll('.card').forEach((c) => { cards[c.querySelector('span').textContent] = c.querySelector('b').textContent; });
        const tables = [...document.querySelectorAll('section')].reduce((acc, s) => {
            const h = s.querySelector('h2'); if (h) acc[h.childNodes[0].textContent.trim()] = [...s.querySelectorAll('tr')].map((r) => [...r.children].map((c) => c.textContent)); return acc; }, {});
        const img = document.querySelector('svg.traj image');
        return {cards, tables, bars: document.querySelectorAll('svg.hist rect').length,
                map: img ? img.getAttribute('href').slice(0, 22) : '', lines: document.querySelectorAll('svg.traj polyline').length,
                map_w: img ? img.getBBox().width : 0};""")
    browser.screenshot(artefacts / "report_drive.png")
    assert got["cards"]["distance"] == "%.1f m" % summary["distance_driven_m"]
    assert got["cards"]["engaged steps"] == "%d of %d" % (summary["engaged_steps"], summary["steps"])
    assert got["map"] == "data:image/jpeg;base64" and got["map_w"] > 0  # self-contained: the map is inline
    assert got["bars"] == 40 and got["lines"] >= 2  # the histogram and route + drive
    per_cmd = {row[0]: int(row[1]) for row in got["tables"]["Steps per command"][1:]}
    assert per_cmd == {k: v for k, v in _steps_per_command(out).items()}


def _steps_per_command(out):
    names = {2: "FOLLOW", 3: "LEFT", 4: "RIGHT", 5: "STRAIGHT"}
    counts = {}
    for line in (out / "drive.jsonl").read_text().splitlines():
        s = json.loads(line)
        name = names.get(s.get("command"), "none")
        counts[name] = counts.get(name, 0) + 1
    return counts
