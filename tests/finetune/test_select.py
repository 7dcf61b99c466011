"""``finetune select`` (issue 30 item 1): which frames to label. It spreads a budget over commands and skips
near-duplicates (a scene held for several frames, a truck standing still); the selection file opens in
``finetune label`` (CLI and page) with only its frames, and ``finetune --data SEL`` reads only them. Runs
are written here frame by frame: each "scene" is one random image shown for several frames at 10 fps."""
import json
from pathlib import Path

import numpy as np
import pytest

from finetune import selector
from finetune.cli import main as cli_main
from finetune.data import load_groups, scan_groups
from finetune.selection import SelectionSession, read_selection
from inference.errors import UserError
from inference.metadata import ModelMetadata
from inference.recording import LabelRow, RunReader, RunWriter
from inference.types import CommandCode

CAMERA = {"width": 80, "height": 60, "crop_top": 0, "crop_bottom": 0}
STEER = {2: 0.0, 3: -0.5, 4: 0.5, 5: 0.0}


def scene_image(scene: int) -> np.ndarray:
    """A distinct picture per scene: coarse random blocks (a 9x8 thumbnail tells any two apart)."""
    rng = np.random.default_rng(1000 + scene)
    blocks = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    return np.kron(blocks, np.ones((10, 10, 1), np.uint8))


SCENE_OF = {}  # (run folder name, frame) -> scene id, filled by write_scenes


def write_scenes(root: Path, scenes, fps: float = 10.0, meta=None) -> Path:
    """scenes: (scene id, command or None, frames, speed m/s) per stretch; each stretch shows one image."""
    with RunWriter(root, CAMERA, "test", extra_meta=meta or {}) as w:
        t, frame = 0.0, 0
        for scene, cmd, n, speed in scenes:
            for _ in range(n):
                w.write(scene_image(scene), LabelRow(t_s=t, steer=STEER.get(cmd, 0.0), throttle=0.3, speed_mps=speed,
                                                     command=cmd, source="expert"))
                SCENE_OF[(root.name, frame)] = scene
                t, frame = t + 1.0 / fps, frame + 1
        return w.path


@pytest.fixture
def recordings(tmp_path):
    """Two runs: FOLLOW mostly, 3 LEFT and 2 RIGHT scenes, 1 STRAIGHT; each scene 5 frames (0.5 s) at 10 fps;
    run b stands still for 4 s (40 identical frames at 0 m/s) at a FOLLOW scene, then drives on."""
    a = write_scenes(tmp_path / "rec" / "a", [(k, 2, 5, 2.0) for k in range(10)] + [(10, 3, 5, 2.0), (11, 3, 5, 2.0),
                                                                                   (12, 4, 5, 2.0), (13, 2, 5, 2.0)])
    b = write_scenes(tmp_path / "rec" / "b", [(20, 2, 5, 2.0), (21, 2, 40, 0.0), (22, 3, 5, 2.0), (23, 4, 5, 2.0),
                                              (24, 5, 5, 2.0)] + [(30 + k, 2, 5, 2.0) for k in range(6)])
    return tmp_path / "rec", a, b


def _scene_of(run: Path, frame: int) -> int:
    return SCENE_OF[(run.name, frame)]


def test_select_spreads_over_commands_and_skips_duplicates(recordings, tmp_path, capsys):
    root, a, b = recordings
    out = tmp_path / "sel.json"
    assert cli_main(["select", str(root), "--frames", "12", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "wrote %s: 12 frames" % out in printed
    sel = read_selection(out)
    picks = [(run, f) for run, frames in sel.runs for f in frames]
    assert len(picks) == 12
    scenes = [_scene_of(run, f) for run, f in picks]
    # No scene twice: its 5 frames (and the 40 frames standing still) are one picture.
    assert len(set(scenes)) == 12, scenes
    cmds = {}
    for run, f in picks:
        row = next(r for r in RunReader(run).rows if r.frame == f)
        cmds[row.command] = cmds.get(row.command, 0) + 1
    # Every command is in, each turn command with all its distinct scenes (LEFT 3, RIGHT 2, STRAIGHT 1),
    # FOLLOW with the rest of the budget.
    assert cmds == {int(CommandCode.LEFT): 3, int(CommandCode.RIGHT): 2, int(CommandCode.STRAIGHT): 1,
                    int(CommandCode.FOLLOW): 6}, cmds
    doc = json.loads(out.read_text())
    assert doc["format"] == "branchpilot-selection" and doc["summary"]["selected"] == 12
    assert {r["run"] for r in doc["runs"]} == {"rec/a", "rec/b"}  # relative to the selection's folder
    skipped = doc["summary"]["near_duplicates_skipped"]
    assert skipped["time_or_travel_gap"] > 0 and skipped["image"] > 0


def test_a_budget_over_the_distinct_frames_takes_each_scene_once(recordings, tmp_path):
    root, a, b = recordings
    out = tmp_path / "sel.json"
    assert cli_main(["select", str(root), "--frames", "700", "--out", str(out)]) == 0
    sel = read_selection(out)
    scenes = [_scene_of(run, f) for run, frames in sel.runs for f in frames]
    assert sorted(scenes) == sorted(set(scenes))
    # 14 + 11 scenes; frames of one scene 0.3 s apart are identical pictures, so each scene gives one frame.
    assert len(scenes) == 25


def test_time_gap_alone_without_the_image_rule(recordings, tmp_path):
    """With the image rule off, frames of one run are still at least --min-gap-s apart, and the 40 frames
    standing still give one (travel gap), not 40 / 3."""
    root, a, b = recordings
    c = selector.scan([str(root)])
    p = selector.choose(c, 1000, max_image_diff=0.0)
    for r in range(len(c.runs)):
        t = np.sort(c.t_s[p.index][c.run[p.index] == r])
        assert np.all(np.diff(t) >= selector.MIN_GAP_S - 1e-9)
    standing = [i for i in p.index if c.runs[c.run[i]].name == "b" and 0.5 <= c.t_s[i] < 4.5]
    assert len(standing) == 1


def test_takeover_frames_get_up_to_half_of_the_selection(tmp_path):
    """An on-policy round: the frames where the expert took over and the 2 s before count as one class,
    picked in turn with the rest."""
    with RunWriter(tmp_path / "dagger" / "r", CAMERA, "test", extra_meta={"driver": {"policy": "m.onnx"}}) as w:
        for i in range(200):
            iv = 150 <= i < 170
            w.write(scene_image(i), LabelRow(t_s=i * 0.1, steer=0.0, throttle=0.3, speed_mps=2.0, command=2,
                                             source="expert", intervention=iv))
    c = selector.scan([str(tmp_path / "dagger")])
    assert int(c.codes["takeover"].sum()) == 20 + 20  # 20 takeover frames, 20 in the 2 s before
    p = selector.choose(c, 60)
    taken = c.codes["takeover"][p.index]
    n = int(taken.sum())
    # Every other pick while they last; then no takeover frame is left that is not within the gap of a pick.
    assert n >= 10 and list(taken[:2 * n]) == [0, 1] * n and not taken[2 * n:].any()
    t_take = c.t_s[p.index][taken == 1]
    assert np.all((t_take >= 13.0 - 1e-9) & (t_take < 17.0))
    for t in c.t_s[c.codes["takeover"] == 1]:
        assert np.min(np.abs(t_take - t)) < selector.MIN_GAP_S


def test_label_cli_and_page_open_a_selection_with_only_its_frames(recordings, tmp_path, capsys):
    root, a, b = recordings
    out = tmp_path / "sel.json"
    assert cli_main(["select", str(root), "--frames", "6", "--out", str(out)]) == 0
    sel = read_selection(out)
    before = {run: (run / "labels.csv").read_text() for run, _ in sel.runs}
    capsys.readouterr()
    assert cli_main(["label", str(out), "--list-unlabelled"]) == 0
    assert "unlabelled: 0 of 6 frames" in capsys.readouterr().out
    assert cli_main(["label", str(out), "--clear", "0:5"]) == 0
    picked = {(run.resolve(), f) for run, frames in sel.runs for f in frames}
    for run, _ in sel.runs:
        for row in RunReader(run).rows:
            # only the selected rows lost their command; every other row is as recorded
            assert (row.command is None) == ((run.resolve(), row.frame) in picked)
    # The page: frames 0..5, each shown from its run; a save writes the runs' labels.csv.
    session = SelectionSession(out)
    assert session.doc["frames"] == list(range(6)) and len(session.doc["where"]) == 6
    assert session.doc["commands"] == [None] * 6
    assert session.frame_jpeg(0)[:2] == b"\xff\xd8" and session.frame_jpeg(6) is None
    got = session.save({k: int(CommandCode.RIGHT) for k in range(6)})
    assert got == {"changed": 6, "path": str(out), "unlabelled": 0, "frames": 6}
    for run, frames in sel.runs:
        rows = {r.frame: r for r in RunReader(run).rows}
        assert all(rows[f].command == int(CommandCode.RIGHT) for f in frames)
    assert cli_main(["label", str(out), "--clear", "0:5"]) == 0 and cli_main(["label", str(out)]) == 0
    for run, text in before.items():
        assert (run / "labels.csv").read_text() != text  # (the selected frames are unlabelled now)


def test_training_reads_only_the_selected_frames(recordings, tmp_path):
    root, a, b = recordings
    out = tmp_path / "sel.json"
    assert cli_main(["select", str(root), "--frames", "10", "--out", str(out)]) == 0
    refs = scan_groups([out])
    assert [Path(r.name).name for r in refs] == ["a", "b"] and sum(r.rows for r in refs) == 10
    fs = load_groups(refs, ModelMetadata(architecture="cil", arch_config={}))
    total = sum(len(RunReader(run).rows) for run in (a, b))
    assert len(fs) == 10 and fs.summary.skipped["not_selected"] == total - 10


@pytest.mark.parametrize("text, says", [
    ("{not json", "not a JSON selection file"),
    ('{"format": "x"}', "not a selection file"),
    ('{"format": "branchpilot-selection", "version": 9, "runs": []}', "newer than this finetune reads"),
    ('{"format": "branchpilot-selection", "version": 1, "runs": [{"run": "a", "frames": [1.5]}]}',
     "not a frame number"),
    ('{"format": "branchpilot-selection", "version": 1, "runs": [{"run": "a", "frames": [true]}]}',
     "not a frame number"),
    ('{"format": "branchpilot-selection", "version": 1, "runs": [{"run": "a", "frames": [1, 1]}]}',
     "lists a frame twice"),
    ('{"format": "branchpilot-selection", "version": 1, "runs": [{"run": "a", "frames": [1]}, '
     '{"run": "a", "frames": [2]}]}', "listed twice"),
])
def test_a_bad_selection_file_is_one_line_naming_it(tmp_path, text, says):
    path = tmp_path / "sel.json"
    path.write_text(text)
    with pytest.raises(UserError) as err:
        read_selection(path)
    assert says in str(err.value) and str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_selection_whose_run_changed_is_refused_by_the_label_tools(recordings, tmp_path, capsys):
    root, a, b = recordings
    out = tmp_path / "sel.json"
    assert cli_main(["select", str(root), "--frames", "4", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    doc["runs"][0]["frames"].append(99999)
    out.write_text(json.dumps(doc))
    capsys.readouterr()
    assert cli_main(["label", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no frame 99999" in err[0] and "finetune select" in err[0]
    assert cli_main(["select", str(root), "--out", str(out)]) == 2  # never overwritten
    assert "exists" in capsys.readouterr().err


def test_the_labelling_page_serves_a_selection_and_saves_into_its_runs(recordings, tmp_path):
    """The real server (finetune label SEL --web): run.json lists the selection's frames, /frame/N.jpg is
    the Nth selected frame, and the page's save writes the commands into the runs."""
    import http.client
    import threading

    from finetune import labelweb

    root, a, b = recordings
    out = tmp_path / "sel.json"
    assert cli_main(["select", str(root), "--frames", "5", "--out", str(out)]) == 0
    session = SelectionSession(out)
    server, url = labelweb.serve(session, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    host = "127.0.0.1:%d" % server.server_address[1]
    try:
        c = http.client.HTTPConnection(host, timeout=10)
        c.request("GET", "/run.json", headers={"Host": host})
        doc = json.loads(c.getresponse().read())
        assert doc["frames"] == [0, 1, 2, 3, 4] and doc["run"].startswith("sel.json: 5 frames of")
        sel = read_selection(out)
        first_run, first_frames = sel.runs[0]
        c.request("GET", "/frame/0.jpg", headers={"Host": host})
        assert c.getresponse().read() == RunReader(first_run).frame_path(first_frames[0]).read_bytes()
        body = json.dumps({"frames": [0, 1, 2, 3, 4], "commands": [5, 5, 5, 5, None]}).encode()
        c.request("POST", "/save", body=body, headers={"Host": host, "Origin": "http://" + host,
                                                       "X-Branchpilot": "label", "Content-Type": "application/json"})
        reply = c.getresponse()
        assert reply.status == 200 and json.loads(reply.read())["changed"] == 5
        c.request("POST", "/save", body=json.dumps({"frames": [5], "commands": [2]}).encode(),
                  headers={"Host": host, "Origin": "http://" + host, "X-Branchpilot": "label"})
        reply = c.getresponse()
        assert reply.status == 400 and b"not a frame of this run" in reply.read()  # only the selection's frames
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)
    picked = [(run, f) for run, frames in sel.runs for f in frames]
    got = [next(r.command for r in RunReader(run).rows if r.frame == f) for run, f in picked]
    assert got == [5, 5, 5, 5, None]
