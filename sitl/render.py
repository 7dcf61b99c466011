"""Pinhole camera renderer of a simulated town from the vehicle pose (>= 200 frames/s at 320x240, one core).

Role: what the truck's front camera would see. The world is flat: a top-down ground texture of the town
(grass, kerbs, asphalt, lane markings, puddles, baked shadows; one per weather, built once and cached)
plus a sky gradient, a distant hill line that turns with the yaw, simple roadside objects (trees,
street-light poles, buildings as vertical prisms), the truck's own bonnet at the bottom, haze and rain.

Cost: the ray through every pixel is intersected with the ground plane once, at construction
(camera-frame forward/left metres per pixel). A frame is then one 2x3 affine ``cv2.transform`` of those
metres into texture coordinates for the current pose and ``cv2.remap`` from a texture pyramid (rows
whose ground footprint covers 2^k texels sample level k, so distant dashes do not alias), a fixed
sky/bonnet composite and a few ``fillConvexPoly`` for the objects in view. ``bench/bench_sitl_render.py``
measures it.

Camera frame: the camera sits ``forward_m`` ahead of the vehicle's reference point (the rear axle of
``sitl/vehicle.py``), ``height_m`` above the ground, pitched ``pitch_deg`` (negative = down), horizontal
field of view ``hfov_deg``, square pixels.
"""
import math
import zlib
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from sitl.weather import Weather
from sitl.world import Town

# Ground texture resolution: 4 cm texels keep the 8 cm centre line 2 texels wide; town1 is then
# 3200 x 2300 texels (22 MB per weather).
TEXEL_M = 0.04
PYRAMID_LEVELS = 5  # level 4 = 64 cm texels: the footprint of a pixel row ~35 m ahead
FAR_M = 60.0  # ground drawn up to here; beyond, the hill line and the horizon haze
# Marking sizes: 1/5 of the usual 0.12-0.15 m line, 3 m dash, 6 m gap, rounded up to stay visible.
CENTRE_LINE_M = 0.08
EDGE_LINE_M = 0.05
DASH_M = 0.6
GAP_M = 0.9
HAZE_REF_M = 40.0  # Weather.haze is the horizon-colour fraction at this distance


@dataclass(frozen=True)
class CameraParams:
    """The simulated front camera. Defaults = deploy/vehicles/sim.toml's [camera] section.

    They are CARLA's CoRL 2017 camera (1.4 m high, 15 deg down, 100 deg FOV on a car) scaled to the
    1/5 truck: 0.3 m high, same angles, so CARLA-trained models see the same geometry.
    """

    width: int = 320
    height: int = 240
    hfov_deg: float = 100.0
    height_m: float = 0.30
    pitch_deg: float = -15.0
    forward_m: float = 0.40  # ahead of the rear axle: behind the X-Maxx's front bumper (wheelbase 0.49 m)

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def horizon_row(self) -> float:
        """Image row of the horizon (above the centre when pitched down)."""
        return (self.height - 1) / 2.0 + self.fx * math.tan(math.radians(self.pitch_deg))

    @classmethod
    def from_config(cls, cam) -> "CameraParams":
        """From an ``inference.config.CameraConfig`` (its mounting fields when it has them)."""
        kw = {"width": int(cam.width), "height": int(cam.height)}
        for ours, theirs in (("hfov_deg", "hfov_deg"), ("height_m", "mount_height_m"), ("pitch_deg", "pitch_deg"),
                             ("forward_m", "mount_forward_m")):
            if hasattr(cam, theirs):
                kw[ours] = float(getattr(cam, theirs))
        return cls(**kw)

    def as_dict(self) -> Dict[str, float]:
        return {"width": self.width, "height": self.height, "hfov_deg": self.hfov_deg, "height_m": self.height_m,
                "pitch_deg": self.pitch_deg, "forward_m": self.forward_m}


# --------------------------------------------------------------------------- ground texture

# Class labels of the ground raster (a town's style picks which it uses: town3 has yellow lines, striped kerbs).
GRASS, KERB, ASPHALT, MARKING, MARKING_YELLOW, KERB_RED = 0, 1, 2, 3, 4, 5
KERB_STRIPE_M = 0.3  # red-and-white kerb blocks (1/5 of a 1.5 m block)
DOUBLE_LINE_GAP_M = 0.05  # between the two lines of a double solid centre line

STYLE_KEYS = {"centre_line": ("dashed", "double_solid", "none"), "centre_colour": ("white", "yellow"),
              "edge_lines": (True, False), "kerb": ("plain", "striped"),
              "objects": ("avenue", "industrial", "mixed")}


def town_style(town: Town) -> Dict:
    """The town's looks (``style`` in its JSON) with town1's defaults; a bad value fails by name."""
    style = {"centre_line": "dashed", "centre_colour": "white", "edge_lines": True, "kerb": "plain",
             "objects": "avenue", "asphalt_scale": (1.0, 1.0, 1.0), "grass_scale": (1.0, 1.0, 1.0),
             "asphalt_noise_scale": 1.0, "dash_m": DASH_M, "gap_m": GAP_M}
    for k, v in dict(getattr(town, "style", {}) or {}).items():
        if k not in style:
            raise ValueError("%s: style key %r: use %s" % (town.where, k, ", ".join(sorted(style))))
        if k in STYLE_KEYS and v not in STYLE_KEYS[k]:
            raise ValueError("%s: style %s=%r: use one of %s" % (town.where, k, v, STYLE_KEYS[k]))
        if k in ("dash_m", "gap_m") and not (isinstance(v, (int, float)) and 0.2 <= v <= 3.0):
            raise ValueError("%s: style %s=%r: give metres, 0.2 .. 3" % (town.where, k, v))
        style[k] = tuple(float(x) for x in v) if k.endswith("_scale") and k != "asphalt_noise_scale" else v
    return style


def _seed(*parts) -> int:
    return zlib.crc32("/".join(str(p) for p in parts).encode())


@dataclass(frozen=True)
class Prism:
    """A vertical prism (box rotated by ``yaw_rad``): a roadside object part."""

    x_m: float
    y_m: float
    half_len_m: float
    half_wid_m: float
    yaw_rad: float
    z0_m: float
    z1_m: float
    bgr: Tuple[int, int, int]

    def corners(self) -> np.ndarray:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        pts = []
        for z in (self.z0_m, self.z1_m):
            for dx, dy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
                lx, ly = dx * self.half_len_m, dy * self.half_wid_m
                pts.append((self.x_m + c * lx - s * ly, self.y_m + s * lx + c * ly, z))
        return np.asarray(pts)  # (8, 3): bottom ring then top ring, counter-clockwise


def roadside_objects(town: Town) -> List[Prism]:
    """Objects beside the roads, placed deterministically per town: trees, street-light poles and houses
    (style ``avenue``, town1/town2) or hedges, bollards and warehouses (``industrial``, town3)."""
    rng = np.random.default_rng(_seed("objects", town.name))
    out: List[Prism] = []
    half_road = town.road_width_m / 2.0 + town.kerb_width_m  # centreline to the kerb's outer edge
    clear = half_road + 0.5

    def free(x, y, r) -> bool:
        if town.road_distance(x, y)[0] < clear + r:
            return False
        return all(math.hypot(x - p[0], y - p[1]) > town.intersection_radius_m + 2.0 + r for p in town.nodes.values())

    placed: List[Tuple[float, float, float]] = []

    def add_if_free(x, y, r) -> bool:
        if not free(x, y, r) or any(math.hypot(x - a, y - b) < r + q for a, b, q in placed):
            return False
        placed.append((x, y, r))
        return True

    kind = town_style(town)["objects"]
    if kind == "industrial":
        return _industrial_objects(town, rng, half_road, add_if_free)
    for road in town.roads:
        if kind == "mixed" and rng.random() < 0.5:  # generated towns: each road one kind or the other
            _industrial_road(road, rng, half_road, add_if_free, out)
        else:
            _avenue_road(road, rng, half_road, add_if_free, out)
    return out


def _avenue_road(road, rng, half_road: float, add_if_free, out: List[Prism]) -> None:
    """town1's roadside along one road: trees, street-light poles and houses."""
    pts = road.centre
    h = np.arctan2(*np.gradient(pts, axis=0).T[::-1])
    s = road.s
    for side in (1.0, -1.0):
        # Trees every 6-14 m, 1.2-3.5 m from the kerb: a 1/5 avenue.
        u = float(rng.uniform(2.0, 8.0))
        while u < road.length_m - 2.0:
            i = int(np.searchsorted(s, u))
            off = side * (half_road + rng.uniform(1.2, 3.5))
            x, y = pts[i, 0] - off * math.sin(h[i]), pts[i, 1] + off * math.cos(h[i])
            crown = float(rng.uniform(0.35, 0.7))
            if add_if_free(x, y, crown):
                trunk = float(rng.uniform(0.5, 0.9))
                g = int(rng.integers(70, 120))
                out.append(Prism(x, y, 0.05, 0.05, 0.0, 0.0, trunk, (40, 60, 90)))
                out.append(Prism(x, y, crown, crown, float(rng.uniform(0, math.pi)), trunk,
                                 trunk + crown * rng.uniform(1.6, 2.4), (40, g, 45)))
            u += float(rng.uniform(6.0, 14.0))
        # Street-light poles every 15 m on one side, 0.5 m behind the kerb.
        if side > 0:
            u = 7.5
            while u < road.length_m - 4.0:
                i = int(np.searchsorted(s, u))
                off = half_road + 0.5
                x, y = pts[i, 0] - off * math.sin(h[i]), pts[i, 1] + off * math.cos(h[i])
                if add_if_free(x, y, 0.0):
                    out.append(Prism(x, y, 0.03, 0.03, float(h[i]), 0.0, 1.4, (120, 120, 125)))
                u += 15.0
        # Buildings set back 5-9 m: 1/5 of a 2-4 storey house.
        u = float(rng.uniform(4.0, 10.0))
        while u < road.length_m - 4.0:
            i = int(np.searchsorted(s, u))
            hl, hw = float(rng.uniform(1.2, 2.5)), float(rng.uniform(1.0, 2.0))
            off = side * (half_road + rng.uniform(5.0, 9.0) + hw)
            x, y = pts[i, 0] - off * math.sin(h[i]), pts[i, 1] + off * math.cos(h[i])
            if add_if_free(x, y, math.hypot(hl, hw)):
                shade = rng.integers(110, 200, size=3)
                out.append(Prism(x, y, hl, hw, float(h[i]), 0.0, float(rng.uniform(1.2, 2.6)),
                                 (int(shade[0]), int(shade[1]), int(shade[2]))))
            u += float(rng.uniform(6.0, 12.0))


def _industrial_objects(town: Town, rng, half_road: float, add_if_free) -> List[Prism]:
    """town3's roadside along every road (``_industrial_road``)."""
    out: List[Prism] = []
    for road in town.roads:
        _industrial_road(road, rng, half_road, add_if_free, out)
    return out


def _industrial_road(road, rng, half_road: float, add_if_free, out: List[Prism]) -> None:
    """town3's roadside along one road: clipped hedges 0.8-2 m behind the kerb (long low boxes), white
    bollards with a red top every 4-6 m at the kerb, and warehouses / container stacks (long, flat-roofed,
    blue, grey, orange)."""
    pts = road.centre
    h = np.arctan2(*np.gradient(pts, axis=0).T[::-1])
    s = road.s
    for side in (1.0, -1.0):
        def at(u: float, off: float, s=s, pts=pts, h=h, side=side):  # bound now (ruff B023)
            i = int(np.searchsorted(s, u))
            return pts[i, 0] - side * off * math.sin(h[i]), pts[i, 1] + side * off * math.cos(h[i]), float(h[i])

        u = float(rng.uniform(1.0, 5.0))
        while u < road.length_m - 3.0:  # hedges: 0.6-1.6 m long pieces, gaps between rows
            run = float(rng.uniform(3.0, 9.0))
            off = half_road + float(rng.uniform(1.0, 2.2))
            g = int(rng.integers(55, 95))
            v = u
            while v < min(u + run, road.length_m - 3.0):
                x, y, hh = at(v, off)
                if add_if_free(x, y, 0.35):
                    out.append(Prism(x, y, 0.4, 0.22, hh, 0.0, 0.35, (30, g, 35)))
                v += 0.8
            u += run + float(rng.uniform(3.0, 8.0))
        if side < 0:
            u = 2.5
            while u < road.length_m - 2.5:  # bollards at the kerb
                x, y, hh = at(u, half_road + 0.5)
                if add_if_free(x, y, 0.0):
                    out.append(Prism(x, y, 0.025, 0.025, hh, 0.0, 0.16, (235, 235, 235)))
                    out.append(Prism(x, y, 0.026, 0.026, hh, 0.16, 0.2, (40, 40, 200)))
                u += float(rng.uniform(4.0, 6.0))
        u = float(rng.uniform(3.0, 8.0))
        while u < road.length_m - 4.0:  # warehouses and container stacks, set back 4-7 m
            hl, hw = float(rng.uniform(2.5, 5.0)), float(rng.uniform(1.2, 2.2))
            x, y, hh = at(u, half_road + float(rng.uniform(4.0, 7.0)) + hw)
            if add_if_free(x, y, math.hypot(hl, hw)):
                colour = [(150, 90, 40), (130, 130, 135), (40, 110, 210), (60, 60, 150)][int(rng.integers(0, 4))]
                out.append(Prism(x, y, hl, hw, hh, 0.0, float(rng.uniform(0.6, 1.4)), colour))
            u += float(rng.uniform(8.0, 14.0))


def car_prisms(x_m: float, y_m: float, yaw_rad: float, bgr: Tuple[int, int, int] = (60, 60, 170)) -> List[Prism]:
    """Another vehicle at a pose (its centre): a CARLA car (4.5 x 1.8 x 1.5 m) at 1/5 scale, body and cabin."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    cabin_x, cabin_y = x_m - 0.08 * c, y_m - 0.08 * s  # the cabin sits behind the centre
    return [Prism(x_m, y_m, 0.45, 0.18, yaw_rad, 0.03, 0.17, bgr),
            Prism(cabin_x, cabin_y, 0.22, 0.16, yaw_rad, 0.17, 0.30, (120, 110, 100))]


PERSON_TROUSERS_BGR = (70, 45, 35)  # dark blue jeans
PERSON_SKIN_BGR = (120, 160, 215)


def person_prisms(x_m: float, y_m: float, yaw_rad: float, height_m: float = 1.75,
                  jacket_bgr: Tuple[int, int, int] = (0, 140, 255), walked_m: float = 0.0) -> List[Prism]:
    """A person standing or walking at a pose (facing ``yaw_rad``), full size: two legs (dark trousers) that
    swing with ``walked_m`` (a 0.7 m stride), a torso in a bright jacket (``jacket_bgr``: a colour no car has)
    and a head. Upright, narrow and tall next to a car's low wide body (``car_prisms``)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    hip, shoulder = 0.5 * height_m, 0.82 * height_m
    swing = 0.18 * math.sin(2.0 * math.pi * walked_m / 0.7)  # each foot up to 0.18 m ahead or behind
    out = []
    for side, fwd in ((1.0, swing), (-1.0, -swing)):
        lx, ly = fwd, side * 0.1
        out.append(Prism(x_m + c * lx - s * ly, y_m + s * lx + c * ly, 0.07, 0.07, yaw_rad, 0.0, hip,
                         PERSON_TROUSERS_BGR))
    out.append(Prism(x_m, y_m, 0.12, 0.22, yaw_rad, hip, shoulder, tuple(jacket_bgr)))
    out.append(Prism(x_m, y_m, 0.1, 0.09, yaw_rad, shoulder + 0.03, height_m, PERSON_SKIN_BGR))
    return out


class GroundTexture:
    """The top-down raster of a town in one weather: BGR pyramid plus the class labels."""

    def __init__(self, town: Town, weather: Weather, objects: List[Prism]) -> None:
        style = town_style(town)
        road_w, kerb_w = town.road_width_m, town.kerb_width_m
        disc_r, trim = town.intersection_radius_m, town.intersection_trim_m
        x0, y0, x1, y1 = town.bounds_m
        self.x0, self.y1 = x0, y1
        w = int(math.ceil((x1 - x0) / TEXEL_M))
        h = int(math.ceil((y1 - y0) / TEXEL_M))
        self.labels = np.zeros((h, w), np.uint8)
        shift = 4  # cv2 sub-texel precision: coordinates in 1/16 texel

        def px(pts: np.ndarray) -> np.ndarray:
            uv = np.stack([(pts[:, 0] - x0) / TEXEL_M, (y1 - pts[:, 1]) / TEXEL_M], axis=1)
            return np.round(uv * (1 << shift)).astype(np.int32)

        def width_px(m: float) -> int:
            return max(1, int(round(m / TEXEL_M)))

        def dashes(pts: np.ndarray, s: np.ndarray, on_m: float, off_m: float, cls: int, w_px: int) -> None:
            on = ((s - s[0]) % (on_m + off_m)) < on_m
            starts = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8)])) == 1)
            ends = np.flatnonzero(np.diff(np.concatenate([on.astype(np.int8), [0]])) == -1)
            for a, b in zip(starts, ends):
                if b > a:
                    cv2.polylines(self.labels, [px(pts[a:b + 1])], False, cls, w_px, cv2.LINE_8, shift)

        for cls, extra in ((KERB, kerb_w), (ASPHALT, 0.0)):
            for road in town.roads:
                cv2.polylines(self.labels, [px(road.centre)], False, cls, width_px(road_w + 2 * extra),
                              cv2.LINE_8, shift)
                if cls == KERB and style["kerb"] == "striped":  # red blocks between the white ones, each side
                    hd = np.arctan2(*np.gradient(road.centre, axis=0).T[::-1])
                    normal = np.stack([-np.sin(hd), np.cos(hd)], axis=1)
                    for side in (1.0, -1.0):  # along the kerb's middle; the round caps add a kerb width
                        line = road.centre + side * (road_w + kerb_w) / 2.0 * normal
                        dashes(line, road.s, KERB_STRIPE_M - kerb_w, KERB_STRIPE_M + kerb_w, KERB_RED,
                               width_px(kerb_w))
            for p in town.nodes.values():
                c = px(np.asarray([p]))[0]
                cv2.circle(self.labels, (int(c[0]), int(c[1])), int((disc_r + extra) / TEXEL_M
                                                                    * (1 << shift)), cls, -1, cv2.LINE_8, shift)
        # Lane markings, stopped short of the intersections.
        line_cls = MARKING_YELLOW if style["centre_colour"] == "yellow" else MARKING
        for road in town.roads:
            keep = (road.s > trim + 0.3) & (road.s < road.length_m - trim - 0.3)
            centre = road.centre[keep]
            s = road.s[keep]
            if len(centre) < 2:
                continue
            hd = np.arctan2(*np.gradient(centre, axis=0).T[::-1])
            normal = np.stack([-np.sin(hd), np.cos(hd)], axis=1)
            if getattr(road, "one_way", False):  # two lanes the same way (a roundabout): a white lane divider
                dashes(centre, s, style["dash_m"], style["gap_m"], MARKING, width_px(CENTRE_LINE_M))
            elif style["centre_line"] == "double_solid":
                for side in (1.0, -1.0):
                    line = centre + side * (DOUBLE_LINE_GAP_M + EDGE_LINE_M) / 2.0 * normal
                    cv2.polylines(self.labels, [px(line)], False, line_cls, width_px(EDGE_LINE_M), cv2.LINE_8, shift)
            elif style["centre_line"] == "dashed":
                dashes(centre, s, style["dash_m"], style["gap_m"], line_cls, width_px(CENTRE_LINE_M))
            if style["edge_lines"]:
                for side in (1.0, -1.0):
                    edge = centre + side * (road_w / 2.0 - 0.1) * normal
                    cv2.polylines(self.labels, [px(edge)], False, MARKING, width_px(EDGE_LINE_M), cv2.LINE_8, shift)

        rng = np.random.default_rng(_seed("texture", town.name, weather.name))
        # Colour per class from look-up tables; grain = per-texel noise plus low-frequency blotches
        # (upscaled coarse noise), the same on the three channels (brightness, not hue, varies).
        marking = np.asarray(weather.marking_bgr, np.float32)
        kerb = np.asarray(weather.kerb_bgr, np.float32)
        base = np.array([np.asarray(weather.grass_bgr, np.float32) * np.asarray(style["grass_scale"], np.float32),
                         kerb, np.asarray(weather.asphalt_bgr, np.float32) * np.asarray(style["asphalt_scale"], np.float32),
                         marking, marking * np.array([0.2, 0.75, 0.95], np.float32),  # yellow paint
                         np.array([0.25, 0.25, 0.95], np.float32) * float(kerb.mean())], np.float32)  # red kerb block
        fine_amp = np.array([weather.grass_noise, 4.0, weather.asphalt_noise * float(style["asphalt_noise_scale"]),
                             3.0, 3.0, 4.0], np.float32)
        coarse_amp = fine_amp * np.array([1.5, 0.8, 0.8, 0.8, 0.8, 0.8], np.float32)
        grain = rng.standard_normal((h, w), dtype=np.float32)
        grain *= fine_amp[self.labels]
        coarse = cv2.resize(rng.standard_normal((h // 25 + 2, w // 25 + 2), dtype=np.float32), (w, h),
                            interpolation=cv2.INTER_CUBIC)
        grain += coarse * coarse_amp[self.labels]
        lut = np.zeros((1, 256, 3), np.uint8)
        lut[0, :len(base)] = np.clip(base, 0, 255).astype(np.uint8)
        img = cv2.LUT(cv2.merge([self.labels] * 3), lut).astype(np.float32)  # 10x faster than base[labels]
        img += grain[..., None]
        if weather.wetness > 0:
            self._puddles(img, rng, weather)
        if weather.shadow_strength > 0:
            self._shadows(img, objects, weather)
        tint = np.asarray(weather.tint_bgr, np.float32) * weather.brightness
        img *= tint
        np.clip(img, 0, 255, out=img)
        self.levels = [img.astype(np.uint8)]
        for _ in range(PYRAMID_LEVELS - 1):
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        self.grass_bgr = tuple(int(v) for v in np.clip(base[GRASS] * tint, 0, 255))

    def _puddles(self, img: np.ndarray, rng, weather: Weather) -> None:
        """Wet tarmac: darker, with puddles that mirror the sky's horizon colour; markings fade."""
        h, w = self.labels.shape
        road = (self.labels == ASPHALT) | (self.labels == MARKING) | (self.labels == MARKING_YELLOW)
        mask = np.zeros((h, w), np.uint8)
        n = int(weather.wetness * h * w / 1500)
        cx = rng.integers(0, w, n)
        cy = rng.integers(0, h, n)
        # 8-40 cm puddles (2-10 texels half-axes)
        for x, y, a, b, ang in zip(cx, cy, rng.integers(2, 10, n), rng.integers(1, 5, n), rng.uniform(0, 180, n)):
            cv2.ellipse(mask, (int(x), int(y)), (int(a), int(b)), float(ang), 0, 360, 1, -1)
        puddle = (mask > 0) & road
        sky = np.asarray(weather.sky_horizon_bgr, np.float32)
        img[road] *= 1.0 - 0.25 * weather.wetness
        img[puddle] = img[puddle] * 0.4 + sky * 0.6 * (0.5 + 0.5 * weather.wetness)

    def _shadows(self, img: np.ndarray, objects: List[Prism], weather: Weather) -> None:
        """Hard shadows of the objects, cast away from the sun onto the ground."""
        az = math.radians(weather.sun_azimuth_deg)
        # Sun direction in ENU (from the ground towards the sun), compass azimuth -> east/north.
        sun = np.array([math.sin(az), math.cos(az)])
        reach = 1.0 / math.tan(math.radians(max(weather.sun_elevation_deg, 5.0)))
        mask = np.zeros(self.labels.shape, np.uint8)
        for o in objects:
            c = o.corners()
            base = c[:4, :2] - sun * reach * o.z0_m
            top = c[4:, :2] - sun * reach * o.z1_m
            hull = cv2.convexHull(np.round(np.stack([(np.concatenate([base, top])[:, 0] - self.x0) / TEXEL_M,
                                                     (self.y1 - np.concatenate([base, top])[:, 1]) / TEXEL_M],
                                                    axis=1)).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1)
        img[mask > 0] *= 1.0 - 0.6 * weather.shadow_strength


_TEXTURES: "OrderedDict[Tuple[str, str], Tuple[GroundTexture, List[Prism]]]" = OrderedDict()
# ~40 MB per town and weather (BGR pyramid + labels): a benchmark over 2 towns x 6 weathers keeps the
# last few, not all 12; a Renderer holds on to its own texture regardless.
TEXTURE_CACHE_SIZE = 4


def town_texture(town: Town, weather: Weather) -> Tuple[GroundTexture, List[Prism]]:
    """The cached ground texture and objects of a town in a weather (built on first use, ~1 s)."""
    key = (town.name, weather.name)
    if key in _TEXTURES:
        _TEXTURES.move_to_end(key)
    else:
        objects = roadside_objects(town)
        _TEXTURES[key] = (GroundTexture(town, weather, objects), objects)
        while len(_TEXTURES) > TEXTURE_CACHE_SIZE:
            _TEXTURES.popitem(last=False)
    return _TEXTURES[key]


# --------------------------------------------------------------------------- the renderer

class Renderer:
    """``render(x_m, y_m, yaw_rad)`` -> the camera image (BGR uint8, height x width x 3)."""

    def __init__(self, town: Town, weather: Weather, camera: Optional[CameraParams] = None) -> None:
        self.town, self.weather = town, weather
        self.cam = cam = camera or CameraParams()
        self.texture, objects = town_texture(town, weather)
        W, H = cam.width, cam.height
        self.fx = fx = cam.fx
        self.cx, self.cy = (W - 1) / 2.0, (H - 1) / 2.0
        th = math.radians(cam.pitch_deg)
        self._cos_p, self._sin_p = math.cos(th), math.sin(th)
        # Ray of every pixel: camera (x right, y down, z forward) -> vehicle (forward, left, up).
        xs = (np.arange(W, dtype=np.float64) - self.cx) / fx
        ys = (np.arange(H, dtype=np.float64) - self.cy) / fx
        xc, yc = np.meshgrid(xs, ys)
        f = self._cos_p + yc * self._sin_p
        u = self._sin_p - yc * self._cos_p
        l_ = -xc
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(u < -1e-6, -cam.height_m / u, np.inf)
        gf, gl = f * t, l_ * t
        dist = np.hypot(gf, gl)
        ground = np.isfinite(dist) & (dist < FAR_M)
        rows = np.flatnonzero(ground.any(axis=1))
        self._row0 = int(rows[0]) if len(rows) else H  # first row with any ground
        r0 = self._row0
        self._fl = np.ascontiguousarray(np.stack([np.where(ground, gf, 0.0), np.where(ground, gl, 0.0)],
                                                 axis=-1)[r0:].astype(np.float32))
        self._ground = ground[r0:]
        # Pyramid level per row band from the ground footprint of one pixel (texels, along the range).
        foot = np.abs(np.gradient(np.where(ground, gf, np.nan), axis=0)) / TEXEL_M
        foot_row = np.where(ground[r0:], np.nan_to_num(foot[r0:], nan=np.inf), np.inf).min(axis=1)
        level = np.clip(np.floor(np.log2(np.maximum(np.where(np.isfinite(foot_row), foot_row, 64.0), 1.0))), 0,
                        PYRAMID_LEVELS - 1).astype(int)
        self._bands: List[Tuple[int, int, int]] = []  # (row_from, row_to, level) within the ground block
        start = 0
        for i in range(1, len(level) + 1):
            if i == len(level) or level[i] != level[start]:
                self._bands.append((start, i, int(level[start])))
                start = i
        self._build_static(ground, dist, objects)

    # ------------------------------------------------------------------ fixed layers

    def _build_static(self, ground: np.ndarray, dist: np.ndarray, objects: List[Prism]) -> None:
        cam, wx = self.cam, self.weather
        W, H = cam.width, cam.height
        tint = np.asarray(wx.tint_bgr) * wx.brightness
        horizon = self.cy + self.fx * math.tan(math.radians(cam.pitch_deg))
        # Sky: gradient from the zenith colour to the horizon colour.
        rows = np.arange(H, dtype=np.float64)[:, None]
        a = np.clip((rows - (horizon - 0.8 * H)) / (0.8 * H), 0.0, 1.0)
        sky = (1 - a) * np.asarray(wx.sky_top_bgr) + a * np.asarray(wx.sky_horizon_bgr)
        self._background = np.clip(np.repeat(sky[:, None, :], W, axis=1) * tint, 0, 255).astype(np.uint8)
        # Distant hills: a 360 deg silhouette indexed by azimuth, drawn just above the horizon.
        rng = np.random.default_rng(_seed("hills", self.town.name))
        n = 2048
        prof = np.zeros(n)
        for k, amp in ((2, 0.5), (5, 0.3), (11, 0.15), (23, 0.08)):
            prof += amp * np.sin(2 * np.pi * k * np.arange(n) / n + rng.uniform(0, 2 * np.pi))
        prof = 0.03 + 0.02 * (prof - prof.min()) / (np.ptp(prof) + 1e-9)  # 1.7-2.9 deg above the horizon
        self._hill_cols_per_rad = n / (2 * math.pi)
        az = np.arctan2(-(np.arange(W) - self.cx), self.fx)  # azimuth of each column, + = left
        self._hill_az_cols = np.round(az * self._hill_cols_per_rad).astype(np.int64)
        top = int(max(0, math.floor(horizon - self.fx * 0.06)))
        bot = int(min(H, math.ceil(horizon + 1)))
        self._hill_rows = (top, max(top, bot))
        band_rows = np.arange(top, max(top, bot), dtype=np.float64)[:, None]
        elev = (horizon - band_rows) / self.fx  # tan(elevation) of each row
        self._hill_mask = elev < prof[None, :]  # (rows, n)
        hill = np.clip(np.asarray(wx.grass_bgr) * 0.6 * tint * (1 - wx.haze) + np.asarray(wx.sky_horizon_bgr)
                       * tint * wx.haze, 0, 255)
        self._hill_bgr = hill.astype(np.uint8)
        # Haze over the ground: out = ground * (1 - w) + horizon * w, w growing with distance squared.
        w = np.clip(wx.haze * (np.where(ground, dist, FAR_M) / HAZE_REF_M) ** 2, 0.0, 1.0)[self._row0:]
        self._keep = np.repeat(np.round((1 - w) * 255)[..., None], 3, axis=2).astype(np.uint8)
        self._haze_add = np.clip(w[..., None] * np.asarray(wx.sky_horizon_bgr) * tint, 0, 255).astype(np.uint8)
        # Rows of the ground block that need haze (weight above 1/255) or a sky/ground mask (partly ground).
        self._haze_rows = int(np.flatnonzero((w > 1.0 / 255).any(axis=1)).max() + 1) if (w > 1.0 / 255).any() else 0
        full = np.flatnonzero(self._ground.all(axis=1))
        self._partial_rows = int(full[0]) if len(full) else len(self._ground)
        self._ground3 = np.repeat(self._ground[..., None], 3, axis=2)
        # Bonnet: the truck's front, a box up to 0.14 m ahead of the camera and 0.14 m high: it fills the
        # bottom ~30 rows, which the vehicle config's crop_bottom cuts.
        self._bonnet = np.zeros((H, W), np.uint8)
        body = []
        for fwd in (0.01, 0.14):
            for lat in (-0.3, 0.3):
                for up in (0.0, 0.14):
                    body.append(self._project_vehicle(fwd, lat, up - cam.height_m))
        pts = np.array([p for p in body if p is not None], np.float32)
        if len(pts) >= 3:
            cv2.fillConvexPoly(self._bonnet, cv2.convexHull(np.round(pts).astype(np.int32)), 1)
        self._bonnet_rows = np.flatnonzero(self._bonnet.any(axis=1))
        bonnet_bgr = np.clip(np.array([40, 40, 160]) * tint, 0, 255).astype(np.uint8)  # red X-Maxx body
        self._bonnet_img = np.empty((H, W, 3), np.uint8)
        self._bonnet_img[:] = bonnet_bgr
        self._bonnet3 = np.repeat(self._bonnet[..., None] > 0, 3, axis=2)
        # Rain: four pre-drawn streak layers, cycled with time.
        self._rain: List[np.ndarray] = []
        if wx.rain > 0:
            rrng = np.random.default_rng(_seed("rain", wx.name))
            for _ in range(4):
                layer = np.zeros((H, W, 3), np.uint8)
                for _ in range(int(wx.rain * W * H / 400)):
                    x, y = int(rrng.integers(0, W)), int(rrng.integers(0, H))
                    ln = int(rrng.integers(4, 12))
                    cv2.line(layer, (x, y), (x + ln // 4, y + ln), (60, 60, 60), 1, cv2.LINE_AA)
                self._rain.append(layer)
        # Objects: all prism corners, and the shading of each side face by the sun.
        self._objects = objects
        self._obj_corners = np.stack([o.corners() for o in objects]) if objects else np.zeros((0, 8, 3))
        self._obj_centre = self._obj_corners[:, :, :2].mean(axis=1) if objects else np.zeros((0, 2))
        self._obj_radius = (np.hypot(*(self._obj_corners[:, 0, :2] - self._obj_centre).T) if objects
                            else np.zeros(0))
        ring = self._obj_corners[:, :4, :2] if objects else np.zeros((0, 4, 2))
        edge = np.roll(ring, -1, axis=1) - ring
        self._face_p0 = ring
        self._face_n = np.stack([edge[..., 1], -edge[..., 0]], axis=-1)  # outward: corners run CCW
        sun_az = math.radians(wx.sun_azimuth_deg)
        self._sun = np.array([math.sin(sun_az), math.cos(sun_az)])
        self._tint = tint
        self._obj_face_bgr = [self._face_colours(o) for o in objects]
        self._moving_colours: Dict[Tuple, List[Tuple[int, int, int]]] = {}

    def _face_colours_cached(self, o: Prism) -> List[Tuple[int, int, int]]:
        """``_face_colours`` of a moving object, memoised by colour, size and heading rounded to 0.01 rad
        (shaded as at the rounded heading, so the image does not depend on what was drawn before)."""
        yaw = round(o.yaw_rad % (2 * math.pi), 2)
        key = (o.bgr, o.half_len_m, o.half_wid_m, yaw)
        got = self._moving_colours.get(key)
        if got is None:
            if len(self._moving_colours) > 4096:
                self._moving_colours.clear()
            got = self._moving_colours[key] = self._face_colours(replace(o, yaw_rad=yaw))
        return got

    def _face_colours(self, o: Prism) -> List[Tuple[int, int, int]]:
        """The four side faces' colours: lit by the sun by their orientation, flat under an overcast sky."""
        wx = self.weather
        faces = []
        c = o.corners()
        for k in range(4):
            e = c[(k + 1) % 4, :2] - c[k, :2]
            nrm = np.array([e[1], -e[0]]) / (np.hypot(*e) + 1e-12)  # outward (corners run CCW)
            lit = 0.55 + 0.45 * max(0.0, float(nrm @ self._sun)) * (wx.shadow_strength > 0) + \
                0.2 * (wx.shadow_strength == 0)
            faces.append(tuple(int(v) for v in np.clip(np.asarray(o.bgr) * lit * self._tint, 0, 255)))
        return faces

    def _project_vehicle(self, fwd: float, left: float, up: float) -> Optional[Tuple[float, float]]:
        z = fwd * self._cos_p + up * self._sin_p
        y = fwd * self._sin_p - up * self._cos_p
        if z <= 1e-3:
            return None
        return self.cx + self.fx * (-left) / z, self.cy + self.fx * y / z

    # ------------------------------------------------------------------ per frame

    def camera_pose(self, x_m: float, y_m: float, yaw_rad: float) -> Tuple[float, float]:
        return x_m + self.cam.forward_m * math.cos(yaw_rad), y_m + self.cam.forward_m * math.sin(yaw_rad)

    def render(self, x_m: float, y_m: float, yaw_rad: float, t_s: float = 0.0,
               others: Sequence[Prism] = ()) -> np.ndarray:
        """The camera image at vehicle pose (x_m, y_m, yaw_rad); ``t_s`` only animates the rain;
        ``others`` are moving objects for this frame (other vehicles: ``car_prisms``)."""
        cam, tex = self.cam, self.texture
        cx_m, cy_m = self.camera_pose(x_m, y_m, yaw_rad)
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        out = self._background.copy()
        # Hills: shift the silhouette by the yaw.
        r0h, r1h = self._hill_rows
        if r1h > r0h:
            cols = (self._hill_az_cols + int(round(yaw_rad * self._hill_cols_per_rad))) % self._hill_mask.shape[1]
            out[r0h:r1h][self._hill_mask[:, cols]] = self._hill_bgr
        # Ground: (forward, left) metres -> texture coordinates of level 0, then per band its level.
        r0 = self._row0
        if r0 < cam.height:
            u0 = (cx_m - tex.x0) / TEXEL_M
            v0 = (tex.y1 - cy_m) / TEXEL_M
            m0 = np.array([[c / TEXEL_M, -s / TEXEL_M, u0], [-s / TEXEL_M, -c / TEXEL_M, v0]])
            ground = np.empty((cam.height - r0, cam.width, 3), np.uint8)
            for a, b, lv in self._bands:
                k = 1.0 / (1 << lv)
                m = m0 * k
                m[:, 2] += 0.5 * k - 0.5  # texel centres of pyrDown level lv
                uv = cv2.transform(self._fl[a:b], m)
                cv2.remap(tex.levels[lv], uv, None, cv2.INTER_LINEAR, dst=ground[a:b],
                          borderMode=cv2.BORDER_CONSTANT, borderValue=tex.grass_bgr)
            h0 = self._haze_rows
            ground[:h0] = cv2.add(cv2.multiply(ground[:h0], self._keep[:h0], scale=1.0 / 255.0), self._haze_add[:h0])
            p = self._partial_rows
            np.copyto(out[r0:r0 + p], ground[:p], where=self._ground3[:p])
            out[r0 + p:] = ground[p:]
        self._draw_objects(out, cx_m, cy_m, c, s, others)
        if len(self._bonnet_rows):
            b0 = self._bonnet_rows[0]
            np.copyto(out[b0:], self._bonnet_img[b0:], where=self._bonnet3[b0:])
        if self._rain:
            out = cv2.add(out, self._rain[int(t_s * 20.0) % len(self._rain)])
        return out

    def _draw_objects(self, out: np.ndarray, cx_m: float, cy_m: float, c: float, s: float,
                      others: Sequence[Prism] = ()) -> None:
        all_corners, centre, radius = self._obj_corners, self._obj_centre, self._obj_radius
        face_p0, face_n, colours_of = self._face_p0, self._face_n, self._obj_face_bgr
        if others:
            oc = np.stack([o.corners() for o in others])
            ring = oc[:, :4, :2]
            edge = np.roll(ring, -1, axis=1) - ring
            all_corners = np.concatenate([all_corners, oc])
            oc_centre = oc[:, :, :2].mean(axis=1)
            centre = np.concatenate([centre, oc_centre])
            radius = np.concatenate([radius, np.hypot(*(oc[:, 0, :2] - oc_centre).T)])
            face_p0 = np.concatenate([face_p0, ring])
            face_n = np.concatenate([face_n, np.stack([edge[..., 1], -edge[..., 0]], axis=-1)])
            colours_of = list(colours_of) + [self._face_colours_cached(o) for o in others]
        if not len(all_corners):
            return
        d = centre - (cx_m, cy_m)
        fwd = d[:, 0] * c + d[:, 1] * s
        left = -d[:, 0] * s + d[:, 1] * c
        half = math.radians(self.cam.hfov_deg) / 2.0
        visible = (fwd - radius > 0.1) & (fwd < FAR_M) & (np.abs(left) < np.tan(half) * fwd + radius)
        idx = np.flatnonzero(visible)
        if not len(idx):
            return
        corners = all_corners[idx]  # (K, 8, 3)
        dx, dy = corners[..., 0] - cx_m, corners[..., 1] - cy_m
        f = dx * c + dy * s
        lft = -dx * s + dy * c
        up = corners[..., 2] - self.cam.height_m
        z = f * self._cos_p + up * self._sin_p
        y = f * self._sin_p - up * self._cos_p
        ok = (z > 0.05).all(axis=1)  # no near-plane clipping: objects beside the camera are skipped
        z = np.where(z > 0.05, z, 1.0)
        px = np.round((self.cx - self.fx * lft / z) * 16).astype(np.int32)  # 4 bits of sub-pixel precision
        py = np.round((self.cy + self.fx * y / z) * 16).astype(np.int32)
        quads = np.ascontiguousarray(np.stack([px[:, _QUAD], py[:, _QUAD]], axis=-1))  # (K, 4 faces, 4 points, 2)
        # Back faces: the outward normal points away from the camera.
        rel = np.array([cx_m, cy_m]) - face_p0[idx]  # (K, 4, 2)
        front = ((rel * face_n[idx]).sum(axis=-1) > 0) & ok[:, None]
        order = np.argsort(-fwd[idx])  # far to near
        fill = cv2.fillConvexPoly
        for j, face in np.argwhere(front[order]).tolist():  # (rank, face) pairs, far to near
            k = int(order[j])
            fill(out, quads[k, face], colours_of[idx[k]][face], cv2.LINE_8, 4)


# Corner indices of the four side faces of a prism (bottom ring 0-3, top ring 4-7).
_QUAD = np.array([[a, (a + 1) % 4, (a + 1) % 4 + 4, a + 4] for a in range(4)])
