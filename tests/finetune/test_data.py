import numpy as np
import pytest
from ft_synth import write_carla, write_run

from finetune.data import CARLA_MIN_SPEED_KMH, load_frames, pick_by_command, scan_groups
from inference.errors import UserError
from inference.metadata import ModelMetadata
from inference.preprocess import preprocess
from inference.recording import RunReader

META = ModelMetadata(architecture="cil", arch_config={})


def test_runs_preload_through_preprocess(two_runs):
    root, a, b = two_runs
    fs = load_frames([root], META)
    assert len(fs) == 40 and fs.images.shape == (40, 88, 200, 3) and fs.images.dtype == np.uint8
    assert fs.summary.groups == 2 and fs.summary.per_command == {"FOLLOW": 22, "LEFT": 6, "RIGHT": 6, "STRAIGHT": 6}
    # Stored uint8 frame, rescaled, equals what the truck's preprocess makes of the same JPEG with the run's crop.
    r = RunReader(a)
    want = preprocess(r.image(0), META, 20, 10)
    got = fs.images[0].transpose(2, 0, 1).astype(np.float32) * META.value_scale
    assert np.allclose(got, want, atol=1e-6)
    assert fs.controls[0, 0] == pytest.approx(r.rows[0].steer, abs=1e-5)


def test_bad_data_reported_with_file_and_row_and_skipped(tmp_path, caplog):
    run = write_run(tmp_path / "r", [2, 2, 2, 2, 2, 2, None])
    csv = run / "labels.csv"
    lines = csv.read_text().splitlines()
    lines[2] = lines[2].replace(",2,", ",9,", 1)  # frame 1: unknown command (line 3)
    lines[3] = "2,0.10,notanumber,0.4,0,1,2,,,,expert,0,0"  # frame 2: bad row (line 4)
    (run / "frames" / "000000.jpg").unlink()  # frame 0: missing image (line 2)
    (run / "frames" / "000003.jpg").write_bytes(b"not a jpeg")  # frame 3: corrupt (line 5)
    csv.write_text("\n".join(lines) + "\n")
    fs = load_frames([run], META, on_bad="skip")
    s = fs.summary
    assert len(fs) == 2  # frames 4 and 5
    assert s.issues["unknown_command"] == 1 and s.issues["bad_row"] == 1
    assert s.issues["missing_image"] == 1 and s.issues["corrupt_image"] == 1
    assert s.skipped["unlabelled"] == 1
    assert any("labels.csv:3: unknown command" in e for e in s.examples)
    assert any("labels.csv:4: bad row (could not convert" in e for e in s.examples)
    with pytest.raises(UserError, match=r"labels.csv:2: missing image"):
        load_frames([run], META, on_bad="fatal")


def test_policy_rows_skipped_unless_asked(tmp_path):
    run = write_run(tmp_path / "r", [2] * 4)
    csv = run / "labels.csv"
    csv.write_text(csv.read_text().replace(",expert,", ",policy,"))
    with pytest.raises(UserError, match="no usable frames"):
        load_frames([run], META)
    assert len(load_frames([run], META, include_policy=True)) == 4


def test_max_frames_and_memory_limit(two_runs):
    root, _, _ = two_runs
    fs = load_frames([root], META, max_frames=15)
    assert len(fs) == 15 and fs.summary.skipped["max_frames"] == 25
    with pytest.raises(UserError, match="max-memory-mb"):
        load_frames([root], META, max_memory_mb=0.5)


def test_max_frames_by_command_spends_the_budget_on_the_rare_commands(tmp_path):
    # Run a: 30 FOLLOW frames, then a 4-frame LEFT turn; run b: 20 FOLLOW, then 6 RIGHT. The first 12 frames
    # are all FOLLOW; a command-balanced pick of 12 gives each of the three commands a share of 4.
    a = write_run(tmp_path / "d" / "a", [2] * 30 + [3] * 4)
    b = write_run(tmp_path / "d" / "b", [2] * 20 + [4] * 6)
    first = load_frames([tmp_path / "d"], META, max_frames=12)
    assert first.summary.per_command == {"FOLLOW": 12, "LEFT": 0, "RIGHT": 0, "STRAIGHT": 0}
    fs = load_frames([tmp_path / "d"], META, max_frames=12, max_frames_by="command")
    assert fs.summary.per_command == {"FOLLOW": 4, "LEFT": 4, "RIGHT": 4, "STRAIGHT": 0}
    assert fs.summary.skipped["max_frames"] == 60 - 12
    # Evenly spaced within each command, over both runs: FOLLOW rows 6, 18 of a and 1, 13 of b (its FOLLOW
    # rows are 30..49 of the 50); RIGHT rows 0, 2, 3, 5 of its 6. labels.csv line = row + 2 (header = 1).
    keep = pick_by_command(scan_groups([tmp_path / "d"]), 12)
    assert keep[str(a)] == frozenset(2 + r for r in (6, 18, 30, 31, 32, 33))
    assert keep[str(b)] == frozenset(2 + r for r in (1, 13, 20, 22, 23, 25))
    # A command with fewer frames than its share gives all of them, and the rest goes to the others.
    fill = load_frames([tmp_path / "d"], META, max_frames=20, max_frames_by="command")
    assert fill.summary.per_command == {"FOLLOW": 10, "LEFT": 4, "RIGHT": 6, "STRAIGHT": 0}
    assert len(load_frames([tmp_path / "d"], META, max_frames=100, max_frames_by="command")) == 60
    with pytest.raises(UserError, match="max-frames-by 'random'"):
        load_frames([tmp_path / "d"], META, max_frames=6, max_frames_by="random")


def test_max_frames_by_command_refuses_carla_files(tmp_path):
    d = tmp_path / "carla"
    d.mkdir()
    write_carla(d / "data_06000.h5")
    with pytest.raises(UserError, match="recorded runs only"):
        load_frames([d], META, max_frames=50, max_frames_by="command")


def test_carla_layout_speed_filter_units_and_episodes(tmp_path):
    d = tmp_path / "carla"
    d.mkdir()
    speeds = np.full(200, 36.0, np.float32)
    speeds[:5] = CARLA_MIN_SPEED_KMH - 1.0  # reversing: dropped
    speeds[5] = -0.5  # slightly negative: kept (thesis 6.6.1)
    cmds = np.full(200, 2.0, np.float32)
    cmds[10] = 7.0
    write_carla(d / "data_00000.h5", seed=0, speeds_kmh=speeds, commands=cmds)
    write_carla(d / "data_00001.h5", seed=1, t0_ms=20000.0, x0=100.0)  # continues the episode
    write_carla(d / "data_00002.h5", seed=2, t0_ms=0.0)  # clock restarted: new episode
    fs = load_frames([d], META)
    assert fs.summary.skipped["reverse_speed"] == 5 and fs.summary.issues["unknown_command"] == 1
    assert len(fs) == 600 - 6 and fs.summary.groups == 2
    assert fs.speed_mps[0] == pytest.approx(-0.5 / 3.6) and fs.speed_mps[1] == pytest.approx(10.0)
    assert np.count_nonzero(fs.group == 0) == 394
    import h5py
    with h5py.File(str(d / "data_00000.h5"), "r") as f:
        rgb = f["rgb"][6]
    # The file is RGB 88x200; the model is RGB, so the stored frame is the file's image unchanged.
    assert np.array_equal(fs.images[1], rgb)


def test_unreadable_run_meta_is_a_bad_file_not_a_crash(two_runs):
    root, a, _ = two_runs
    (a / "meta.json").write_text("{not json")
    fs = load_frames([root], META)
    assert fs.summary.issues["bad_file"] == 1 and fs.summary.groups == 1
    with pytest.raises(UserError, match=r"meta.json:0: bad file"):
        load_frames([root], META, on_bad="fatal")
