"""The benchmark's tasks: which start/goal pairs of a town each CoRL 2017 task drives (``make_tasks``).

Role: the episodes' plan, below everything that drives them: ``sitl.bench`` runs the tasks, ``sitl.towngen``
checks that a generated town has the full protocol's pairs, ``sitl.collect`` keeps them out of training data.
It needs nothing of a town but ``places``, ``spare_places``, ``name`` and ``route`` (no other sitl module).
"""
import logging
import random
from dataclasses import dataclass
from typing import Dict, List, Tuple

from firmware_bridge.errors import UserError
from inference.types import CommandCode

log = logging.getLogger(__name__)

# follow: navigation routes with the traffic of navigation_dynamic plus a slower car on the truck's own route
# just ahead of its start (FOLLOW_LEAD_AHEAD_M): what the random traffic of navigation_dynamic almost never
# makes, a car to catch up with and follow (brake, keep the gap, stop when it stops) for the whole route.
# road_users (issue 31): one road user on the truck's route and nothing else (sitl.traffic.road_user_situation):
# follow_car a slower lead car, stopped_car a car stopped in its lane that drives off once the truck has waited
# behind it, person_crossing a person stepping out in front of it. corl2017_road_users, the run of record's
# suite, is corl2017's four tasks (exactly corl2017's episodes: the same pairs and seeds) and then these three.
SUITES: Dict[str, Tuple[str, ...]] = {"corl2017": ("straight", "one_turn", "navigation", "navigation_dynamic"),
                                      "follow": ("navigation_follow",),
                                      "road_users": ("follow_car", "stopped_car", "person_crossing")}
# A suite made of suites: its tasks are theirs, each part drawn as when it runs alone, in this order.
COMPOSITE_SUITES: Dict[str, Tuple[str, ...]] = {"corl2017_road_users": ("corl2017", "road_users")}
SUITES["corl2017_road_users"] = SUITES["corl2017"] + SUITES["road_users"]
ROAD_USER_TASKS = SUITES["road_users"]
# Task shapes (route length between, in metres): a straight is a stretch of road without a turn, the CoRL
# "one turn" has exactly one, navigation two or more; a road-user task one or more, long enough for the road
# user 10-20 m ahead of the start and the truck's going on after it (sitl.traffic.ROAD_USER_AHEAD_M).
TASK_LENGTH_M = {"straight": (12.0, 80.0), "one_turn": (15.0, 120.0), "navigation": (30.0, 400.0),
                 "navigation_dynamic": (30.0, 400.0), "navigation_follow": (30.0, 400.0),
                 "follow_car": (30.0, 150.0), "stopped_car": (30.0, 150.0), "person_crossing": (30.0, 150.0)}
# Attempts at random start/goal pairs per wanted task before giving up (a town may have few of a kind).
_PAIR_ATTEMPTS = 400


@dataclass(frozen=True)
class Task:
    name: str  # straight | one_turn | navigation | navigation_dynamic | navigation_follow | follow_car | ...
    town: str
    start: str
    goal: str
    length_m: float
    commands: Tuple[str, ...]  # intersection commands in order


def _turns(route) -> int:
    return sum(1 for c in route.commands if c in (CommandCode.LEFT, CommandCode.RIGHT))


def make_tasks(town, suite: str = "corl2017", per_task: int = 5, seed: int = 0, warn: bool = True) -> List[Task]:
    """``per_task`` start/goal pairs of each task of ``suite`` in ``town``, chosen reproducibly from the
    planner's routes between the town's places (fewer, with a warning unless ``warn`` is off, where the town
    has too few)."""
    if suite not in SUITES:
        raise UserError("unknown suite %r: use one of %s" % (suite, ", ".join(SUITES)))
    if suite in COMPOSITE_SUITES:
        return [t for part in COMPOSITE_SUITES[suite] for t in make_tasks(town, part, per_task, seed, warn)]
    rng = random.Random("%s/%s/%d" % (town.name, suite, seed))
    names = sorted(town.places)
    # Where the places (a third and two thirds along each road) give too few pairs of a task (town2 has 14
    # navigation_dynamic pairs that differ from its navigation ones, the full protocol asks for 25), the
    # search goes on over those and the town's spare places (half way along each road): a town's pairs for
    # fewer episodes are the ones they always were.
    wider = sorted(set(names) | set(getattr(town, "spare_places", {})))
    out: List[Task] = []
    for task in SUITES[suite]:
        lo, hi = TASK_LENGTH_M[task]
        found: List[Task] = []
        seen = set()
        for attempt in range(2 * _PAIR_ATTEMPTS if len(wider) > len(names) else _PAIR_ATTEMPTS):
            if len(found) >= per_task:
                break
            a, b = rng.sample(names if attempt < _PAIR_ATTEMPTS else wider, 2)
            if (a, b) in seen:
                continue
            seen.add((a, b))
            try:
                r = town.route(a, b)
            except UserError:  # Town.route: no U-turn-free route between these two: try another pair
                continue
            n = _turns(r)
            ok = (n == 0) if task == "straight" else (n == 1) if task == "one_turn" else \
                (n >= 1) if task in ROAD_USER_TASKS else (n >= 2)
            if task == "navigation_dynamic" and any(f.start == a and f.goal == b for f in out):
                ok = False  # differ from the static navigation pairs
            if ok and lo <= r.length_m <= hi:
                found.append(Task(task, town.name, a, b, round(r.length_m, 2), tuple(c.name for c in r.commands)))
        if len(found) < per_task and warn:
            log.warning("%s: only %d of %d %s tasks found", town.name, len(found), per_task, task)
        out += found
    return out
