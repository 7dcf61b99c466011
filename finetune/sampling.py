"""Validation split by run/episode (never by frame) and command balancing for each training epoch.

Neighbouring frames at 10-30 Hz are near-duplicates, so a frame-level split measures memorisation; whole
runs (or CARLA episodes) go to one side. A single long run can be cut into contiguous blocks instead
(``block_frames``), with ``gap_frames`` of train data dropped on each side of a train/val boundary.

Which units are held out is keyed on their names (``unit_key``: a run's folder name), not on the order
they were found in: the units, sorted by name, are drawn in a seeded order, so the same runs and seed give
the same split whatever the order of --data and wherever the data lives. A unit is passed over when taking
it would hold out more than MAX_VAL_SHARE of the frames or leave a command with no training frames;
``check_split`` then checks the loaded frames (an error naming the fix).
"""
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from inference.errors import UserError
from inference.types import CommandCode

log = logging.getLogger(__name__)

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
# A split holding out more than this share of the frames trains on less than it measures on: an error.
MAX_VAL_SHARE = 0.5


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


def unit_key(name: str) -> str:
    """What a unit's place in the split is keyed on: a run's folder name ("run_003": the same on any machine,
    under any --data spelling and whatever the folder above is called; runs of the same name tie and are
    ordered by their full path); a CARLA episode's first and last file names; a block's run name with its
    block number."""
    first, sep, last = name.partition("..")  # CARLA episodes: "FIRST.h5..LAST.h5"
    return Path(first).name + (sep + Path(last).name if sep else "")


def split_units(sizes: Sequence[int], val_fraction: float, seed: int, names: Optional[Sequence[str]] = None,
                commands: Optional[Sequence[Optional[Dict[int, int]]]] = None,
                totals: Optional[Dict[int, int]] = None) -> List[int]:
    """Indices of the units (runs, episodes, blocks) held out: the units sorted by name (``names``, through
    ``unit_key``; None = in index order), drawn in an order seeded by ``seed``, until they hold
    ``val_fraction`` of all frames.
    A unit is passed over when taking it would hold out more than MAX_VAL_SHARE of the frames or, with
    ``commands`` (per unit {code: frames}, None where unknown), leave a command without training frames. At
    least one unit is always left for training; an error names the fix when none can be held out.
    ``totals``: the training frames per command with nothing held out, where ``commands`` count more than a
    unit's own frames (a block's guard frames); default: the sum of ``commands``."""
    if not 0.0 < val_fraction < 1.0:
        raise UserError("--val-fraction %g: use a value in (0, 1), or give --val-data" % val_fraction)
    if len(sizes) < 2:
        n = int(sum(sizes))
        raise UserError("only one run/episode (%d frames): validation must not share a run with training; hold "
                        "out contiguous blocks of it with --split-block %d, or give more runs or --val-data RUN"
                        % (n, block_size_for(n)))
    by_name = list(range(len(sizes))) if names is None else \
        sorted(range(len(sizes)), key=lambda i: (unit_key(str(names[i])), str(names[i]), i))
    order = [by_name[k] for k in np.random.default_rng(seed).permutation(len(sizes))]
    total = float(sum(sizes))
    left = dict(totals) if totals is not None else _command_totals(commands)  # training frames per command
    picked: List[int] = []
    n_val = 0
    for i in order:
        if n_val >= val_fraction * total or len(picked) == len(sizes) - 1:
            break
        if n_val + int(sizes[i]) > MAX_VAL_SHARE * total:
            continue
        unit = commands[i] if commands is not None else None
        if unit is not None and any(n > 0 and left.get(c, 0) <= n for c, n in unit.items()):
            continue
        picked.append(i)
        n_val += int(sizes[i])
        for c, n in (unit or {}).items():
            left[c] = left.get(c, 0) - n
    if not picked:
        raise UserError("no run/episode of the %d can be held out for validation: each holds more than half of the "
                        "%d frames or all of some command's: record more runs, hold out blocks with --split-block "
                        "%d, or give --val-data RUN" % (len(sizes), int(total), block_size_for(int(min(sizes)))))
    return sorted(picked)


def block_size_for(n: int) -> int:
    """A --split-block size for ``n`` frames: about ten blocks, each well above the guard gaps around a
    held-out block, and at least two."""
    return max(1, min(n // 2, max(4 * DEFAULT_GAP_FRAMES, n // 10)))


def _command_totals(commands: Optional[Sequence[Optional[Dict[int, int]]]]) -> Dict[int, int]:
    out: Dict[int, int] = {}
    for unit in commands or ():
        for c, n in (unit or {}).items():
            out[c] = out.get(c, 0) + int(n)
    return out


def check_split(train_per_command: Dict[str, int], val_per_command: Dict[str, int], split_desc: str,
                explicit_val: bool) -> None:
    """A split of the data that leaves a command it validates without training frames, or that holds out
    more than MAX_VAL_SHARE of the frames, is a UserError naming the fix. With --val-data
    (``explicit_val``) the validation runs are the user's choice, not a split: a command they hold that the
    training data lacks is a warning. A command in neither side is a warning too (its branch is not trained)."""
    for name, n_val in val_per_command.items():
        if n_val and not train_per_command.get(name, 0):
            if explicit_val:
                log.warning("no %s frames in --data, %d in --val-data: the %s branch is not trained, only measured",
                            name, n_val, name)
                continue
            raise UserError("the split leaves %s with no training frames (all %d are held out: %s): give more runs "
                            "with %s frames, hold out blocks with --split-block N, or pick the validation runs with "
                            "--val-data" % (name, n_val, split_desc, name))
    n_train, n_val = sum(train_per_command.values()), sum(val_per_command.values())
    if not explicit_val and n_val > MAX_VAL_SHARE * (n_train + n_val):
        raise UserError("the split holds out most of the data (%d of %d frames: %s): lower --val-fraction, give more "
                        "or shorter runs, hold out blocks with --split-block N, or give --val-data RUN"
                        % (n_val, n_train + n_val, split_desc))
    for name, n in train_per_command.items():
        if not n and not val_per_command.get(name, 0):
            log.warning("no %s frames in the data: the %s branch is not trained", name, name)


def takeover_lead_in(t_s: np.ndarray, intervention: np.ndarray, group: np.ndarray, window_s: float,
                     driven: np.ndarray) -> np.ndarray:
    """(N,) bool: the frames the model drove (``driven``) in the ``window_s`` seconds before each takeover
    begins (the first of a run of intervention frames within a group): where it went wrong before anyone
    stepped in. Frames are in recording order within each group; the look back stops at a frame the model
    did not drive (a truck's driving before autonomy engaged is no lead-in), frames without a time get none."""
    out = np.zeros(len(t_s), bool)
    if not window_s > 0 or not intervention.any():
        return out
    begins = intervention.copy()
    begins[1:] &= ~(intervention[:-1] & (group[1:] == group[:-1]))
    for s in np.flatnonzero(begins):
        j = s - 1
        while j >= 0 and group[j] == group[s] and driven[j] and not intervention[j] and t_s[s] - t_s[j] <= window_s:
            out[j] = True
            j -= 1
    return out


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
                   block_frames: Optional[int] = None, gap_frames: int = DEFAULT_GAP_FRAMES,
                   command: Optional[np.ndarray] = None) -> Split:
    """Hold out whole runs/episodes (or blocks of ``block_frames``) until ``val_fraction`` of the frames;
    ``command`` (per frame) keeps every command on the training side (``split_units``)."""
    units = _units(group, groups, block_frames)
    commands = None
    if command is not None:  # what holding out a unit takes from training: a block's guard frames too
        reach = [_with_guards(u[1], group, gap_frames if block_frames else 0) for u in units]
        commands = [{int(c): int(np.count_nonzero(command[r] == int(c))) for c in CommandCode} for r in reach]
    totals = {int(c): int(np.count_nonzero(command == int(c))) for c in CommandCode} if command is not None else None
    val_units = split_units([len(u[1]) for u in units], val_fraction, seed, [u[0] for u in units], commands, totals)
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


def _with_guards(idx: np.ndarray, group: np.ndarray, gap: int) -> np.ndarray:
    """A block's frame indices and the ``gap`` frames of its group on either side (its guard frames)."""
    if not gap or not len(idx):
        return idx
    same = np.flatnonzero(group == group[idx[0]])
    lo, hi = np.searchsorted(same, idx[0]), np.searchsorted(same, idx[-1])
    return same[max(0, lo - gap):hi + 1 + gap]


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
