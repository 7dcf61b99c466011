"""Validation split by run/episode (never by frame) and command balancing for each training epoch.

Neighbouring frames at 10-30 Hz are near-duplicates, so a frame-level split measures memorisation; whole
runs (or CARLA episodes) go to one side. A single long run can be cut into contiguous blocks instead
(``block_frames``), with ``gap_frames`` of train data dropped on each side of a train/val boundary.
"""
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from inference.errors import UserError
from inference.types import CommandCode

BALANCE_MODES = ("upsample", "sampler", "none")
# mixed: every batch a shuffled slice of the epoch; command: one command per batch, the commands in turn
# (source thesis 5.5: a LEFT batch, then RIGHT, FOLLOW, STRAIGHT, repeated over the data set).
BATCHINGS = ("mixed", "command")
# The thesis's order of the per-command batches (5.5).
THESIS_COMMAND_ORDER = (int(CommandCode.LEFT), int(CommandCode.RIGHT), int(CommandCode.FOLLOW),
                        int(CommandCode.STRAIGHT))
# Up-sampling repeats the last third of each LEFT/RIGHT segment; at most this many extra copies of a
# segment's tail, so a 20-frame tail is not memorised (the command-balanced sampler has no such limit).
MAX_TAIL_COPIES = 3
# Block split: frames dropped from training next to a validation block (0.25 s at 20 Hz), so the two
# sides never hold near-identical neighbours.
DEFAULT_GAP_FRAMES = 5


@dataclass(frozen=True)
class Split:
    train: np.ndarray  # frame indices
    val: np.ndarray
    val_units: Tuple[str, ...]  # names of the runs / blocks held out
    dropped: int  # guard-gap frames used by neither side


def _units(group: np.ndarray, groups, block_frames: Optional[int]) -> List[Tuple[str, np.ndarray]]:
    units = []
    for g, name in enumerate(groups):
        idx = np.flatnonzero(group == g)
        if block_frames:
            for k, start in enumerate(range(0, len(idx), block_frames)):
                units.append(("%s[block %d]" % (name, k), idx[start:start + block_frames]))
        elif len(idx):
            units.append((name, idx))
    return units


def split_units(sizes: Sequence[int], val_fraction: float, seed: int) -> List[int]:
    """Indices of the units (runs, episodes, blocks) held out: drawn in a seeded order until they hold
    ``val_fraction`` of all frames; at least one unit is always left for training."""
    if not 0.0 < val_fraction < 1.0:
        raise UserError("--val-fraction %g: use a value in (0, 1), or give --val-data" % val_fraction)
    if len(sizes) < 2:
        n = int(sum(sizes))
        # about ten blocks, each well above the guard gaps around a held-out block, and at least two
        block = max(1, min(n // 2, max(4 * DEFAULT_GAP_FRAMES, n // 10)))
        raise UserError("only one run/episode (%d frames): validation must not share a run with training; hold "
                        "out contiguous blocks of it with --split-block %d, or give more runs or --val-data RUN"
                        % (n, block))
    order = np.random.default_rng(seed).permutation(len(sizes))
    want = val_fraction * float(sum(sizes))
    picked, n_val = [], 0
    for i in order[:-1]:
        if n_val >= want:
            break
        picked.append(int(i))
        n_val += int(sizes[i])
    return sorted(picked)


def assign_shards(sizes: Sequence[int], world: int) -> List[List[int]]:
    """Units -> ``world`` lists, largest first onto the least-loaded rank (deterministic: ties by index)."""
    shards: List[List[int]] = [[] for _ in range(world)]
    load = [0] * world
    for i in sorted(range(len(sizes)), key=lambda k: (-int(sizes[k]), k)):
        r = min(range(world), key=lambda k: (load[k], k))
        shards[r].append(i)
        load[r] += int(sizes[i])
    return [sorted(s) for s in shards]


def split_by_group(group: np.ndarray, groups, val_fraction: float, seed: int,
                   block_frames: Optional[int] = None, gap_frames: int = DEFAULT_GAP_FRAMES) -> Split:
    """Hold out whole runs/episodes (or blocks of ``block_frames``) until ``val_fraction`` of the frames."""
    units = _units(group, groups, block_frames)
    val_units = split_units([len(u[1]) for u in units], val_fraction, seed)
    is_val = np.zeros(len(group), bool)
    for i in val_units:
        is_val[units[i][1]] = True
    keep = np.ones(len(group), bool)
    if block_frames and gap_frames > 0:
        for g in range(len(groups)):
            idx = np.flatnonzero(group == g)
            side = is_val[idx]
            for b in np.flatnonzero(side[1:] != side[:-1]):  # boundary between idx[b] and idx[b+1]
                lo, hi = max(0, b + 1 - gap_frames), min(len(idx), b + 1 + gap_frames)
                seg = idx[lo:hi]
                keep[seg[~is_val[seg]]] = False
    train = np.flatnonzero(~is_val & keep)
    val = np.flatnonzero(is_val)
    if len(train) == 0 or len(val) == 0:
        raise UserError("the split left %d training and %d validation frames: lower --val-fraction or add runs"
                        % (len(train), len(val)))
    return Split(train, val, tuple(units[i][0] for i in sorted(val_units)), int(np.count_nonzero(~keep)))


def _segments(mask: np.ndarray, group: np.ndarray) -> List[Tuple[int, int]]:
    """[start, end) index ranges where ``mask`` is True without changing group."""
    out, start = [], None
    for i in range(len(mask) + 1):
        inside = i < len(mask) and mask[i] and (start is None or group[i] == group[start])
        if start is not None and not inside:
            out.append((start, i))
            start = None
        if i < len(mask) and mask[i] and start is None:
            start = i
    return out


def upsample_turns(command: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Positions into ``command`` (with repeats) for one epoch, thesis section 6.6.3.

    The LEFT/RIGHT command arrives before the turn, so the early part of a turn segment looks like FOLLOW;
    the last third is the turn itself. Those tails are repeated (at most MAX_TAIL_COPIES extra copies each)
    until each turn command has as many frames as the largest non-turn command.
    """
    base = np.arange(len(command))
    turn_codes = (int(CommandCode.LEFT), int(CommandCode.RIGHT))
    others = [int(np.count_nonzero(command == c)) for c in (int(CommandCode.FOLLOW), int(CommandCode.STRAIGHT))]
    target = max(others) if others else 0
    extra = [base]
    for code in turn_codes:
        have = int(np.count_nonzero(command == code))
        if have == 0 or have >= target:
            continue
        tails = [np.arange(e - max(1, (e - s) // 3), e) for s, e in _segments(command == code, group)]
        tail = np.concatenate(tails)
        copies = min(MAX_TAIL_COPIES, int(np.ceil((target - have) / max(1, len(tail)))))
        need = min(target - have, copies * len(tail))
        extra.append(np.resize(tail, need))
    return np.concatenate(extra)


def epoch_order(command: np.ndarray, group: np.ndarray, mode: str, rng: np.random.Generator) -> np.ndarray:
    """Shuffled positions into the training arrays for one epoch."""
    if mode == "none":
        return rng.permutation(len(command))
    if mode == "upsample":
        pos = upsample_turns(command, group)
        return pos[rng.permutation(len(pos))]
    if mode == "sampler":
        codes, counts = np.unique(command, return_counts=True)
        w = 1.0 / counts[np.searchsorted(codes, command)]
        return rng.choice(len(command), size=len(command), replace=True, p=w / w.sum())
    raise UserError("unknown --balance %r: use one of %s" % (mode, ", ".join(BALANCE_MODES)))


def shard(order: np.ndarray, rank: int, world: int) -> np.ndarray:
    """This rank's share; every rank gets the same count (the tail that does not divide is dropped)."""
    n = (len(order) // world) * world
    return order[rank:n:world]


def make_batches(order: np.ndarray, command: np.ndarray, batch_size: int, batching: str = "mixed") -> List[List[int]]:
    """The epoch's positions ``order`` cut into batches.

    ``mixed``: consecutive slices. ``command``: each batch holds one command (its positions in epoch order);
    the commands take turns LEFT, RIGHT, FOLLOW, STRAIGHT while each has batches left, so an epoch is not
    biased towards one branch for long stretches. A command's last short batch is kept, but not a batch of
    one frame (batch norm cannot train on one sample)."""
    if batching not in BATCHINGS:
        raise UserError("unknown --batching %r: use one of %s" % (batching, ", ".join(BATCHINGS)))
    order = np.asarray(order, np.int64)
    if batching == "mixed":
        out = [order[i:i + batch_size].tolist() for i in range(0, len(order), batch_size)]
        if len(out) > 1 and len(out[-1]) < 2:
            out.pop()
        return out
    per: List[List[List[int]]] = []
    for code in THESIS_COMMAND_ORDER:
        pos = order[command[order] == code]
        chunks = [pos[i:i + batch_size].tolist() for i in range(0, len(pos), batch_size)]
        per.append([c for c in chunks if len(c) >= 2])
    out = []
    for k in range(max((len(p) for p in per), default=0)):
        out.extend(p[k] for p in per if k < len(p))
    return out or ([order.tolist()] if len(order) else [])
