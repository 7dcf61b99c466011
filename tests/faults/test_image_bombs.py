"""Image bombs where training data enters (issue 27 items 8, 9): a tub image, an image-folder PNG, a video, a
recorded run's frame (preloaded and streamed) whose header claims more pixels than inference.imagefile allows
is never decoded (a spy on cv2.imdecode proves it), and the import or load ends in one line naming the file
and the size it claims (or, with --on-bad skip, skips it with that line as a warning)."""
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "finetune"))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "inference"))
from ft_synth import write_run, write_tub_v2  # noqa: E402 - the finetune tests' synthetic data
from image_bombs import jpeg_claiming, png_claiming  # noqa: E402 - the on-vehicle tests' bombs

from finetune.cli import main as cli_main  # noqa: E402
from finetune.data import load_frames  # noqa: E402
from inference.errors import UserError  # noqa: E402
from inference.metadata import ModelMetadata  # noqa: E402
from inference.recording import RunReader  # noqa: E402

META = ModelMetadata(architecture="cil", arch_config={})


@pytest.fixture
def no_bomb_decoded(monkeypatch):
    """cv2.imdecode / cv2.imread fail the test when handed a file or buffer whose header claims >= 9000 px."""
    bombs = []
    real_decode, real_read = cv2.imdecode, cv2.imread

    def decode(buf, *a, **kw):
        data = bytes(np.asarray(buf, np.uint8).reshape(-1)[:4096])
        if any(b[:200] in data for b in bombs):
            raise AssertionError("a bomb was handed to cv2.imdecode")
        return real_decode(buf, *a, **kw)

    def read(path, *a, **kw):
        with open(path, "rb") as f:
            head = f.read(200)
        if any(b[:200] == head for b in bombs):
            raise AssertionError("a bomb was handed to cv2.imread")
        return real_read(path, *a, **kw)

    monkeypatch.setattr(cv2, "imdecode", decode)
    monkeypatch.setattr(cv2, "imread", read)
    return bombs


def _one_error_line(capsys, *needles) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("width, height", [(65000, 65000), (20000, 20000), (9000, 100)],
                         ids=["65000_over_opencvs_own_limit", "20000_the_6mb_file", "9000_one_side"])
def test_a_tub_image_claiming_too_many_pixels_is_one_line_and_never_decoded(tmp_path, capsys, no_bomb_decoded,
                                                                           width, height):
    tub = write_tub_v2(tmp_path / "tub", [(0.1 * k, 0.3, "user") for k in range(5)])
    bomb = jpeg_claiming(width, height)
    no_bomb_decoded.append(bomb)
    (tub / "images" / "0_cam_image_array_.jpg").write_bytes(bomb)  # the first record: it sets the run's size
    out = tmp_path / "runs" / "run_000"
    assert cli_main(["import", str(tub), "--out", str(out)]) == 2
    _one_error_line(capsys, "catalog_0.catalog:1", "0_cam_image_array_.jpg", "%dx%d px" % (width, height))
    assert not out.exists() and list(out.parent.iterdir()) == []
    assert cli_main(["import", str(tub), "--out", str(out), "--on-bad", "skip"]) == 0
    assert len(RunReader(out).rows) == 4
    assert RunReader(out).meta["camera"]["width"] == 160


def test_an_image_folder_png_claiming_30000_px_is_one_line(tmp_path, capsys, no_bomb_decoded):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / ("%06d.png" % i)), np.full((48, 64, 3), 40 * i, np.uint8))
    bomb = png_claiming(30000, 30000)
    no_bomb_decoded.append(bomb)
    (folder / "000001.png").write_bytes(bomb)
    (folder / "labels.csv").write_text("frame,steer,throttle\n0,0,0.3\n1,0,0.3\n2,0,0.3\n")
    assert cli_main(["import", str(folder), "--out", str(tmp_path / "runs" / "r")]) == 2
    _one_error_line(capsys, "labels.csv:3", "000001.png", "30000x30000 px")


def test_a_video_whose_frames_exceed_the_caps_is_one_line(tmp_path, capsys, monkeypatch):
    from inference import imagefile

    video = tmp_path / "drive.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (80, 60))
    for _ in range(4):
        vw.write(np.zeros((60, 80, 3), np.uint8))
    vw.release()
    (tmp_path / "inputs.csv").write_text("t_s,steer,throttle\n0,0,0.3\n0.2,0,0.3\n")
    monkeypatch.setattr(imagefile, "MAX_SIDE_PX", 64)  # an 80x60 video stands in for a 20000x20000 one
    assert cli_main(["import", str(video), "--csv", str(tmp_path / "inputs.csv"),
                     "--out", str(tmp_path / "runs" / "r")]) == 2
    _one_error_line(capsys, "drive.avi", "80x60 px")


def test_a_recorded_frame_claiming_65000_px_is_reported_preloaded_and_stops_streaming(tmp_path, no_bomb_decoded):
    run = write_run(tmp_path / "run", [2] * 6)
    bomb = jpeg_claiming(65000, 65000)
    no_bomb_decoded.append(bomb)
    (run / "frames" / "000002.jpg").write_bytes(bomb)
    fs = load_frames([run], META, on_bad="skip")
    assert len(fs) == 5 and fs.summary.issues["corrupt_image"] == 1
    assert any("labels.csv:4" in e and "000002.jpg" in e and "65000x65000 px" in e for e in fs.summary.examples)
    with pytest.raises(UserError, match=r"labels.csv:4: corrupt image \(.*000002.jpg: JPEG header claims 65000x65000"):
        load_frames([run], META, on_bad="fatal")
    # Streamed, the frame is read when a batch needs it: a one-line StreamError naming it, not a neighbour.
    streamed = load_frames([run], META, stream="stream")
    streamed.images[1]
    with pytest.raises(UserError, match=r"000002.jpg: JPEG header claims 65000x65000 px"):
        streamed.images[2]
