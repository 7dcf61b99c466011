"""The camera contract (``drive --check``'s "camera contract" row): the truck's camera against the camera the
model was trained for (``ModelMetadata.camera``, inference/metadata.py).

What matters to the model is where the road lands in its input. Both cameras are treated as the pinhole the
simulator renders (sitl/render.py: square pixels, principal point at the image centre, pitched about the lens)
and a few points on flat ground ahead, plus the horizon, are projected through each camera, its crop and the
resize to the model input; the largest displacement between the two, in model-input pixels, is the verdict.
Every field that differs is named with its difference, whatever the verdict. Pure: no I/O.
"""
import math
from dataclasses import dataclass
from typing import Any, List, Optional, Tuple

# Ground points the model steers by, in metres ahead of the lens and to its right: the lane's centre and
# edges (town lanes are 1.0-1.5 m wide at 1/5 scale) from just ahead of the bonnet to what the turn commands
# look at.
GROUND_POINTS: Tuple[Tuple[float, float], ...] = tuple(
    (d, y) for d in (1.0, 2.0, 4.0, 8.0) for y in (-0.5, 0.0, 0.5))
# Up to this many model-input pixels apart the two cameras are the same to the model: the first convolution
# of every bundled architecture is 5x5 at stride 2 (models/common.py), so a shift of 2 pixels or less moves a
# feature by at most one of its output cells. On the sim camera (tests/deploy/test_camera_contract.py) 1 deg
# of pitch moves the horizon 1.4 px, 1 cm of height the near road 0.7 px, 2 deg of field of view 1.4 px: a
# camera mounted as the config says, to a degree and a centimetre, stays inside.
WARN_PX = 2.0
# Beyond this the model sees another road geometry: 3 first-layer cells, more than a 4 deg pitch error (5.7 px)
# or a 10 deg narrower lens (7.7 px) on the sim camera. Measured in closed loop at the far end only:
# sim_highcam.toml's camera (85 deg, 0.40 m, -22 deg against 100 deg, 0.30 m, -15 deg) moves the horizon
# 19.3 px, and the bundled model drove it 12 of 24 benchmark episodes against 24 of 24 on its own camera, with
# a +0.10 steering bias on FOLLOW (README, fine-tuning on a new camera).
FAIL_PX = 6.0


@dataclass(frozen=True)
class View:
    """A camera as the contract sees it."""

    width: int
    height: int
    hfov_deg: float
    mount_height_m: float
    pitch_deg: float
    crop_top: int
    crop_bottom: int

    @classmethod
    def of(cls, cam: Any) -> "View":
        """From a ``CameraConfig`` or a ``TrainedCamera`` (the same field names)."""
        return cls(int(cam.width), int(cam.height), float(cam.hfov_deg), float(cam.mount_height_m),
                   float(cam.pitch_deg), int(cam.crop_top), int(cam.crop_bottom))

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def project(self, forward_m: float, right_m: float) -> Optional[Tuple[float, float]]:
        """(column, row) in the image of a ground point, or None behind the camera. ``forward_m`` inf = the
        horizon straight ahead."""
        th = math.radians(self.pitch_deg)
        cx, cy = (self.width - 1) / 2.0, (self.height - 1) / 2.0
        if math.isinf(forward_m):
            return cx, cy + self.fx * math.tan(th)
        z = forward_m * math.cos(th) - self.mount_height_m * math.sin(th)
        if z <= 1e-6:
            return None
        down = forward_m * math.sin(th) + self.mount_height_m * math.cos(th)
        return cx + self.fx * right_m / z, cy + self.fx * down / z

    def to_input(self, col: float, row: float, in_w: int, in_h: int) -> Tuple[float, float]:
        """An image position in the model input after the crop and the resize (pixel centres, as cv2.resize)."""
        rows = self.height - self.crop_top - self.crop_bottom
        return ((col + 0.5) * in_w / self.width - 0.5, (row - self.crop_top + 0.5) * in_h / rows - 0.5)


def displacement_px(trained: View, truck: View, in_w: int, in_h: int) -> Tuple[float, str]:
    """(the largest distance, in model-input pixels, between where the two cameras put a ground point the
    trained camera sees, the point that moved most in words)."""
    worst, where = 0.0, "nothing"
    for fwd, right in ((math.inf, 0.0),) + GROUND_POINTS:
        a, b = trained.project(fwd, right), truck.project(fwd, right)
        if a is None:
            continue
        ca, ra = trained.to_input(a[0], a[1], in_w, in_h)
        if not (-0.5 <= ca <= in_w - 0.5 and -0.5 <= ra <= in_h - 0.5):
            continue  # outside what the model was trained to look at
        if b is None:
            return math.inf, "a point %.0f m ahead is behind the truck's camera" % fwd
        cb, rb = truck.to_input(b[0], b[1], in_w, in_h)
        dist = math.hypot(cb - ca, rb - ra)
        if dist > worst:
            worst = dist
            where = "the horizon" if math.isinf(fwd) else "the road %g m ahead%s" % (
                fwd, "" if right == 0 else ", %.1f m %s" % (abs(right), "right" if right > 0 else "left"))
    return worst, where


def differences(trained: View, truck: View) -> List[str]:
    """Each field that differs, with the truck's value and by how much."""
    out = []
    if (trained.width, trained.height) != (truck.width, truck.height):
        out.append("%dx%d (trained %dx%d)" % (truck.width, truck.height, trained.width, trained.height))
    for name, unit, fmt in (("hfov_deg", "deg", "%.1f"), ("mount_height_m", "m", "%.2f"), ("pitch_deg", "deg", "%.1f")):
        a, b = getattr(trained, name), getattr(truck, name)
        if abs(a - b) > 1e-6:
            rel = " (%+.0f %%)" % (100.0 * (b - a) / a) if name == "mount_height_m" and a else ""
            out.append(("%s " + fmt + " %s (trained " + fmt + ", %+" + fmt[1:] + "%s)")
                       % (name.split("_")[0] if name != "mount_height_m" else "height", b, unit, a, b - a, rel))
    # The crop as a share of the frame: the same rows of a frame of another resolution are not a difference.
    for name in ("crop_top", "crop_bottom"):
        a, b = getattr(trained, name) / trained.height, getattr(truck, name) / truck.height
        if abs(a - b) > 0.5 / max(trained.height, truck.height):
            out.append("%s %d of %d rows (trained %d of %d)" % (name, getattr(truck, name), truck.height,
                                                              getattr(trained, name), trained.height))
    return out


def judge(trained: Any, truck: Any, in_w: int, in_h: int) -> Tuple[str, str]:
    """("PASS" | "WARN" | "FAIL", detail) for the truck's camera (``CameraConfig``) against the trained one
    (``TrainedCamera``)."""
    a, b = View.of(trained), View.of(truck)
    diffs = differences(a, b)
    if not diffs:
        return "PASS", "the camera the model was trained for (%s)" % trained.describe()
    px, where = displacement_px(a, b, in_w, in_h)
    status = "FAIL" if px > FAIL_PX else "WARN" if px > WARN_PX else "PASS"
    moved = ("%s lands %.1f px of the %dx%d input away from where the model learned it" % (where, px, in_w, in_h)
             if math.isfinite(px) else where)
    fix = {"FAIL": ": mount the camera as the model was trained (or record this camera and fine-tune: finetune "
                   "--init MODEL on runs recorded with it, docs/hardware.md), then set the vehicle config's [camera] "
                   "to the mount",
           "WARN": ": check the mount and the vehicle config's [camera] against each other",
           "PASS": " (within %.0f px: the same to the model)" % WARN_PX}[status]
    return status, "camera differs from the model's: %s; %s%s" % ("; ".join(diffs), moved, fix)
