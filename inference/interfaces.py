"""The drive loop's four parts, as typed interfaces: camera, policy, route and link.

``DriveLoop`` (inference/drive.py) is written against these and nothing else: whatever is passed in
(the truck's camera and ``VehicleLink``, the simulator's in-process camera, ``DryRunLink``, a test's fakes)
has every member listed here, so the loop never asks a part what it can do. They are
``typing.Protocol`` classes (structural: a class need not inherit from one to satisfy it; a checker such
as mypy checks it, and the tests build the loop from fakes that implement each one in full).

  FrameSource   newest ``Frame`` (or ``PreparedFrame``) on demand, stall and end-of-source state
  DrivePolicy   the model's metadata and one prediction from a model input
  CommandSource the route's ``Command`` for now
  ControlLink   telemetry in, controls and ground-station values out, release
  MissionSource what the route needs from the autopilot link: its mission, kept current, and engagement
  StepObserver  what each finished step is handed to (run log, recording, ground station, status, live view)

``PrepareHook`` is the preprocessing a camera runs in its capture thread. It is given to the camera when it
is built (``open_camera(..., prepare=...)``); the camera then publishes ``PreparedFrame`` objects, which
carry the model input beside the image. The hook is ``inference.preprocess.Preprocessor``, the same object
the drive loop uses for frames that come without one: one preprocessing path.
"""
from typing import Any, Callable, Dict, List, Optional, Protocol, Tuple

import numpy as np

from firmware_bridge.types import Controls, MissionItem, Telemetry
from inference.metadata import ModelMetadata
from inference.types import Command, CommandCode, Frame, Prediction

PrepareHook = Callable[[np.ndarray], np.ndarray]


class FrameSource(Protocol):
    """A camera as the drive loop sees it (``inference.camera.CameraSource``, ``sitl.mjpeg.SimCamera``)."""

    uri: str  # what was opened, for messages
    ended: bool  # a finite source (file, folder) played to its end
    error: str  # set when the source can never deliver a frame; "" otherwise

    def latest(self) -> Optional[Frame]:
        """The newest frame, None before the first; never older than one already returned."""
        ...

    def wait_frame(self, after_id: int, timeout_s: float) -> Optional[Frame]:
        """The newest frame once its id is above ``after_id``, waiting at most ``timeout_s``; else None."""
        ...

    def stalled(self) -> bool:
        """No new frame for the camera's stall timeout."""
        ...

    def stats(self) -> Dict[str, int]:
        """Counters for the run summary (frames, dropped, reopens, failures)."""
        ...


class DrivePolicy(Protocol):
    """The model (``inference.policy.Policy``)."""

    meta: ModelMetadata

    def predict(self, image: np.ndarray, speed_mps: float, command: CommandCode) -> Prediction:
        """``image``: the model input, (3, H, W) or (T, 3, H, W) for sequence models."""
        ...


class CommandSource(Protocol):
    """The route (``inference.route.RouteFollower``, ``MissionFollower``, ``FixedCommand``)."""

    def command(self, telemetry: Telemetry, now_ns: int) -> Command:
        ...


class ControlLink(Protocol):
    """The autopilot link (``firmware_bridge.link.VehicleLink``, ``inference.drive.DryRunLink``)."""

    def telemetry(self) -> Telemetry:
        """The newest telemetry snapshot (frozen)."""
        ...

    def send_controls(self, controls: Controls) -> Controls:
        """Send ``controls`` where engagement allows, a release otherwise; returns what was sent."""
        ...

    def release(self) -> None:
        """Hand steering and throttle back to the radio now."""
        ...

    def send_named_float(self, name: str, value: float) -> None:
        """One ground-station value (NAMED_VALUE_FLOAT, ``name`` at most 10 characters); best effort."""
        ...

    def statustext(self, text: str, severity: int = 6) -> None:
        """A line for the ground station's messages (STATUSTEXT); best effort."""
        ...

    def engagement(self) -> Tuple[bool, str]:
        """(controls may go out now, why not in words): armed, mode, autonomy switch, link."""
        ...


class MissionSource(Protocol):
    """The autopilot's mission as the route reads it (``firmware_bridge.link.VehicleLink``): downloaded once,
    then watched (a new ``mission_version`` after a ground station changed it or the autopilot restarted;
    ``mission_recheck_pending`` while the link re-reads it), and whether the companion may drive now (the
    route starts where the truck first engages)."""

    @property
    def mission_version(self) -> int:
        ...

    @property
    def mission_recheck_pending(self) -> bool:
        ...

    def download_mission(self, timeout_s: float = 30.0, navigation_only: bool = True,
                         include_home: bool = False) -> List[MissionItem]:
        """The whole mission (home and non-navigation items too, with the keywords) or raise UserError."""
        ...

    def mission_items(self) -> Optional[List[MissionItem]]:
        """The mission as last read (None before the first download)."""
        ...

    def engagement(self) -> Tuple[bool, str]:
        """(the companion may drive now, why not)."""
        ...


class StepObserver(Protocol):
    """Acts on each finished step (inference/observers.py; ``inference.web.LiveView``). Given to the loop at
    construction; runs in the loop's thread, so it keeps slow work for a thread of its own."""

    # True: a failure drops this observer for the rest of the run (a view); False: it fails the step, which
    # sends neutral first (the run log, the recording: a run that cannot be recorded must not go on).
    best_effort: bool

    def on_step(self, step: Any) -> None:
        """``step``: ``inference.observers.StepRecord``."""
        ...

    def close(self) -> None:
        """The loop finished: flush and close what it holds."""
        ...
