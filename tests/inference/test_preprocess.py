import numpy as np
import pytest

from firmware_bridge.errors import UserError
from inference.metadata import ModelMetadata
from inference.preprocess import FrameBuffer, crop_rows, preprocess


def _meta(**kw):
    return ModelMetadata(architecture="cil", arch_config={}, **kw)


def _reference(img_bgr, top, bottom, meta):
    """By hand: crop, 2x2 block mean (what area resampling is for an exact factor 2), RGB, affine."""
    kept = img_bgr[top:img_bgr.shape[0] - bottom].astype(np.float64)
    h, w = kept.shape[0] // 2, kept.shape[1] // 2
    small = kept.reshape(h, 2, w, 2, 3).mean(axis=(1, 3))
    if meta.channel_order == "RGB":
        small = small[:, :, ::-1]
    chw = small.transpose(2, 0, 1) * meta.value_scale
    mean = np.array(meta.mean).reshape(3, 1, 1)
    std = np.array(meta.std).reshape(3, 1, 1)
    return (chw - mean) / std


@pytest.mark.parametrize("meta", [
    _meta(),
    _meta(mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225)),
    _meta(channel_order="BGR", value_scale=1.0),
])
def test_equals_hand_computed_reference(meta):
    rng = np.random.default_rng(1)
    top, bottom = 10, 6
    img = rng.integers(0, 256, (88 * 2 + top + bottom, 200 * 2, 3), dtype=np.uint8)
    out = preprocess(img, meta, crop_top=top, crop_bottom=bottom)
    assert out.dtype == np.float32 and out.shape == (3, 88, 200)
    ref = _reference(img, top, bottom, meta)
    # The resize rounds its mean to uint8: half a grey level is the only allowed difference.
    tol = 0.5 * meta.value_scale / min(meta.std)
    np.testing.assert_allclose(out, ref, atol=tol + 1e-6)


def _area_weights(n_in, n_out):
    """(n_out, n_in): output cell o covers source [o*s, (o+1)*s), s = n_in/n_out; weight = overlap / s."""
    s = n_in / n_out
    w = np.zeros((n_out, n_in))
    for o in range(n_out):
        a, b = o * s, (o + 1) * s
        for i in range(int(np.floor(a)), min(n_in, int(np.ceil(b)))):
            w[o, i] = max(0.0, min(b, i + 1) - max(a, i)) / s
    return w


def _area(img, w_out, h_out):
    """Exact area resampling in float64, by the definition."""
    img = img.astype(np.float64)
    wy, wx = _area_weights(img.shape[0], h_out), _area_weights(img.shape[1], w_out)
    return np.einsum("yi,ijc->yjc", wy, np.einsum("xj,ijc->ixc", wx, img))


def _scene(h, w, seed=0):
    """Something like a road frame: smooth sky/road gradients, hard lane edges, a few thin streaks, sensor noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.empty((h, w, 3))
    img[...] = (90 + 60 * y / h)[..., None] * np.array([1.0, 0.9, 0.8])
    img[y < 0.4 * h] = (200, 170, 140)
    lane = np.abs(x - (0.5 * w + 0.6 * (y - 0.4 * h))) < 0.01 * w + 1
    img[lane & (y >= 0.4 * h)] = (230, 230, 230)
    for _ in range(20):
        c0, r0 = rng.integers(0, w), rng.integers(0, h - 20)
        img[r0:r0 + 15, c0] = 250
    img += rng.normal(0.0, 2.0, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def test_truck_frame_halves_then_area_resamples():
    """640x480 with the maxx crop shrinks 3.2 x 3.6: an exact 2x2 mean first, then area from 320x160."""
    meta = _meta(channel_order="BGR", value_scale=1.0)  # output in grey levels, BGR: compare pixels directly
    img = _scene(480, 640)
    out = preprocess(img, meta, crop_top=120, crop_bottom=40).transpose(1, 2, 0)
    kept = img[120:440].astype(np.float64)
    half = kept.reshape(160, 2, 320, 2, 3).mean(axis=(1, 3))
    ref = _area(half, 200, 88)
    # Two uint8 roundings (after the halving, after the resample): at most one grey level in all.
    np.testing.assert_allclose(out, ref, atol=1.0 + 1e-6)
    # Against one exact area resample of the crop (what the bundled model's 1.6x training path is):
    # within a grey level on average on a road-like frame (sitl frames: 0.44, module doc).
    exact = _area(kept, 200, 88)
    assert np.abs(out - exact).mean() < 1.0


def test_small_shrink_is_one_exact_area_resample():
    """The simulator camera (320x240, crop 46/36 -> 1.6 x 1.8): one area resample, as the bundled model was trained."""
    meta = _meta(channel_order="BGR", value_scale=1.0)
    img = _scene(240, 320, seed=1)
    out = preprocess(img, meta, crop_top=46, crop_bottom=36).transpose(1, 2, 0)
    ref = _area(img[46:204], 200, 88)
    np.testing.assert_allclose(out, ref, atol=0.5 + 1e-6)  # only the uint8 rounding of the resize


def test_channel_order_is_swapped_for_rgb():
    img = np.zeros((88, 200, 3), np.uint8)
    img[..., 0] = 255  # pure blue in BGR
    rgb = preprocess(img, _meta())
    assert rgb[2].min() == pytest.approx(1.0) and rgb[0].max() == 0.0
    bgr = preprocess(img, _meta(channel_order="BGR"))
    assert bgr[0].min() == pytest.approx(1.0) and bgr[2].max() == 0.0


def test_full_frame_640x480_and_out_buffer():
    img = np.full((480, 640, 3), 128, np.uint8)
    buf = np.zeros((3, 88, 200), np.float32)
    got = preprocess(img, _meta(), crop_top=120, crop_bottom=40, out=buf)
    assert got is buf
    np.testing.assert_allclose(buf, 128 / 255.0, atol=1e-6)
    with pytest.raises(ValueError):
        preprocess(img, _meta(), out=np.zeros((3, 10, 10), np.float32))
    with pytest.raises(ValueError):
        preprocess(img[..., 0], _meta())


def test_crop_that_leaves_nothing_is_a_user_error():
    img = np.zeros((100, 50, 3), np.uint8)
    assert crop_rows(img, 10, 20).shape == (70, 50, 3)
    with pytest.raises(UserError, match="crop_top=60.*crop_bottom=40"):
        crop_rows(img, 60, 40)


def test_frame_buffer_order_padding_and_reset():
    fb = FrameBuffer(3)
    with pytest.raises(RuntimeError):
        fb.stacked()
    frames = [np.full((3, 2, 2), float(i), np.float32) for i in range(5)]
    fb.push(frames[0])
    assert not fb.full
    assert fb.stacked()[:, 0, 0, 0].tolist() == [0, 0, 0]  # padded with the oldest
    fb.push(frames[1])
    assert fb.stacked()[:, 0, 0, 0].tolist() == [0, 0, 1]
    for f in frames[2:]:
        fb.push(f)
    assert fb.full and fb.stacked().shape == (3, 3, 2, 2)
    assert fb.stacked()[:, 0, 0, 0].tolist() == [2, 3, 4]  # the last T, oldest first
    s = fb.stacked()
    fb.push(frames[0])
    assert s[:, 0, 0, 0].tolist() == [2, 3, 4]  # a returned stack is a copy
    fb.reset()
    assert len(fb) == 0 and not fb.full
    fb.push(frames[4])
    assert fb.stacked()[:, 0, 0, 0].tolist() == [4, 4, 4]
    with pytest.raises(ValueError):
        FrameBuffer(0)


def test_frame_buffer_takes_the_history_at_the_trained_spacing():
    """A model trained at 10 fps (spacing 0.1 s, T=3) on a 30 fps camera: every third frame, newest last."""
    fb = FrameBuffer(3, spacing_s=0.1)
    with pytest.raises(ValueError, match="capture time"):
        fb.push(np.zeros((3, 2, 2), np.float32))
    for i in range(12):  # frame i at i/30 s, value i
        fb.push(np.full((3, 2, 2), float(i), np.float32), t_s=100.0 + i / 30.0)
        if i == 0:
            assert fb.stacked()[:, 0, 0, 0].tolist() == [0, 0, 0] and not fb.full
        if i == 4:  # 0.133 s of history: the slot 0.2 s back repeats the oldest
            assert fb.stacked()[:, 0, 0, 0].tolist() == [0, 1, 4] and not fb.full
    assert fb.full
    assert fb.stacked()[:, 0, 0, 0].tolist() == [5, 8, 11]  # 0.2 s and 0.1 s before the newest
    assert len(fb._timed) <= 8  # only the frames the window still needs are kept
    # The same model on a 10 fps camera sees the same time span: consecutive frames.
    fb10 = FrameBuffer(3, spacing_s=0.1)
    for i in range(5):
        fb10.push(np.full((3, 2, 2), float(i), np.float32), t_s=i * 0.1)
    assert fb10.stacked()[:, 0, 0, 0].tolist() == [2, 3, 4]
    # A 20 fps camera with 1 ms of jitter: every second frame.
    fb20 = FrameBuffer(3, spacing_s=0.1)
    jitter = [0.0, 0.001, -0.001, 0.0005, 0.0, -0.0008, 0.001, 0.0, 0.0]
    for i in range(9):
        fb20.push(np.full((3, 2, 2), float(i), np.float32), t_s=i * 0.05 + jitter[i])
    assert fb20.stacked()[:, 0, 0, 0].tolist() == [4, 6, 8]
    fb.reset()  # a stall: nothing from before the gap
    fb.push(np.full((3, 2, 2), 50.0, np.float32), t_s=200.0)
    assert fb.stacked()[:, 0, 0, 0].tolist() == [50, 50, 50]
    with pytest.raises(ValueError):
        FrameBuffer(3, spacing_s=-0.1)
