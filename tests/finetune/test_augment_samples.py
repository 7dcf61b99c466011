import numpy as np
import pytest

from finetune.augment import build_augmenter
from finetune.data import load_frames
from inference.errors import UserError
from inference.metadata import ModelMetadata

torch = pytest.importorskip("torch")
from finetune.train import Samples, Scaler, TrainConfig, train  # noqa: E402

pytestmark = pytest.mark.needs_torch
META = ModelMetadata(architecture="cil", arch_config={})


def test_augmenter_has_the_thesis_transforms_and_no_geometry():
    aug = build_augmenter("default", seed=0)
    names = [type(t).__name__ for t in aug.transforms]
    assert names == ["PlanckianJitter", "MultiplicativeNoise", "RandomBrightnessContrast",
                     "RandomBrightnessContrast", "GaussianBlur", "GaussNoise", "CoarseSaltAndPepper",
                     "CoarseDropout"]
    assert build_augmenter("none") is None
    with pytest.raises(UserError, match="unknown augmentation"):
        build_augmenter("heavy")
    # Every transform at p=1 keeps shape and dtype, and changes the image.
    rng = np.random.default_rng(0)
    img = (rng.random((88, 200, 3)) * 200 + 20).astype(np.uint8)
    for t in aug.transforms:
        t.p = 1.0
        out = t(image=img)["image"]
        assert out.shape == img.shape and out.dtype == np.uint8
        assert not np.array_equal(out, img), type(t).__name__
    # No geometric change: a bright column stays where it is through the whole pipeline.
    col = np.zeros((88, 200, 3), np.uint8)
    col[:, 150:160] = 200
    outs = [build_augmenter("default", seed=s)(image=col)["image"].astype(int).sum(axis=(0, 2)) for s in range(5)]
    for o in outs:
        assert 140 <= int(np.argmax(o)) <= 170


def test_coarse_salt_and_pepper_makes_blocks():
    aug = build_augmenter("default", seed=3)
    sp = [t for t in aug.transforms if type(t).__name__ == "CoarseSaltAndPepper"][0]
    sp.p = 1.0
    sp.amount = (0.2, 0.2)
    sp.size_px = (4, 4)
    out = sp(image=np.full((88, 200, 3), 127, np.uint8))["image"]
    assert (out == 255).any() and (out == 0).any()
    white = (out[:, :, 0] == 255)
    ys, xs = np.nonzero(white)
    assert white[ys[0] // 4 * 4:(ys[0] // 4 + 1) * 4, xs[0] // 4 * 4:(xs[0] // 4 + 1) * 4].all()  # a 4x4 block


def test_sequence_samples_never_cross_runs(two_runs):
    root, _, _ = two_runs
    fs = load_frames([root], META)
    s = Samples(fs, 3)
    first_of_b = int(np.flatnonzero(fs.group == 1)[0])
    seq = s.image(first_of_b)
    assert seq.shape == (3, 88, 200, 3)
    assert all(np.array_equal(seq[k], fs.images[first_of_b]) for k in range(3))  # repeats, like FrameBuffer
    seq = s.image(first_of_b + 1)
    assert np.array_equal(seq[0], fs.images[first_of_b]) and np.array_equal(seq[2], fs.images[first_of_b + 1])
    x = Scaler(META)(torch.from_numpy(seq[None]))
    assert tuple(x.shape) == (1, 3, 3, 88, 200) and float(x.max()) <= 1.0


def test_sequence_model_trains_and_exports(two_runs, tmp_path):
    root, _, _ = two_runs
    tiny = (("width", 0.125), ("image_fc", (16, 16)), ("speed_fc", (8, 8)), ("join_fc", 16),
            ("branch_fc", (8, 8)), ("speed_head_fc", (8, 8)), ("sequence_length", 2))
    # blocks of 10 frames: each of the two runs holds a command the other lacks, so no whole-run split trains all
    r = train(TrainConfig(data=(str(root),), out=str(tmp_path / "o"), arch="supercam3d", arch_overrides=tiny,
                          epochs=1, batch_size=8, progress=False, val_fraction=0.4, threads=1, split_block=10))
    assert r["epochs_run"] == 1 and (tmp_path / "o" / "model.onnx").is_file()
    # The history spacing is the training data's frame interval (20 fps), exported for the drive loop.
    from models.onnx_load import load_from_onnx

    _, meta = load_from_onnx(tmp_path / "o" / "model.onnx")
    assert r["frame_spacing_s"] == pytest.approx(0.05) and meta.frame_spacing_s == pytest.approx(0.05)
    r = train(TrainConfig(data=(str(root),), out=str(tmp_path / "o2"), init=str(tmp_path / "o" / "ckpt.pt"),
                          frame_spacing_s=0.1, epochs=1, batch_size=8, progress=False, val_fraction=0.4, threads=1,
                          split_block=10, accept_worse=True))  # one epoch: judged on the spacing, not its loss
    assert load_from_onnx(tmp_path / "o2" / "model.onnx")[1].frame_spacing_s == pytest.approx(0.1)


def test_sequence_samples_take_history_at_the_spacing_in_seconds(two_runs):
    """Runs recorded at 20 fps, a model at 0.1 s spacing: every second frame, never across runs, never later."""
    root, _, _ = two_runs
    fs = load_frames([root], META)
    assert fs.frame_interval_s() == pytest.approx(0.05)
    s = Samples(fs, 3, spacing_s=0.1)
    first_of_b = int(np.flatnonzero(fs.group == 1)[0])
    i = first_of_b + 9
    assert s.history[i].tolist() == [i - 4, i - 2, i]
    assert s.history[first_of_b + 3].tolist() == [first_of_b, first_of_b + 1, first_of_b + 3]  # nearest: 0.05 s
    assert s.history[first_of_b].tolist() == [first_of_b] * 3
    assert (s.history <= np.arange(len(fs))[:, None]).all()
    assert np.array_equal(s.image(i)[0], fs.images[i - 4])
    # Frames dropped from a run (gaps) are bridged by time, not by position.
    sub = fs.subset(np.r_[0:5, 7:len(fs)])  # run a loses its frames 5 and 6
    s2 = Samples(sub, 3, spacing_s=0.1)
    # position 6 = frame 8 (0.4 s): 0.3 s is gone, its nearest is 0.35 s
    assert sub.times()[s2.history[6]].tolist() == pytest.approx([0.2, 0.35, 0.4])
    # Without a spacing: the previous frames, as before.
    assert Samples(fs, 3).history[i].tolist() == [i - 2, i - 1, i]


def test_init_weights_copies_a_cils_weights_into_a_supercam(tmp_path, two_runs):
    from finetune.train import copy_matching_weights
    from models.checkpoint import save_checkpoint
    from models.fixtures import TINY
    from models.registry import build_model

    cil = build_model("cil", **TINY["cil"])
    save_checkpoint(tmp_path / "cil.pt", cil)
    seq = build_model("supercam_lstm_attn", **dict(TINY["supercam_lstm_attn"], lstm_hidden=32))
    desc = copy_matching_weights(seq, str(tmp_path / "cil.pt"))
    assert "fresh" in desc
    mine, theirs = seq.state_dict(), cil.state_dict()
    for k in ("image.convs.0.weight", "image_fc.0.weight", "join.0.weight", "branches.heads.0.0.weight"):
        if k in theirs:
            assert torch.equal(mine[k], theirs[k]), k
    assert sum(torch.equal(mine[k], theirs[k]) for k in theirs if k in mine) >= 0.8 * len(theirs)
    assert not any(k.startswith(("lstm.", "attn_")) for k in theirs)  # the rest start fresh
    other = build_model("supercam_lstm", **dict(TINY["supercam_lstm"], width=0.25, image_fc=(7, 7), speed_fc=(3, 3),
                                                 join_fc=5, branch_fc=(3, 3), speed_head_fc=(3, 3), lstm_hidden=4))
    with pytest.raises(UserError, match="no weight"):
        copy_matching_weights(other, str(tmp_path / "cil.pt"))
