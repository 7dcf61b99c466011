"""``finetune import``: a Donkeycar tub written in the tub v2 layout, an image folder + CSV, a video + CSV and a
video + tlog become recorded runs; bad input is one line naming file and row; the imports fine-tune end to end.
Real producers' files: test_flight_logs.py (ArduRover's tlog and .BIN), test_donkeycar_tubs.py (Donkeycar's
own tubs)."""
import math
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from ft_synth import synth_image, write_tub_v2

from finetune.cli import main as cli_main
from inference.recording import RunReader

H, W = 120, 160


def _tub_records(n=25):
    out = []
    for i in range(n):
        angle = round(math.sin(i / 4.0) * 0.8, 4)
        out.append((angle, 0.3 if i != 7 else -0.4, "local" if i in (20, 21) else "user"))
    return out


def _one_line(capsys, *needles):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]


def test_donkeycar_tub_v2_imports_with_deleted_indexes_and_modes(tmp_path):
    tub = write_tub_v2(tmp_path / "tub", _tub_records(), deleted=[3, 4])
    out = tmp_path / "runs" / "run_000"
    assert cli_main(["import", str(tub), "--out", str(out), "--crop-top", "10"]) == 0
    rd = RunReader(out)
    rows = rd.rows
    assert len(rows) == 23  # 25 records, 2 deleted
    kept = [i for i in range(25) if i not in (3, 4)]
    recs = _tub_records()
    for row, i in zip(rows, kept):
        angle, throttle, mode = recs[i]
        assert row.steer == pytest.approx(angle, abs=1e-5)
        assert row.t_s == pytest.approx(0.05 * i)
        assert row.source == ("policy" if mode == "local" else "human")
        assert row.command is None  # labelled afterwards with finetune label
        if throttle < 0:
            assert row.throttle == 0 and row.brake == pytest.approx(0.4)
        else:
            assert row.throttle == pytest.approx(throttle) and row.brake == 0
    assert rd.meta["camera"] == {"width": W, "height": H, "crop_top": 10, "crop_bottom": 0}
    assert rd.meta["import_format"] == "donkeycar_tub_v2"
    img = rd.image(rows[5].frame)
    src = cv2.imread(str(tub / "images" / ("%d_cam_image_array_.jpg" % kept[5])))
    assert np.array_equal(img, src)  # the JPEG is kept byte for byte


def test_corrupted_catalog_line_is_one_line_and_writes_nothing(tmp_path, capsys):
    tub = write_tub_v2(tmp_path / "tub", _tub_records())
    cat = tub / "catalog_1.catalog"
    lines = cat.read_text().splitlines(True)
    lines[3] = lines[3][:25] + "\n"  # record 13 cut in the middle
    cat.write_text("".join(lines))
    out = tmp_path / "runs" / "run_000"
    assert cli_main(["import", str(tub), "--out", str(out)]) == 2
    _one_line(capsys, "catalog_1.catalog:4", "not valid JSON")
    assert not out.exists() and list((tmp_path / "runs").iterdir()) == []  # no half-written run, no temp
    assert cli_main(["import", str(tub), "--out", str(out), "--on-bad", "skip"]) == 0
    assert len(RunReader(out).rows) == 24


def _image_folder(root: Path, n=20, header="frame,steer,throttle,brake,speed,command", rows=None) -> Path:
    root.mkdir(parents=True)
    rng = np.random.default_rng(3)
    lines = [header]
    for i in range(n):
        steer = -0.5 if i < n // 2 else 0.5
        cv2.imwrite(str(root / ("%06d.png" % i)), synth_image(steer, rng, H, W))
        lines.append("%06d.png,%g,0.4,0,1.5,%s" % (i, steer, "LEFT" if i < n // 2 else "4"))
    if rows:
        lines.extend(rows)
    (root / "labels.csv").write_text("\n".join(lines) + "\n")
    return root


def test_image_folder_with_csv(tmp_path, capsys):
    src = _image_folder(tmp_path / "imgs")
    out = tmp_path / "run_a"
    assert cli_main(["import", str(src), "--out", str(out)]) == 0
    rows = RunReader(out).rows
    assert len(rows) == 20 and [r.command for r in rows] == [3] * 10 + [4] * 10
    assert rows[0].speed_mps == pytest.approx(1.5) and rows[0].steer == pytest.approx(-0.5)
    # Column names are checked, and a bad row names file and line.
    bad = _image_folder(tmp_path / "bad_col", header="frame,steer,throttle,brake,speed,cmd")
    assert cli_main(["import", str(bad), "--out", str(tmp_path / "o1")]) == 2
    _one_line(capsys, "labels.csv:1", "unknown column 'cmd'")
    bad = _image_folder(tmp_path / "bad_row", rows=["000003.png,1.7,0.4,0,1.5,2"])
    assert cli_main(["import", str(bad), "--out", str(tmp_path / "o2")]) == 2
    _one_line(capsys, "labels.csv:22", "steer 1.7 outside [-1, 1]")
    bad = _image_folder(tmp_path / "bad_img", rows=["missing.png,0.1,0.4,0,1.5,2"])
    assert cli_main(["import", str(bad), "--out", str(tmp_path / "o3")]) == 2
    _one_line(capsys, "labels.csv:22", "missing.png")
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()
    assert cli_main(["import", str(src), "--out", str(out)]) == 2
    _one_line(capsys, "exists and is not empty")


def _video(path: Path, n=30, fps=10.0) -> Path:
    rng = np.random.default_rng(5)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    assert w.isOpened()
    for i in range(n):
        w.write(synth_image(-0.6 if i < n // 2 else 0.6, rng, H, W))
    w.release()
    return path


def test_video_with_csv_aligned_by_time(tmp_path):
    video = _video(tmp_path / "drive.mp4")
    # Inputs at 20 Hz for 2.0 s: steer ramps -1 .. +1; the video's 3 s outlast them.
    lines = ["t_s,steer,throttle,speed"] + ["%.3f,%.4f,0.5,2.0" % (k * 0.05, -1 + k * 0.05) for k in range(41)]
    (tmp_path / "inputs.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "run_v"
    assert cli_main(["import", str(video), "--csv", str(tmp_path / "inputs.csv"), "--out", str(out),
                     "--max-gap-s", "0.2"]) == 0
    rows = RunReader(out).rows
    # Frames at 0.0 .. 2.2 s have inputs within 0.2 s; 2.3 s and later are dropped.
    assert [round(r.t_s, 3) for r in rows] == [round(k / 10.0, 3) for k in range(23)]
    for r in rows:
        assert r.steer == pytest.approx(max(-1, min(1, -1 + r.t_s)), abs=1e-3)
    assert all(r.speed_mps == pytest.approx(2.0) for r in rows)
    # A time offset shifts the lookup: frame t reads the inputs at t + 0.5 s.
    out2 = tmp_path / "run_v2"
    assert cli_main(["import", str(video), "--csv", str(tmp_path / "inputs.csv"), "--out", str(out2),
                     "--time-offset-s", "0.5"]) == 0
    assert RunReader(out2).rows[0].steer == pytest.approx(-0.5, abs=1e-3)


def _tlog(path: Path, t0: float, n=40, rate_hz=20.0, gps_raw=True) -> Path:
    from firmware_bridge.mavlink_helpers import new_codec

    class Sink:
        def __init__(self):
            self.buf = b""

        def write(self, b):
            self.buf += b

    sink = Sink()
    mav = new_codec(sink, 1, 1)
    out = b""
    for k in range(n):
        t = t0 + k / rate_hz
        steer_pwm = 1100 + int(800 * k / (n - 1))  # full left -> full right (maxx: 1100/1500/1900)
        thr_pwm = 1700 if k < n // 2 else 1300  # +0.5 throttle, then 0.5 brake
        sink.buf = b""
        mav.rc_channels_send(int(k * 50), 8, steer_pwm, 1500, thr_pwm, 1500, 1500, 1500, 1000, 1000,
                             *([65535] * 10), 255)
        out += struct.pack(">Q", int(t * 1e6)) + sink.buf
        if gps_raw:  # the fix type that makes the next position count (3 = 3D)
            sink.buf = b""
            mav.gps_raw_int_send(int(t * 1e6), 3, 470000000 + k * 10, 80000000, 0, 100, 100, 150, 0, 10)
            out += struct.pack(">Q", int((t + 0.005) * 1e6)) + sink.buf
        sink.buf = b""
        mav.global_position_int_send(int(k * 50), 470000000 + k * 10, 80000000, 0, 0, 150, 0, 0, 9000)
        out += struct.pack(">Q", int((t + 0.01) * 1e6)) + sink.buf
        if k == 5:  # a forged, impossible pulse: dropped
            sink.buf = b""
            mav.rc_channels_send(0, 8, 60000, 1500, 60000, 1500, 1500, 1500, 1000, 1000, *([65535] * 10), 255)
            out += struct.pack(">Q", int((t + 0.02) * 1e6)) + sink.buf
    path.write_bytes(out)
    return path


def test_video_with_tlog_uses_the_vehicle_pwm_calibration(tmp_path):
    video = _video(tmp_path / "drive.mp4", n=20)
    t0 = 1765000000.0
    tlog = _tlog(tmp_path / "radio.tlog", t0)
    out = tmp_path / "run_t"
    assert cli_main(["import", str(video), "--tlog", str(tlog), "--vehicle", "maxx", "--video-start", str(t0),
                     "--out", str(out)]) == 0
    rows = RunReader(out).rows
    assert len(rows) == 20  # video 2.0 s, tlog 1.95 s: every frame within the gap
    k = 19.0 / 39.0
    for r in rows:
        sample = r.t_s * 20.0  # fractional RC sample index
        pwm = 1100 + 800 * min(sample, 39) / 39.0
        assert r.steer == pytest.approx((pwm - 1500) / 400.0, abs=0.02)
        if sample < 19:
            assert r.throttle == pytest.approx(0.5, abs=1e-3) and r.brake == 0
        elif sample >= 20:
            assert r.throttle == 0 and r.brake == pytest.approx(0.5, abs=1e-3)
        assert r.lat_deg == pytest.approx(47.0, abs=1e-4) and r.speed_mps == pytest.approx(1.5, abs=1e-6)
        assert r.course_deg == pytest.approx(0.0, abs=1e-6)  # moving north
    assert k > 0


def test_tlog_without_gps_raw_int_gives_no_positions(tmp_path, caplog):
    """Without GPS_RAW_INT the fix type is unknown, and a position from before the fix (ArduPilot sends 0, 0
    there) cannot be told from a real one: the positions are left out, with a warning saying why."""
    video = _video(tmp_path / "drive.mp4", n=20)
    t0 = 1765000000.0
    tlog = _tlog(tmp_path / "radio.tlog", t0, gps_raw=False)
    out = tmp_path / "run_t"
    assert cli_main(["import", str(video), "--tlog", str(tlog), "--video-start", str(t0), "--out", str(out)]) == 0
    rows = RunReader(out).rows
    assert len(rows) == 20 and all(math.isnan(r.lat_deg) and math.isnan(r.course_deg) for r in rows)
    assert all(r.speed_mps == 0.0 for r in rows)
    assert any("no GPS_RAW_INT" in r.getMessage() for r in caplog.records)


def test_imports_label_and_finetune_end_to_end(tmp_path):
    pytest.importorskip("torch")
    from finetune.train import TrainConfig, train

    runs = tmp_path / "runs"
    tub = write_tub_v2(tmp_path / "tub", _tub_records(30))
    assert cli_main(["import", str(tub), "--out", str(runs / "run_000")]) == 0
    assert cli_main(["import", str(_image_folder(tmp_path / "imgs")), "--out", str(runs / "run_001")]) == 0
    video = _video(tmp_path / "drive.mp4", n=24)
    (tmp_path / "in.csv").write_text("t_s,steer,throttle\n" + "".join(
        "%.2f,%.3f,0.4\n" % (k * 0.1, -0.6 if k < 12 else 0.6) for k in range(24)))
    assert cli_main(["import", str(video), "--csv", str(tmp_path / "in.csv"), "--out", str(runs / "run_002")]) == 0
    # The tub and the video carry no commands: label them, as a user would.
    assert cli_main(["label", str(runs / "run_000"), "--set", "FOLLOW", "0:", "--set", "LEFT", "10:14"]) == 0
    assert cli_main(["label", str(runs / "run_002"), "--set", "FOLLOW", "0:"]) == 0
    tiny = (("width", 0.125), ("image_fc", (32, 32)), ("speed_fc", (8, 8)), ("join_fc", 32),
            ("branch_fc", (16, 16)), ("speed_head_fc", (16, 16)))
    report = train(TrainConfig(data=(str(runs / "run_000"), str(runs / "run_001")), val_data=(str(runs / "run_002"),),
                               out=str(tmp_path / "ft"), arch="cil", arch_overrides=tiny, epochs=1, batch_size=16,
                               progress=False, threads=1))
    assert report["train_summary"]["frames"] == 28 + 20  # the tub's two pilot-driven rows are skipped
    assert report["train_summary"]["skipped"]["policy_rows"] == 2
    assert report["val_summary"]["frames"] == 24 and (tmp_path / "ft" / "model.onnx").is_file()
