"""--recipe thesis: each of the source thesis's training options and what it does."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
from finetune.augment import RAIN_P, build_augmenter  # noqa: E402
from finetune.loss import COILTRAINE, branch_masked_loss  # noqa: E402
from finetune.sampling import make_batches  # noqa: E402
from finetune.train import FINETUNE, TrainConfig  # noqa: E402
from inference.errors import UserError  # noqa: E402

pytestmark = pytest.mark.needs_torch


def test_thesis_recipe_from_scratch_takes_the_thesis_rate_batch_weights_batching_and_rain():
    c = TrainConfig(data=("d",), out="o", arch="cil", recipe="thesis").resolved()
    assert (c.lr, c.batch_size) == (1e-3, 120)  # thesis 7.2: Adam, initial learning rate 0.001, batch 120
    assert (c.loss_weights, c.batching, c.augment, c.loss) == ("thesis", "command", "thesis", "l1")
    base = TrainConfig(data=("d",), out="o", arch="cil").resolved()
    assert (base.lr, base.loss_weights, base.batching, base.augment, base.loss) == \
        (2e-4, "coiltraine", "mixed", "default", "l1")  # the defaults are not changed by the preset


def test_thesis_recipe_trains_supercam_with_mse_and_cil_with_l1():
    assert TrainConfig(data=("d",), out="o", arch="supercam3d", recipe="thesis").resolved().loss == "mse"
    assert TrainConfig(data=("d",), out="o", arch="supercam_lstm", recipe="thesis").resolved().loss == "mse"
    # --init: the architecture is known only once the model is loaded; train() passes it in.
    assert TrainConfig(data=("d",), out="o", init="m.onnx", recipe="thesis").resolved("supercam_lstm_attn").loss == "mse"
    assert TrainConfig(data=("d",), out="o", arch="supercam3d").resolved().loss == "l1"


def test_explicit_options_override_the_recipe_and_fine_tuning_keeps_its_rate():
    c = TrainConfig(data=("d",), out="o", arch="supercam3d", recipe="thesis", lr=3e-4, loss="l1", batching="mixed",
                    loss_weights="steer", augment="none").resolved()
    assert (c.lr, c.loss, c.batching, c.loss_weights, c.augment) == (3e-4, "l1", "mixed", "steer", "none")
    ft = TrainConfig(data=("d",), out="o", init="m.onnx", recipe="thesis").resolved()
    assert (ft.lr, ft.batch_size) == (FINETUNE["lr"], FINETUNE["batch_size"])
    with pytest.raises(UserError, match="unknown --recipe"):
        TrainConfig(data=("d",), out="o", arch="cil", recipe="carla").resolved()


def test_mse_squares_the_branch_and_speed_errors():
    branches = torch.zeros(2, 4, 3)
    branches[:, 1, 0] = 0.5  # LEFT branch steers 0.5
    controls = torch.tensor([[0.1, 0.0, 0.0], [-0.3, 0.0, 0.0]])
    cmd = torch.tensor([3, 3])
    speed_pred, speed = torch.tensor([[2.0], [1.0]]), torch.tensor([1.0, 1.0])
    w = COILTRAINE
    l1 = branch_masked_loss(branches, speed_pred, controls, speed, cmd, w, 10.0)["per_sample"]
    l2 = branch_masked_loss(branches, speed_pred, controls, speed, cmd, w, 10.0, kind="mse")["per_sample"]
    steer_err = torch.tensor([0.4, 0.8])
    speed_err = torch.tensor([0.1, 0.0])  # |2 - 1| / 10 in normalised units
    assert torch.allclose(l1, w.branch * w.steer * steer_err + w.speed * speed_err)
    assert torch.allclose(l2, w.branch * w.steer * steer_err ** 2 + w.speed * speed_err ** 2)
    # The large error weighs more under MSE, relative to the small one.
    assert float(l2[1] / l2[0]) > float(l1[1] / l1[0])
    with pytest.raises(UserError, match="unknown loss"):
        branch_masked_loss(branches, speed_pred, controls, speed, cmd, w, 10.0, kind="huber")


def test_command_batching_gives_one_command_per_batch_in_the_thesis_order():
    rng = np.random.default_rng(0)
    command = np.array([2] * 50 + [3] * 20 + [4] * 12 + [5] * 10)
    order = rng.permutation(len(command))
    batches = make_batches(order, command, 8, "command")
    assert all(len(set(command[b])) == 1 for b in batches)
    assert sorted(p for b in batches for p in b) == list(range(len(command)))  # every frame once (none are singles)
    firsts = [int(command[b[0]]) for b in batches[:4]]
    assert firsts == [3, 4, 2, 5]  # LEFT, RIGHT, FOLLOW, STRAIGHT (thesis 5.5), then again while batches remain
    # mixed batching: slices of the epoch order, commands mixed.
    mixed = make_batches(order, command, 8, "mixed")
    assert [p for b in mixed for p in b] == order.tolist() and any(len(set(command[b])) > 1 for b in mixed)


def test_command_batching_drops_a_lone_frame_batch_norm_cannot_train_on():
    command = np.array([2] * 9 + [3] * 1)
    batches = make_batches(np.arange(10), command, 8, "command")
    assert batches == [list(range(8))]  # FOLLOW's 9th frame and the single LEFT frame make no batch of one


def test_thesis_augmentation_adds_rain():
    import albumentations as A

    aug = build_augmenter("thesis", seed=0)
    rain = [t for t in aug.transforms if isinstance(t, A.RandomRain)]
    assert len(rain) == 1 and rain[0].p == RAIN_P
    assert not any(isinstance(t, A.RandomRain) for t in build_augmenter("default", seed=0).transforms)
    dark = np.full((88, 200, 3), 30, np.uint8)
    only_rain = A.Compose([A.RandomRain(**{k: getattr(rain[0], k) for k in ("slant_range", "drop_length",
                                                                              "drop_width", "drop_color",
                                                                              "blur_value", "rain_type")},
                                        brightness_coefficient=1.0, p=1.0)], seed=0)
    wet = only_rain(image=dark)["image"]
    assert wet.shape == dark.shape and int(wet.max()) > 60  # streaks of the drop colour on the dark frame
