"""The fault matrix's rig: the real drive loop (DriveLoop, VehicleLink with its receive thread on a real
UDP socket, a real camera source with its capture thread, the ONNX probe policy) against
``FaultEndpoint``, in real time. ``DriveRig`` runs the loop in a thread until ``close()``."""
import json
import os
import threading
import time
from pathlib import Path
from typing import List, Optional

import numpy as np
from fault_endpoint import FaultEndpoint

from firmware_bridge.link import VehicleLink
from firmware_bridge.transport import open_transport
from inference.camera import CameraSource, open_camera
from inference.config import load_vehicle_config
from inference.drive import DriveLoop, FixedCommand, capture_preprocessor
from inference.policy import Policy

DATA = Path(__file__).resolve().parent.parent / "data"
MODEL = DATA / "probe_cil.onnx"
RATE_HZ = 20.0
BASE_SET = ["loop.rate_hz=%g" % RATE_HZ, 'policy.providers=["CPUExecutionProvider"]', "policy.warmup_runs=1",
            "policy.intra_op_threads=1"]
# The bounds every row asserts (issue 17, "Keep them closed").
REACT_S = 0.5  # release or neutral after the fault
RECOVER_S = 1.0  # engaged again after the fault clears


class SyntheticCamera(CameraSource):
    """A live source (capture thread, stall detection, reopen) that makes grey frames at ``fps``."""

    def __init__(self, cfg, prepare=None) -> None:
        super().__init__("synthetic", cfg, prepare=prepare)
        self._img = np.full((120, 160, 3), 128, np.uint8)

    def _open(self) -> None:
        pass

    def _read(self):
        time.sleep(1.0 / self.cfg.fps)
        return self._img, 0

    def _release(self) -> None:
        pass


class DriveRig:
    def __init__(self, overrides: List[str] = (), camera_url: Optional[str] = None, route=None,
                 endpoint_kw: Optional[dict] = None) -> None:
        self.cfg = load_vehicle_config("sim", BASE_SET + list(overrides))
        self.transport = open_transport("udp:127.0.0.1:0")
        self.ep = FaultEndpoint(self.transport.local_address[1], **(endpoint_kw or {}))
        self.link = VehicleLink(self.cfg.link, self.cfg.channels, transport=self.transport)
        self.link.start()
        self.link.connect(5.0)
        self.policy = Policy(MODEL, self.cfg.policy)
        self.policy.warmup()
        prepare = capture_preprocessor(self.policy, self.cfg)
        self.camera = (open_camera(camera_url, self.cfg.camera, prepare=prepare) if camera_url
                       else SyntheticCamera(self.cfg.camera, prepare))
        self.camera.start()
        self.route = route(self.link, self.cfg) if callable(route) else FixedCommand("FOLLOW")
        self.loop = DriveLoop(self.camera, self.policy, self.route, self.link, config=self.cfg,
                              status=lambda line: None)
        self.error: Optional[BaseException] = None
        self.released_steps: List[tuple] = []  # (monotonic time, reason) of each step that did not drive
        step = self.loop.step

        def recording_step():
            r = step()
            if not r.sent.engaged:
                self.released_steps.append((time.monotonic(), r.reason or str(self.link.engagement())))
            return r

        self.loop.step = recording_step
        self._thread = threading.Thread(target=self._run, name="drive-loop", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self.loop.run(duration_s=120.0)
        except BaseException as exc:  # noqa: BLE001 - the test reports it
            self.error = exc

    def wait_engaged(self, timeout_s: float = 5.0) -> float:
        """Monotonic time of the first engaged override the autopilot received (fails the test otherwise)."""
        t0 = time.monotonic() - 60
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for o in self.ep.since(t0):
                if o.engaged:
                    return o.t
            time.sleep(0.02)
        raise AssertionError("drive never engaged: %s" % (self.link.engagement(),))

    def settle(self, s: float) -> None:
        time.sleep(s)
        assert self.error is None, self.error

    def close(self) -> None:
        self.loop.stop("test over")
        self._thread.join(5.0)
        self.camera.close()
        self.link.close()
        self.ep.close()


def record(row: str, **times) -> None:
    """With BRANCHPILOT_FAULTS_REPORT=FILE, append one row's measured times to FILE as a JSON line."""
    path = os.environ.get("BRANCHPILOT_FAULTS_REPORT")
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(dict(row=row, **{k: (round(v, 3) if isinstance(v, float) else v)
                                                 for k, v in times.items()})) + "\n")
