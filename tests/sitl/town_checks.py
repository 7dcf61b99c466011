"""Checks shared by the town tests (test_town3, test_town4)."""
import math
from typing import List


def leave_angles(town, node: str) -> List[float]:
    """Directions (deg, 0 = east, counter-clockwise) in which the roads leave ``node``, 4 m out, sorted."""
    p = town.nodes[node]
    out = []
    for r in town.roads:
        for end, pts in ((r.a, r.centre), (r.b, r.centre[::-1])):
            if end == node:
                v = pts[40] - p
                out.append(math.degrees(math.atan2(v[1], v[0])))
    return sorted(out)


def assert_every_place_reaches_every_other(town) -> None:
    """The town is connected: a U-turn-free route between every two places, on the road half way along."""
    names = sorted(town.places)
    for a in names:
        for b in names:
            if a != b:
                r = town.route(a, b)
                assert r.length_m > 0 and town.on_road(*r.path[len(r.path) // 2]), (a, b)
