"""``finetune label RUN --web``: the labelling page in a real headless Chromium, driven by key presses and
mouse clicks; what is checked is the labels.csv it leaves (read back with the recorder's reader)."""
import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from inference.geodesy import LocalFrame
from inference.recording import RunReader

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "finetune"))
from ft_synth import write_run  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent.parent
LAT0, LON0 = 47.0, 8.0
N_FRAMES = 120


def _run_with_route(tmp_path: Path):
    """North 48 m, a right turn, east 47 m (0.8 m per frame); the route file the run followed."""
    lf = LocalFrame(LAT0, LON0)
    route = tmp_path / "route.csv"
    pts = [(0.0, 0.0), (0.0, 48.0), (48.0, 48.0)]
    route.write_text("lat,lon\n" + "".join("%.8f,%.8f\n" % lf.to_geodetic(e, n) for e, n in pts))
    path = [(0.0, 0.8 * i) for i in range(60)] + [(0.8 * i, 48.0) for i in range(1, N_FRAMES - 59)]
    run = write_run(tmp_path / "run", [None] * len(path), lat_lon=lambda i: lf.to_geodetic(*path[i]))
    rows = (run / "labels.csv").read_text().splitlines()
    out = [rows[0]]
    for i, line in enumerate(rows[1:]):  # speed and course as a GPS gives them
        c = line.split(",")
        c[5], c[9] = "4.0000", "%.2f" % (0.0 if i < 60 else 90.0)
        out.append(",".join(c))
    (run / "labels.csv").write_text("\n".join(out) + "\n")
    return run, route


@pytest.fixture
def label_server(tmp_path):
    run, route = _run_with_route(tmp_path)
    before = (run / "labels.csv").read_text()
    proc = subprocess.Popen([sys.executable, "-m", "finetune", "label", str(run), "--web", "127.0.0.1:0",
                             "--propose", str(route)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    got = {}
    ready = threading.Event()

    def read():
        for line in proc.stdout:
            m = re.search(r"at (http://\S+)", line)
            if m:
                got["url"] = m.group(1)
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        assert ready.wait(60), proc.stderr.read() if proc.poll() is not None else "no URL printed"
        yield got["url"], run, before
    finally:
        proc.terminate()
        proc.wait(10)


def _commands(run):
    return [r.command for r in RunReader(run).rows]


def _sel(browser):
    text = browser.text("#sel-text")
    m = re.match(r"frames (\d+)–(\d+)", text) or re.match(r"frame (\d+)()", text)
    lo = int(m.group(1))
    return lo, int(m.group(2) or lo)


def test_label_page_keys_and_clicks_write_labels_csv(browser, label_server, artefacts):
    url, run, before = label_server
    browser.get(url)
    browser.wait("return document.body.dataset.ready === '1'")
    assert browser.text("#n-unlabelled") == str(N_FRAMES)  # frames without a command are marked
    assert "NO COMMAND" in browser.text("#cur-label")
    # the proposal lane: the route says RIGHT around the corner, FOLLOW elsewhere
    proposed = browser.js("return run.proposed")
    assert proposed[0] == 2 and 4 in proposed[50:70]

    # 1. keys: frames 0..9 -> LEFT (Home, Shift+Right x9, l)
    browser.keys("Home")
    browser.keys(*["ArrowRight"] * 9, hold=["Shift"])
    assert _sel(browser) == (0, 9)
    browser.keys("l")
    # 2. keys: the last 11 frames -> STRAIGHT (End, Shift+Up = 10 back, s)
    browser.keys("End")
    browser.keys("ArrowUp", hold=["Shift"])
    assert _sel(browser) == (N_FRAMES - 11, N_FRAMES - 1)
    browser.keys("s")
    # 3. mouse: drag across the middle of the timeline, then the RIGHT button
    browser.drag("#timeline", -60, 40, 0)
    lo, hi = _sel(browser)
    assert 10 < lo < hi < N_FRAMES - 11
    browser.click("#btn-RIGHT")
    # 4. a mistake, undone: FOLLOW over everything, then z
    browser.keys("a")
    browser.keys("f")
    assert browser.text("#n-unlabelled") == "0"
    browser.keys("z")
    # 5. the proposal taken on frames 20..29 (click the slider's value, extend with Shift+Right)
    browser.js("const s = document.getElementById('slider'); s.value = 20; s.dispatchEvent(new Event('input'));")
    browser.keys(*["ArrowRight"] * 9, hold=["Shift"])
    assert _sel(browser) == (20, 29)
    browser.keys("p")
    unl_shown = int(browser.text("#n-unlabelled"))
    browser.screenshot(artefacts / "label.png")
    assert (run / "labels.csv").read_text() == before  # nothing written before Save
    browser.click("#save")
    browser.wait("return document.getElementById('status').textContent.startsWith('saved')")

    cmds = _commands(run)
    expect = [None] * N_FRAMES
    expect[0:10] = [3] * 10
    expect[N_FRAMES - 11:] = [5] * 11
    for i in range(lo, hi + 1):
        expect[i] = 4
    for i in range(20, 30):
        expect[i] = proposed[i]
    assert cmds == expect
    assert sum(c is None for c in cmds) == unl_shown
    # only command cells changed, the file was replaced whole (no temporary left)
    after = (run / "labels.csv").read_text().splitlines()
    for a, b in zip(after, before.splitlines()):
        ca, cb = a.split(","), b.split(",")
        assert ca[:6] == cb[:6] and ca[7:] == cb[7:]
    assert not (run / "labels.csv.tmp").exists()
    # the CLI reads what the page wrote
    r = subprocess.run([sys.executable, "-m", "finetune", "label", str(run), "--list-unlabelled"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "unlabelled: %d of %d" % (unl_shown, N_FRAMES) in r.stdout


def test_label_server_refuses_a_save_without_its_header(label_server):
    import json
    import urllib.error
    import urllib.request

    url, run, before = label_server
    body = json.dumps({"frames": [0], "commands": [3]}).encode()
    req = urllib.request.Request(url + "save", data=body, method="POST", headers={"Content-Type": "application/json"})
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=5)
    assert err.value.code == 403 and (run / "labels.csv").read_text() == before


def test_web_with_cli_edits_is_one_line(tmp_path):
    run = write_run(tmp_path / "r", [None] * 3)
    r = subprocess.run([sys.executable, "-m", "finetune", "label", str(run), "--web", "0", "--set", "LEFT", "0:1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--web labels in the page" in r.stderr
    r = subprocess.run([sys.executable, "-m", "finetune", "label", str(run), "--web", "nope"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--web 'nope'" in r.stderr and "Traceback" not in r.stderr
