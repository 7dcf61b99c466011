"""The training command line's choices and defaults, importable without torch: ``finetune --help`` (and
``finetune import`` / ``label``) work where the train extra is not installed, e.g. the on-vehicle Python 3.8
venv. ``finetune.train`` takes them from here. ``require_train_extra`` turns a missing torch into one line."""
import importlib.util

from inference.errors import UserError

FREEZE_MODES = ("none", "convs", "perception", "perception+speed", "heads")
PERTURBED_MODES = ("keep", "drop-steer", "drop")
PRECISIONS = ("auto", "fp32", "bf16")

# Defaults, scratch vs fine-tuning. coiltraine trains CIL with Adam at 2e-4, batch 120 (the thesis used
# batch 120 too); fine-tuning a trained model on a few hundred frames uses a quarter of that rate, smaller
# batches (700 frames at 120 are only 6 steps an epoch) and "a few more epochs" (thesis 8.2).
SCRATCH = {"lr": 2e-4, "batch_size": 120, "epochs": 30}
FINETUNE = {"lr": 5e-5, "batch_size": 32, "epochs": 10}
RECIPES = ("coiltraine", "thesis")

# On-policy data (docs/finetuning.md): frames where a human (in the simulator, the expert) took over from the
# model, and the TAKEOVER_WINDOW_S seconds before each takeover, weigh INTERVENTION_WEIGHT in the loss.
# 3: in a simulator round measured here (sitl collect --policy with the bundled model on sim_highcam, 4
# episodes, 4,146 frames, 6 takeovers) those frames are 11% of the data, and 3 gives them about a quarter of
# the loss: more pull than the driving around them, without letting a few seconds of driving set the model
# (IWR, Mandlekar et al. 2020, balances the two halves; HG-DAgger, Kelly et al. 2019, trains on them alone).
INTERVENTION_WEIGHT = 3.0
# 2 s: the drift a takeover corrects builds up before it, and a person needs about a second to react (a
# judgement, not tuned; that round's takeovers themselves lasted 1.5-2 s, 30-40 frames at 20 fps).
TAKEOVER_WINDOW_S = 2.0

# The modules of the train extra (pyproject.toml [project.optional-dependencies] train, plus torch, which the
# Makefile installs first): a command that needs one of them says how to install them instead of a traceback.
TRAIN_MODULES = ("torch", "onnx", "onnxscript", "h5py", "albumentations", "matplotlib", "tqdm")
TRAIN_EXTRA_HINT = "make setup, or pip install torch==2.13.0 and then pip install -e '.[train]'"


def require_train_extra(what: str) -> None:
    """A one-line UserError naming the install when a module of the train extra is missing; ``what`` is the
    command that needs it."""
    missing = [m for m in TRAIN_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        raise UserError("%s needs PyTorch and the train extra (missing here: %s): %s"
                        % (what, ", ".join(missing), TRAIN_EXTRA_HINT))
