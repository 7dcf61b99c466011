"""Contract types owned by the runtime: camera frames, high-level commands, policy predictions.

Command codes are CARLA's so CARLA data and models carry over: FOLLOW=2, LEFT=3, RIGHT=4,
STRAIGHT=5, and branch index = code - 2 (written into every exported model's metadata).
"""
import enum
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from firmware_bridge.errors import UserError


class CommandCode(enum.IntEnum):
    FOLLOW = 2
    LEFT = 3
    RIGHT = 4
    STRAIGHT = 5

    @property
    def branch(self) -> int:
        return int(self) - 2

    @classmethod
    def parse(cls, value) -> "CommandCode":
        """From a code (2..5, int or digit string) or a name (case-insensitive); UserError otherwise."""
        if isinstance(value, CommandCode):
            return value
        text = str(value).strip()
        try:
            if text.lstrip("+-").isdigit():
                return cls(int(text))
            return cls[text.upper()]
        except (KeyError, ValueError):
            names = ", ".join("%s=%d" % (c.name, c.value) for c in cls)
            raise UserError("unknown command %r: use one of %s" % (value, names)) from None


BRANCH_OF_COMMAND = {int(c): c.branch for c in CommandCode}


@dataclass(frozen=True, eq=False)
class Frame:
    """One camera image, BGR uint8 HxWx3 as OpenCV delivers it."""

    image: np.ndarray = field(repr=False)
    t_mono_ns: int  # capture time on this machine's monotonic clock
    frame_id: int
    # When the source stamps frames itself (the simulator's render time, a camera's hardware
    # timestamp), that stamp on this machine's monotonic clock; 0 = unknown.
    t_source_ns: int = 0
    # The encoded bytes the image was decoded from (a JPEG from an MJPEG stream), None for a raw source: the
    # recording keeps them as they are, so a replay decodes exactly the pixels the model saw.
    encoded: Optional[bytes] = field(default=None, repr=False)


@dataclass(frozen=True, eq=False)
class PreparedFrame(Frame):
    """A frame whose model input was made in the camera's capture thread (the camera's ``prepare`` hook,
    inference/interfaces.py): everything a ``Frame`` is, plus that input and what making it cost."""

    # Always given: the default is there only because Frame's last fields have one (no kw_only on Python 3.8).
    model_input: np.ndarray = field(default=None, repr=False)  # type: ignore[arg-type]
    prepare_s: float = 0.0


@dataclass(frozen=True)
class Command:
    """The route's high-level command for this step."""

    code: CommandCode = CommandCode.FOLLOW
    t_mono_ns: int = 0
    distance_to_turn_m: float = float("inf")  # to the next waypoint where the route turns
    # The route wants the truck stopped (goal reached, GPS lost too long, too far off route).
    stop: bool = False
    goal_reached: bool = False
    reason: str = ""  # why stop is set, for the log and the ground station
    valid: bool = True


@dataclass(frozen=True)
class Prediction:
    """The policy's raw output for one step (before post-processing)."""

    steer: float = 0.0  # [-1, 1], +1 = full right
    gas: float = 0.0  # [0, 1]
    brake: float = 0.0  # [0, 1]
    speed_pred_mps: float = 0.0  # speed head: the speed the scene calls for
    branch: int = 0  # branch that produced steer/gas/brake (= command - 2)
    t_mono_ns: int = 0
    inference_s: float = 0.0
    # Every branch's (steer, gas, brake), shape (4, 3), branch index = code - 2, where the model has the
    # ``branches`` output its metadata describes (all exported models do); None otherwise. Read-only use:
    # what LEFT would have done while FOLLOW drives (the live view).
    branches: Optional[np.ndarray] = field(default=None, repr=False, compare=False)
