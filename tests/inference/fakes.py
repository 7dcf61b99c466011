"""Fakes for the drive-loop tests: a clock, a camera, a link. No hardware, no threads."""
from typing import Callable, List, Optional

import numpy as np

from firmware_bridge.config import ChannelConfig
from firmware_bridge.pwm import value_to_pwm
from firmware_bridge.types import NEUTRAL, Controls, Telemetry
from inference.types import Frame, PreparedFrame


class FakeClock:
    def __init__(self, t_ns: int = 1_000_000_000) -> None:
        self.t = t_ns

    def __call__(self) -> int:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += int(s * 1e9)

    def advance(self, s: float) -> None:
        self.t += int(s * 1e9)


class StillCamera:
    """A FrameSource (inference/interfaces.py) whose one frame the test sets through ``n`` (frame id and grey
    level) and ``t`` (its time stamp); every call returns it. For the live-view tests, which step the loop by hand."""

    uri, ended, error = "test", False, ""

    def __init__(self) -> None:
        self.n = 0
        self.t = 0

    def latest(self) -> Frame:
        return Frame(np.full((240, 320, 3), self.n % 255, np.uint8), self.t, self.n)

    def wait_frame(self, after_id, timeout_s) -> Frame:
        return self.latest()

    def stalled(self) -> bool:
        return False

    def stats(self) -> dict:
        return {"frames": self.n}


class FakeCamera:
    """Each ``latest()`` is a new frame (unless ``stall``) whose brightness ``level_fn(i)`` gives (0..1).
    Implements ``inference.interfaces.FrameSource`` in full, like every camera the drive loop is given.
    ``prepare``: the capture hook, run on each new frame (a ``PreparedFrame``), as ``CameraSource`` does."""

    uri = "fake"
    ended = False
    error = ""

    def __init__(self, clock: FakeClock, level_fn, age_s: float = 0.005, shape=(120, 160, 3),
                 prepare: Optional[Callable[[np.ndarray], np.ndarray]] = None) -> None:
        self.clock = clock
        self.prepare = prepare
        self.level_fn = level_fn
        self.age_s = age_s
        self.shape = shape
        self.i = -1
        self.stall = False
        self._frame: Optional[Frame] = None
        self.levels: List[float] = []

    def latest(self) -> Optional[Frame]:
        if not self.stall:
            self.i += 1
            grey = int(round(float(self.level_fn(self.i)) * 255))
            self.levels.append(grey / 255.0)  # the level the model really sees
            img = np.full(self.shape, grey, np.uint8)
            t = self.clock() - int(self.age_s * 1e9)
            if self.prepare is None:
                self._frame = Frame(image=img, t_mono_ns=t, frame_id=self.i)
            else:
                self._frame = PreparedFrame(image=img, t_mono_ns=t, frame_id=self.i, model_input=self.prepare(img),
                                            prepare_s=0.0005)
        return self._frame

    def wait_frame(self, after_id: int, timeout_s: float) -> Optional[Frame]:
        f = self.latest()
        return f if f is not None and f.frame_id > after_id else None

    def stalled(self) -> bool:
        return self.stall

    def stats(self):
        return {"frames": self.i + 1}


class FakeLink:
    """Engaged only while ``allowed``; records what was sent and the PWM it would put on the wire."""

    def __init__(self, clock: FakeClock, channels: ChannelConfig = ChannelConfig(), speed_mps: float = 1.0) -> None:
        self.clock = clock
        self.channels = channels
        self.speed_mps = speed_mps
        self.allowed = True
        self.rc_pwm = ()
        self.events: List[str] = []
        self.sent: List[Controls] = []
        self.pwm: List[Optional[tuple]] = []  # (steer_pwm, throttle_pwm) or None = released
        self.named: List[tuple] = []
        self.texts: List[str] = []
        self.refusal = "autonomy switch off (ch7 1000 us)"
        self.fix = False

    def telemetry(self) -> Telemetry:
        now = self.clock()
        extra = dict(fix_type=3, lat_deg=47.0, lon_deg=8.0, position_t_ns=now) if self.fix else {}
        return Telemetry(t_mono_ns=now, link_alive=True, heartbeat_t_ns=now, armed=True, mode="MANUAL",
                         ground_speed_mps=self.speed_mps, velocity_t_ns=now, course_deg=90.0,
                         rc_channels_pwm=tuple(self.rc_pwm), rc_t_ns=now if self.rc_pwm else 0, **extra)

    def send_controls(self, c: Controls) -> Controls:
        self.events.append("send")
        out = c if (c.engaged and self.allowed) else NEUTRAL
        self.sent.append(out)
        self.pwm.append((value_to_pwm(out.steer, self.channels.steering),
                         value_to_pwm(out.throttle, self.channels.throttle)) if out.engaged else None)
        return out

    def release(self) -> None:
        self.events.append("release")

    def send_named_float(self, name: str, value: float) -> None:
        assert len(name) <= 10
        self.named.append((name, value))

    def statustext(self, text: str, severity: int = 6) -> None:
        self.texts.append(text)

    def engagement(self):
        return (True, "engaged") if self.allowed else (False, self.refusal)
