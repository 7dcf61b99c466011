"""Camera frame -> model input, configured by the model's metadata and the vehicle's crop rows.

``finetune`` trains through exactly this function, so training and driving cannot drift apart.
Steps: crop rows (camera mounting, from the vehicle config), resize to the model input with
INTER_AREA (area averaging: no aliasing when shrinking 640x480 to 200x88), BGR->RGB when the model
says RGB, then ``(pixel * value_scale - mean) / std`` per channel, as float32 CHW.

The resize is nearly all of the cost. OpenCV's area resampling has a vectorised path for integer
factors and a slow general one (per-element weight tables) for the rest, whose cost grows with the
*input* size. So a crop that shrinks by ``PREDECIMATE_MIN_SCALE`` or more in both directions (the
truck's 640x320 crop: 3.2 x 3.6) is first halved by the exact 2x2 mean, then area-resampled from the
half-size image, which is much cheaper (bench_inference's ``preprocess`` rows). The result is not
bit-identical to one area resample (a source pixel on an output cell's edge is weighted as part of its
2x2 block): on 200 640x480 sitl frames with the maxx crop, 0.44 grey levels mean absolute difference
(max 41, at single-pixel rain streaks); tests/inference/test_preprocess.py bounds it. Smaller shrinks
(the simulator's 320x240 camera, 1.6 x 1.8, on which the bundled model was trained) take the single area
resample, so the bundled model sees exactly the input it was trained on.
"""
import math
from collections import deque
from typing import Deque, Dict, List, Optional, Tuple

import cv2
import numpy as np

from firmware_bridge.errors import UserError
from inference.metadata import ModelMetadata


def crop_rows(image: np.ndarray, crop_top: int = 0, crop_bottom: int = 0) -> np.ndarray:
    """The rows kept after cutting ``crop_top`` and ``crop_bottom`` rows (a view, no copy)."""
    h = image.shape[0]
    if crop_top < 0 or crop_bottom < 0 or crop_top + crop_bottom >= h:
        raise UserError(f"camera.crop_top={crop_top} + camera.crop_bottom={crop_bottom} leave no rows of a "
                        f"{h}-row frame: reduce the crop in the vehicle config")
    return image[crop_top:h - crop_bottom] if crop_bottom else image[crop_top:]


# Halve first (exact 2x2 mean) while the remaining shrink is at least this in both directions.
PREDECIMATE_MIN_SCALE = 3.0

_AFFINE_CACHE: Dict[Tuple[float, Tuple[float, ...], Tuple[float, ...]], Tuple[np.ndarray, np.ndarray]] = {}


def _affine(meta: ModelMetadata) -> Tuple[np.ndarray, np.ndarray]:
    """Per-channel (gain, offset), shaped (3, 1, 1), in *output* channel order: out = pixel * gain - offset."""
    key = (float(meta.value_scale), tuple(meta.mean), tuple(meta.std))
    got = _AFFINE_CACHE.get(key)
    if got is None:
        # A metadata document is checked at load (inference.metadata); this guards a ModelMetadata built in code.
        with np.errstate(all="ignore"):
            std = np.array(key[2], np.float64)
            gain = (key[0] / std).astype(np.float32).reshape(3, 1, 1)
            offset = (np.array(key[1], np.float64) / std).astype(np.float32).reshape(3, 1, 1)
        if not (np.all(np.isfinite(gain)) and np.all(gain > 0) and np.all(np.isfinite(offset))):
            raise UserError("model metadata scaling value_scale %r, mean %r, std %r gives zero or non-finite "
                            "pixels: re-export the model with export-onnx" % key)
        got = _AFFINE_CACHE[key] = (gain, offset)
    return got


def resize_area(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Area resampling of ``image`` to ``width`` x ``height``; halves first on large shrinks (module doc)."""
    src = image
    while (src.shape[1] >= PREDECIMATE_MIN_SCALE * width and src.shape[0] >= PREDECIMATE_MIN_SCALE * height
           and src.shape[1] % 2 == 0 and src.shape[0] % 2 == 0):
        src = cv2.resize(src, (src.shape[1] // 2, src.shape[0] // 2), interpolation=cv2.INTER_AREA)
    return cv2.resize(src, (width, height), interpolation=cv2.INTER_AREA)


def preprocess(image_bgr: np.ndarray, meta: ModelMetadata, crop_top: int = 0, crop_bottom: int = 0,
               out: Optional[np.ndarray] = None) -> np.ndarray:
    """uint8 BGR HxWx3 -> float32 (3, input_height, input_width) as the model expects it.

    ``out`` (float32, that shape) may be passed to write in place, e.g. into a FrameBuffer slot.
    """
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 BGR image, got shape {image_bgr.shape!r}")
    h, w = int(meta.input_height), int(meta.input_width)
    kept = crop_rows(image_bgr, crop_top, crop_bottom)
    small = resize_area(kept, w, h)  # (h, w, 3), the camera's dtype (uint8)
    if out is None:
        out = np.empty((3, h, w), np.float32)
    elif out.shape != (3, h, w) or out.dtype != np.float32:
        raise ValueError(f"out must be float32 {(3, h, w)!r}, got {out.dtype} {out.shape!r}")
    gain, offset = _affine(meta)
    # HWC -> CHW as a view; the camera delivers BGR, so RGB is the channel axis reversed (a view too).
    chw = small.transpose(2, 0, 1)
    if meta.channel_order == "RGB":
        chw = chw[::-1]
    np.multiply(chw, gain, out=out, dtype=np.float32)
    np.subtract(out, offset, out=out)
    return out


class Preprocessor:
    """:func:`preprocess` bound to one model's metadata and the vehicle's crop rows.

    The one preprocessing path of the drive stack: the camera's capture thread calls it (as its
    ``prepare`` hook, a new array per frame) and the drive loop calls it for a frame that came without a
    model input (into a reused buffer, ``out``). Both give the same array for the same image.
    """

    def __init__(self, meta: ModelMetadata, crop_top: int = 0, crop_bottom: int = 0) -> None:
        self.meta = meta
        self.crop_top = int(crop_top)
        self.crop_bottom = int(crop_bottom)
        self.shape = (3, int(meta.input_height), int(meta.input_width))

    def __call__(self, image_bgr: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        return preprocess(image_bgr, self.meta, self.crop_top, self.crop_bottom, out=out)


class FrameBuffer:
    """The last ``T`` preprocessed frames, oldest first, for sequence models (layout NTCHW).

    ``spacing_s`` > 0 (the model's ``frame_spacing_s``): the history is taken at the spacing the model was
    trained on, whatever the camera's rate. Every frame is pushed with its capture time; ``stacked()`` gives,
    for slot k, the kept frame nearest to ``t_newest - (T-1-k) x spacing_s`` (a 30 fps camera and a model
    trained at 10 fps: every third frame). ``spacing_s`` = 0: the last T frames pushed, whatever their times.

    Until the history spans that far, ``stacked()`` repeats the oldest frame (what a standing truck sees;
    finetune's training samples do the same at a run's start). Call ``reset()`` after a camera stall so the
    model never mixes frames across the gap.
    """

    def __init__(self, T: int, spacing_s: float = 0.0) -> None:
        if T < 1:
            raise ValueError("FrameBuffer needs T >= 1, got %r" % (T,))
        if not (spacing_s >= 0.0):
            raise ValueError("FrameBuffer spacing_s must be >= 0 s, got %r" % (spacing_s,))
        self.T = int(T)
        self.spacing_s = float(spacing_s)
        self._ring: Optional[np.ndarray] = None
        self._count = 0  # frames pushed since the last reset
        self._timed: Deque[Tuple[float, np.ndarray]] = deque()  # spacing mode: (t_s, frame), oldest first
        self._spare: List[np.ndarray] = []  # dropped frames' arrays, reused by push

    def reset(self) -> None:
        self._count = 0
        while self._timed:
            self._spare.append(self._timed.popleft()[1])

    def __len__(self) -> int:
        """Frames pushed since the last reset, at most T (spacing mode: distinct frames ``stacked`` would use)."""
        if self.spacing_s > 0:
            return len(set(id(f) for f in self._pick())) if self._timed else 0
        return min(self._count, self.T)

    @property
    def full(self) -> bool:
        """The history spans the whole window: T frames (spacing mode: (T-1) x spacing_s of frames)."""
        if self.spacing_s > 0:
            if not self._timed:
                return False
            return self._timed[-1][0] - self._timed[0][0] >= (self.T - 1) * self.spacing_s - 0.5 * self._interval()
        return self._count >= self.T

    def push(self, chw: np.ndarray, t_s: Optional[float] = None) -> None:
        """Add the newest frame; ``t_s``: its capture time in seconds (any clock), required with a spacing."""
        self._count += 1
        if self.spacing_s <= 0:
            if self._ring is None or self._ring.shape[1:] != chw.shape:
                self._ring = np.empty((self.T,) + tuple(chw.shape), np.float32)
                self._count = 1
            self._ring[(self._count - 1) % self.T] = chw
            return
        if t_s is None or not math.isfinite(t_s):
            raise ValueError("FrameBuffer with spacing %g s needs each frame's capture time" % self.spacing_s)
        t_s = float(t_s)
        if self._timed and (t_s < self._timed[-1][0] or self._timed[-1][1].shape != chw.shape):
            self.reset()  # the clock went back or the input changed: a new history
        buf = self._spare.pop() if self._spare and self._spare[-1].shape == chw.shape else np.empty(chw.shape, np.float32)
        buf[...] = chw
        self._timed.append((t_s, buf))
        # Keep one frame older than the oldest slot's target time (the nearest may be on either side of it).
        horizon = t_s - (self.T - 1) * self.spacing_s
        while len(self._timed) > 1 and self._timed[1][0] <= horizon:
            self._spare.append(self._timed.popleft()[1])
        del self._spare[4:]

    def _interval(self) -> float:
        """Mean seconds between the kept frames (0 with fewer than two)."""
        if len(self._timed) < 2:
            return 0.0
        return (self._timed[-1][0] - self._timed[0][0]) / (len(self._timed) - 1)

    def _pick(self) -> List[np.ndarray]:
        newest = self._timed[-1][0]
        out = []
        j = 0
        frames = self._timed
        for k in range(self.T):
            want = newest - (self.T - 1 - k) * self.spacing_s
            while j + 1 < len(frames) and abs(frames[j + 1][0] - want) < abs(frames[j][0] - want):
                j += 1
            out.append(frames[j][1])
        return out

    def stacked(self) -> np.ndarray:
        """(T, C, H, W) float32, oldest first; a fresh array (safe to hand to the runtime)."""
        if self.spacing_s > 0:
            if not self._timed:
                raise RuntimeError("FrameBuffer is empty: push a frame first")
            return np.stack(self._pick())
        if self._ring is None or self._count == 0:
            raise RuntimeError("FrameBuffer is empty: push a frame first")
        n = len(self)
        start = self._count - n
        idx = [(start + i) % self.T for i in range(n)]
        idx = [idx[0]] * (self.T - n) + idx
        return self._ring[idx]
