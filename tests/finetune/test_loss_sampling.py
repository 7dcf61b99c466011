import numpy as np
import pytest

from finetune.sampling import MAX_TAIL_COPIES, epoch_order, shard, split_by_group, upsample_turns
from inference.errors import UserError

torch = pytest.importorskip("torch")
from finetune.loss import COILTRAINE, THESIS, branch_masked_loss, select_branch  # noqa: E402

pytestmark = pytest.mark.needs_torch


def test_loss_trains_only_the_commanded_branch_and_always_speed():
    branches = torch.zeros(2, 4, 3, requires_grad=True)
    speed_pred = torch.zeros(2, 1, requires_grad=True)
    target = torch.tensor([[0.5, 0.4, 0.0], [-0.5, 0.0, 1.0]])
    out = branch_masked_loss(branches, speed_pred, target, torch.tensor([5.0, 10.0]), torch.tensor([3, 4]),
                             COILTRAINE, speed_norm_mps=10.0)
    out["loss"].backward()
    g = branches.grad.abs().sum(dim=2)  # (B, 4)
    assert g[0].nonzero().flatten().tolist() == [1] and g[1].nonzero().flatten().tolist() == [2]
    assert (speed_pred.grad != 0).all()
    # Per-sample value by hand: 0.95*(0.5*0.5 + 0.45*0.4 + 0) + 0.05*(5/10)
    assert out["per_sample"][0].item() == pytest.approx(0.95 * (0.25 + 0.18) + 0.05 * 0.5)
    assert out["per_sample"][1].item() == pytest.approx(0.95 * (0.25 + 0.05) + 0.05 * 1.0)


def test_thesis_weights_and_steer_mask():
    branches = torch.zeros(1, 4, 3)
    t = torch.tensor([[1.0, 0.0, 0.0]])
    full = branch_masked_loss(branches, torch.zeros(1, 1), t, torch.zeros(1), torch.tensor([2]), THESIS, 10.0)
    assert full["loss"].item() == pytest.approx(0.95 * 0.45)
    masked = branch_masked_loss(branches, torch.zeros(1, 1), t, torch.zeros(1), torch.tensor([2]), THESIS, 10.0,
                                term_mask=torch.tensor([[0.0, 1.0, 1.0, 1.0]]))
    assert masked["loss"].item() == 0.0
    assert select_branch(torch.arange(24.0).view(2, 4, 3), torch.tensor([2, 5])).tolist() == [[0, 1, 2], [21, 22, 23]]


def test_a_steer_only_sample_trains_its_steer_term_alone():
    """--steer-only data: gas, brake and the speed head get no loss from the sample, steer its full share."""
    branches = torch.zeros(2, 4, 3)
    target = torch.tensor([[0.5, 0.4, 0.2], [0.5, 0.4, 0.2]])
    speed = torch.tensor([3.0, 3.0])  # the speed head predicts 0: an error of 3 m/s
    mask = torch.tensor([[1.0, 1.0, 1.0, 1.0], [1.0, 0.0, 0.0, 0.0]])
    out = branch_masked_loss(branches, torch.zeros(2, 1), target, speed, torch.tensor([2, 2]), COILTRAINE, 10.0,
                             term_mask=mask)["per_sample"]
    w = COILTRAINE
    assert out[0].item() == pytest.approx(w.branch * (w.steer * 0.5 + w.gas * 0.4 + w.brake * 0.2) + w.speed * 0.3)
    assert out[1].item() == pytest.approx(w.branch * w.steer * 0.5)
    with pytest.raises(ValueError, match="term_mask"):
        branch_masked_loss(branches, torch.zeros(2, 1), target, speed, torch.tensor([2, 2]), COILTRAINE, 10.0,
                           term_mask=torch.ones(2))


def test_split_is_by_group_never_by_frame():
    group = np.repeat(np.arange(6), 10).astype(np.int32)
    s = split_by_group(group, ["r%d" % i for i in range(6)], 0.3, seed=0)
    assert set(group[s.train]).isdisjoint(set(group[s.val]))
    assert len(s.val) >= 18 and len(s.train) + len(s.val) == 60
    assert split_by_group(group, ["r%d" % i for i in range(6)], 0.3, seed=0).val.tolist() == s.val.tolist()
    with pytest.raises(UserError, match="only one run"):
        split_by_group(np.zeros(50, np.int32), ["r"], 0.2, seed=0)


def test_block_split_of_one_run_keeps_a_gap():
    group = np.zeros(400, np.int32)
    s = split_by_group(group, ["r"], 0.25, seed=3, block_frames=100, gap_frames=5)
    assert len(s.val) == 100 and s.dropped in (5, 10)
    for v in (s.val.min(), s.val.max()):
        near = np.abs(s.train - v)
        assert near.min() > 5


def test_upsample_repeats_last_third_of_turns_bounded():
    cmd = np.array([2] * 60 + [3] * 9 + [2] * 30 + [4] * 30, np.int64)
    group = np.zeros(len(cmd), np.int32)
    pos = upsample_turns(cmd, group)
    extra = pos[len(cmd):]
    left_extra = extra[cmd[extra] == 3]
    assert set(left_extra.tolist()) == {66, 67, 68}  # last third of the 9-frame LEFT segment
    assert len(left_extra) == MAX_TAIL_COPIES * 3
    assert np.count_nonzero(cmd[pos] == 4) == 60  # toward FOLLOW's 90, capped: 30 + 3 copies of its 10-frame tail
    rng = np.random.default_rng(0)
    bal = epoch_order(cmd, group, "sampler", rng)
    counts = np.bincount(cmd[bal], minlength=6)[2:5]  # no STRAIGHT in this data
    assert counts.min() > 0.6 * counts.max()


def test_shard_is_equal_length_and_disjoint():
    order = np.arange(11)
    a, b = shard(order, 0, 2), shard(order, 1, 2)
    assert len(a) == len(b) == 5 and set(a).isdisjoint(b)


def test_loss_weights_by_name_or_explicit():
    import pytest

    from finetune.loss import COILTRAINE, STEER, weights_named
    from inference.errors import UserError

    assert weights_named("steer") == STEER
    w = weights_named("steer=0.6,gas=0.35,brake=0.05")
    assert (w.steer, w.gas, w.brake, w.branch, w.speed) == (0.6, 0.35, 0.05, COILTRAINE.branch, COILTRAINE.speed)
    for bad in ("nonsense", "steer=abc", "wheel=0.3", "gas=-1"):
        with pytest.raises(UserError, match="loss weights"):
            weights_named(bad)
