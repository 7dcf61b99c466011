"""Streaming training data: frames read from disk on demand, for data sets bigger than memory.

``finetune.data.load_groups(..., stream="auto")`` preloads when the preprocessed frames fit in
``--max-memory-mb`` and streams otherwise. A streamed ``FrameSet`` holds every label in memory (about 50
bytes a frame: the 657,800 frames of CARLA CoRL2017 are ~35 MB of labels instead of ~35 GB of frames) and a
``LazyImages`` in place of the image array: indexing it reads the JPEG or the HDF5 row, then crops, resizes
and orders the channels exactly as the preloaded path stores them (a test compares the two byte for byte).
The DataLoader's workers do this reading, so it overlaps the training step.

Each epoch's positions are the same command-balanced multiset as with preloading (``epoch_order``: the
up-sampled turn tails or the sampler's draws); ``stream_order`` only reorders them for the disk: positions
are grouped into chunks of one file (an HDF5 file, or ``RUN_CHUNK`` consecutive JPEGs of a run), the
chunks are visited in a random order and the positions go through a bounded shuffle buffer of
``SHUFFLE_BUFFER`` entries, so a batch mixes frames of ~SHUFFLE_BUFFER/chunk files while reads stay
sequential within a file and only a few files are open (``MAX_OPEN_FILES`` per worker).
"""
import logging
import os
from collections import OrderedDict
from typing import Dict, List, Sequence, Tuple

import numpy as np

from inference.errors import UserError
from inference.imagefile import ImageRefused, ImageTooLarge, read_image
from inference.metadata import ModelMetadata
from inference.preprocess import crop_rows, resize_area
from inference.recording import FRAME_NAME

log = logging.getLogger(__name__)

KIND_JPEG, KIND_H5 = 0, 1
# Positions held by the shuffle buffer: 4096 spans ~20 CARLA files of 200 frames (a batch of 120 then mixes
# frames from ~20 places of the data set) and costs 32 kB of indices, not images.
SHUFFLE_BUFFER = 4096
# Consecutive frames of a run read as one chunk (a run's JPEGs are separate files; this only keeps a batch
# from holding 120 neighbouring, near-identical frames of one run).
RUN_CHUNK = 64
# Open HDF5 files per process; CoRL2017 files are 200 frames, so the buffer touches ~20 at a time.
MAX_OPEN_FILES = 32
# A frame that does not decode while streaming is replaced by its nearest readable neighbour in the same
# file, searched this far either side; past that the file is broken and training stops with its name.
NEIGHBOUR_SEARCH = 8


class StreamError(UserError):
    """A damaged file met while streaming. Raised in a DataLoader worker, torch re-raises it in the training
    process as ``StreamError("Caught StreamError in DataLoader worker ...\nOriginal Traceback ...")``; the
    message is cut back to the original one line here, so the CLI still prints one line."""

    def __init__(self, message: str):
        text = str(message)
        if "Original Traceback" in text:
            last = text.rstrip().splitlines()[-1]
            text = last.split("StreamError: ", 1)[-1]
        super().__init__(text)


class LazyImages:
    """Stands in for the (N, H, W, 3) uint8 frame array of a FrameSet; ``[i]`` / ``[array]`` read from disk."""

    def __init__(self, meta: ModelMetadata, files: Sequence[str], kinds: Sequence[int], keys: Sequence[str],
                 crops: Sequence[Tuple[int, int]], file_idx: np.ndarray, row: np.ndarray):
        self.h, self.w = int(meta.input_height), int(meta.input_width)
        self.rgb = meta.channel_order == "RGB"
        self.files = tuple(files)
        self.kinds = tuple(int(k) for k in kinds)
        self.keys = tuple(keys)  # HDF5 image dataset name per file ("" for runs)
        self.crops = tuple((int(a), int(b)) for a, b in crops)
        self.file_idx = np.asarray(file_idx, np.int32)
        self.row = np.asarray(row, np.int32)  # HDF5 row, or the run's frame number (frames/NNNNNN.jpg)
        self._handles: OrderedDict[int, object] = OrderedDict()
        self._pid = os.getpid()
        self.replaced = 0  # frames replaced by a neighbour in this process

    # -- array protocol used by FrameSet / Samples
    @property
    def shape(self) -> Tuple[int, int, int, int]:
        return (len(self.row), self.h, self.w, 3)

    dtype = np.dtype(np.uint8)
    ndim = 4

    def __len__(self) -> int:
        return len(self.row)

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)):
            return self.read(int(key))
        idx = np.arange(len(self))[key] if isinstance(key, slice) else np.asarray(key, np.int64)
        out = np.empty((len(idx), self.h, self.w, 3), np.uint8)
        for k, i in enumerate(idx.reshape(-1)):
            out[k] = self.read(int(i))
        return out.reshape(tuple(idx.shape) + (self.h, self.w, 3))

    def subset(self, index: np.ndarray) -> "LazyImages":
        index = np.asarray(index, np.int64)
        return LazyImages(_MetaLike(self), self.files, self.kinds, self.keys, self.crops, self.file_idx[index],
                          self.row[index])

    @property
    def nbytes_if_loaded(self) -> int:
        return len(self) * self.h * self.w * 3

    # -- reading
    def __getstate__(self) -> Dict:
        state = dict(self.__dict__)
        state["_handles"] = OrderedDict()  # open HDF5 files never cross a process boundary
        return state

    def _h5(self, f: int):
        if os.getpid() != self._pid:  # forked into a DataLoader worker: the parent's handles are not ours
            self._handles, self._pid = OrderedDict(), os.getpid()
        h = self._handles.get(f)
        if h is not None:
            self._handles.move_to_end(f)
            return h
        import h5py

        # No raw-chunk cache: rows are read once per epoch, and 32 open files x 1 MB default is memory for nothing.
        h = h5py.File(self.files[f], "r", rdcc_nbytes=0)[self.keys[f]]
        self._handles[f] = h
        while len(self._handles) > MAX_OPEN_FILES:
            _, old = self._handles.popitem(last=False)
            old.file.close()
        return h

    def _decode(self, f: int, row: int):
        """uint8 (H, W, 3) in the model's channel order, or None when the frame is unreadable. A frame whose
        header claims more pixels than inference.imagefile allows is a StreamError (not decoded, not replaced)."""
        try:
            if self.kinds[f] == KIND_H5:
                rgb = np.asarray(self._h5(f)[row])
                bgr = rgb[:, :, ::-1]  # CARLA files are RGB; the crop/resize path takes camera BGR
            else:
                bgr = read_image(os.path.join(self.files[f], "frames", FRAME_NAME % row))
        except ImageTooLarge as exc:
            raise StreamError("%s: leave the run out of --data or re-record it" % exc) from None
        except (ImageRefused, OSError, ValueError, IndexError):
            return None
        if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
            return None
        top, bottom = self.crops[f]
        small = resize_area(crop_rows(np.ascontiguousarray(bgr), top, bottom), self.w, self.h)
        return np.ascontiguousarray(small[:, :, ::-1]) if self.rgb else small

    def read(self, i: int) -> np.ndarray:
        f, row = int(self.file_idx[i]), int(self.row[i])
        img = self._decode(f, row)
        if img is not None:
            return img
        same = self.row[self.file_idx == f]
        for d in range(1, NEIGHBOUR_SEARCH + 1):
            for cand in (row + d, row - d):
                if cand in same:
                    img = self._decode(f, int(cand))
                    if img is not None:
                        self.replaced += 1
                        log.warning("%s: frame %d does not decode while streaming: replaced by frame %d",
                                    self.files[f], row, cand)
                        return img
        raise StreamError("%s: frame %d and its neighbours do not decode while streaming: the file is damaged; "
                        "copy it again or leave it out of --data" % (self.files[f], row))


class _MetaLike:
    """The three metadata fields LazyImages needs, for views of an existing LazyImages."""

    def __init__(self, src: LazyImages):
        self.input_height, self.input_width = src.h, src.w
        self.channel_order = "RGB" if src.rgb else "BGR"


def is_streamed(frames) -> bool:
    return isinstance(getattr(frames, "images", None), LazyImages)


def chunk_ids(images: LazyImages) -> np.ndarray:
    """Per frame: the read chunk it belongs to (one HDF5 file, or RUN_CHUNK consecutive frames of a run)."""
    kinds = np.asarray(images.kinds, np.int64)[images.file_idx]
    sub = np.where(kinds == KIND_H5, 0, images.row // RUN_CHUNK).astype(np.int64)
    return images.file_idx.astype(np.int64) * (1 << 31) + sub


def stream_order(order: np.ndarray, images: LazyImages, rng: np.random.Generator,
                 buffer: int = SHUFFLE_BUFFER) -> np.ndarray:
    """The positions of ``order`` (any multiset, repeats kept) in a disk-friendly shuffled order: chunks in a
    random order, each chunk's positions in file order, then a bounded shuffle buffer of ``buffer`` entries."""
    order = np.asarray(order, np.int64)
    if len(order) == 0:
        return order
    chunks = chunk_ids(images)[order]
    uniq, inverse = np.unique(chunks, return_inverse=True)
    rank = rng.permutation(len(uniq))[inverse]  # each chunk's place in this epoch's visit order
    stream = order[np.lexsort((images.row[order], rank))]
    return shuffle_buffer(stream, buffer, rng)


def shuffle_buffer(stream: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """The classic bounded shuffle: hold ``size`` items, emit a random one and put the next in its slot."""
    n = len(stream)
    size = max(1, min(int(size), n))
    buf = stream[:size].copy()
    out = np.empty(n, stream.dtype)
    slots = rng.integers(0, size, n - size) if n > size else np.zeros(0, np.int64)
    for k in range(n - size):
        j = slots[k]
        out[k] = buf[j]
        buf[j] = stream[size + k]
    out[n - size:] = buf[rng.permutation(size)]
    return out


def estimate_preload_mb(refs: Sequence, meta: ModelMetadata) -> float:
    """Upper bound of the preprocessed frames of ``refs`` in MB (from the row counts on disk)."""
    return sum(int(r.rows) for r in refs) * 3 * int(meta.input_height) * int(meta.input_width) / 1e6


__all__: List[str] = ["LazyImages", "is_streamed", "stream_order", "shuffle_buffer", "estimate_preload_mb",
                      "SHUFFLE_BUFFER"]
