"""The streaming loader (finetune/stream.py): the same frames, labels and balanced multiset as preloading,
read on demand through a bounded shuffle buffer; training end to end on it, also under torchrun."""
import json
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from ft_synth import write_carla, write_run

from finetune.data import load_frames, scan_groups
from finetune.sampling import epoch_order
from finetune.stream import MAX_OPEN_FILES, LazyImages, chunk_ids, is_streamed, shuffle_buffer, stream_order
from inference.metadata import ModelMetadata

META = ModelMetadata(architecture="cil", arch_config={})
PATTERN = [2] * 12 + [3] * 8 + [2] * 4 + [4] * 8 + [5] * 8


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """Two runs (cropped 160x120 JPEGs) and three CARLA files (two episodes)."""
    root = tmp_path_factory.mktemp("mixed")
    for i in range(2):
        write_run(root / "runs" / ("r%d" % i), PATTERN, seed=i, perturbed_every=5)
    (root / "carla").mkdir()
    cmds = np.array([2] * 20 + [3] * 10 + [4] * 10, np.float32)
    write_carla(root / "carla" / "data_00000.h5", n=40, seed=0, commands=cmds)
    write_carla(root / "carla" / "data_00001.h5", n=40, seed=1, t0_ms=4000.0, x0=20.0, commands=cmds[::-1].copy())
    write_carla(root / "carla" / "data_00002.h5", n=40, seed=2, commands=cmds)
    return root


def test_streamed_frames_equal_the_preloaded_ones(mixed):
    paths = [mixed / "runs", mixed / "carla"]
    pre = load_frames(paths, META)
    st = load_frames(paths, META, stream="stream")
    assert is_streamed(st) and not is_streamed(pre) and len(st) == len(pre) == 200
    for name in ("controls", "speed_mps", "command", "perturbed", "group"):
        assert np.array_equal(getattr(st, name), getattr(pre, name)), name
    assert st.groups == pre.groups and st.summary.per_command == pre.summary.per_command
    assert all("(streamed)" in s for s in st.summary.sources)
    idx = np.arange(len(pre))
    assert np.array_equal(st.images[idx], pre.images)  # byte for byte, runs (cropped) and CARLA
    assert np.array_equal(st.images[7], pre.images[7]) and st.images[[3, 4]].shape == (2, 88, 200, 3)
    sub = st.subset(np.array([150, 3, 3]))
    assert is_streamed(sub) and np.array_equal(sub.images[idx[:3]], pre.images[[150, 3, 3]])


def test_auto_streams_only_what_does_not_fit(mixed):
    from finetune.data import load_groups

    refs = scan_groups([mixed / "carla"])
    need_mb = 120 * 88 * 200 * 3 / 1e6  # 6.3 MB preprocessed
    assert not is_streamed(load_groups(refs, META, stream="auto", max_memory_mb=need_mb + 1))
    assert is_streamed(load_groups(refs, META, stream="auto", max_memory_mb=need_mb - 1))


def test_shuffle_buffer_is_bounded_and_a_permutation():
    rng = np.random.default_rng(0)
    stream = np.arange(5000)
    out = shuffle_buffer(stream, 64, rng)
    assert sorted(out.tolist()) == stream.tolist()
    # An item leaves at most size-1 places before it entered: the buffer never looks further ahead.
    assert np.all(out < np.arange(5000) + 64)
    assert np.mean(np.abs(out - np.arange(5000))) > 10  # and it does shuffle


def test_stream_order_keeps_the_balanced_multiset_and_reads_few_files(mixed):
    st = load_frames([mixed / "runs", mixed / "carla"], META, stream="stream")
    rng = np.random.default_rng(1)
    for mode in ("upsample", "sampler", "none"):
        order = epoch_order(st.command, st.group, mode, rng)
        got = stream_order(order, st.images, rng, buffer=16)
        assert np.array_equal(np.sort(got), np.sort(order)), mode  # the same positions, repeats included
    chunks = chunk_ids(st.images)
    got = stream_order(np.arange(len(st)), st.images, rng, buffer=16)
    # Within any 16 consecutive positions only a few chunks (files / run blocks) are touched.
    windows = [len(np.unique(chunks[got[k:k + 16]])) for k in range(0, len(got) - 16)]
    assert max(windows) <= 4 and len(np.unique(chunks)) == 5


def test_open_files_are_bounded_and_a_broken_frame_is_replaced(tmp_path, caplog):
    d = tmp_path / "many"
    d.mkdir()
    for k in range(MAX_OPEN_FILES + 6):
        write_carla(d / ("data_%05d.h5" % k), n=3, seed=k, t0_ms=k * 1000.0)
    st = load_frames([d], META, stream="stream")
    assert isinstance(st.images, LazyImages)
    st.images[np.arange(len(st))]
    assert len(st.images._handles) == MAX_OPEN_FILES
    run = write_run(tmp_path / "run", [2] * 6)
    rs = load_frames([run], META, stream="stream")
    (run / "frames" / "000002.jpg").write_bytes(b"not a jpeg")
    good = cv2.imread(str(run / "frames" / "000003.jpg"))
    assert good is not None
    img = rs.images[2]
    assert np.array_equal(img, rs.images[3]) and rs.images.replaced == 1
    assert any("000002" in r.message or "frame 2" in r.message for r in caplog.records)


torch = pytest.importorskip("torch")
TINY = (("width", 0.125), ("image_fc", (32, 32)), ("speed_fc", (8, 8)), ("join_fc", 32),
        ("branch_fc", (16, 16)), ("speed_head_fc", (16, 16)))
TINY_CLI = ["--arch", "cil", "--width", "0.125", "--arch-set", "image_fc=32,32", "--arch-set", "speed_fc=8,8",
            "--arch-set", "join_fc=32", "--arch-set", "branch_fc=16,16", "--arch-set", "speed_head_fc=16,16"]


@pytest.mark.needs_torch
def test_training_streamed_matches_preloaded_counts_and_learns(mixed, tmp_path):
    from finetune.train import TrainConfig, train

    # 2 epochs: the split keyed on run names holds out r0 and the last CARLA episode, which one epoch of the
    # tiny model does not yet beat its random init on (0.1716 -> 0.1722)
    kw = dict(data=(str(mixed / "runs"), str(mixed / "carla")), arch="cil", arch_overrides=TINY, epochs=2,
              batch_size=16, lr=3e-3, progress=False, val_fraction=0.3, threads=1, export=False)
    pre = train(TrainConfig(out=str(tmp_path / "pre"), loader="preload", **kw))
    st = train(TrainConfig(out=str(tmp_path / "st"), loader="stream", workers=1, **kw))
    assert st["train_summary"]["frames"] == pre["train_summary"]["frames"]
    assert st["train_frames"] == pre["train_frames"]  # the same balanced epochs, only the order differs
    assert st["before"]["loss"] == pytest.approx(pre["before"]["loss"], rel=1e-5)  # same frames, same model
    assert st["after"]["loss"] < st["before"]["loss"]


@pytest.mark.needs_torch
def test_a_file_damaged_while_streaming_is_one_line_even_from_a_worker(tmp_path):
    from finetune.stream import StreamError

    f = write_carla(tmp_path / "data_00000.h5", n=40, seed=0)
    st = load_frames([f], META, stream="stream")
    data = f.read_bytes()
    f.write_bytes(data[:len(data) // 2])  # truncated after the scan: every read of it fails
    loader = torch.utils.data.DataLoader(st.images, batch_size=4, num_workers=1)
    with pytest.raises(StreamError) as got:
        next(iter(loader))
    msg = str(got.value)
    assert "\n" not in msg and "data_00000.h5: frame 0" in msg and "copy it again" in msg


@pytest.mark.needs_torch
def test_torchrun_two_processes_streaming_carla(mixed, tmp_path):
    out = tmp_path / "ddp"
    torchrun = Path(sys.executable).parent / "torchrun"
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [str(torchrun), "--nproc_per_node", "2", "--master_addr", "127.0.0.1", "--master_port", str(port),
           "-m", "finetune", "--data", str(mixed / "carla"), str(mixed / "runs" / "r0"), "--val-data",
           str(mixed / "runs" / "r1"), "--loader", "stream", "--workers", "1",
           "--out", str(out), "--epochs", "1", "--batch-size", "8", "--no-progress", "-q", "--threads", "1"] + TINY_CLI
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=str(Path(__file__).parents[2]))
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((out / "report.json").read_text())
    assert doc["world_size"] == 2 and (out / "model.onnx").is_file()
    # Each rank streamed its own whole episodes/runs; the counts are over both.
    assert doc["train_summary"]["frames"] == 120 + 40 and doc["val_summary"]["frames"] == 40
    assert "(streamed)" in " ".join(doc["train_lines"])
