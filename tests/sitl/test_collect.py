"""sitl collect: writes valid recorded runs (one per episode) with expert labels and ground truth."""
import argparse
import json

import numpy as np
import pytest

from firmware_bridge.errors import UserError
from inference.config import load_vehicle_config
from inference.recording import LABEL_COLUMNS, RunReader, find_runs
from sitl.collect import add_collect_args, main_collect
from sitl.world import load_town


def args(*argv):
    p = argparse.ArgumentParser()
    add_collect_args(p)
    return p.parse_args(list(argv))


def test_collect_writes_one_valid_run_per_episode(tmp_path, capsys):
    out = tmp_path / "data"
    rc = main_collect(args("--town", "town1", "--weathers", "clear_noon,wet_noon", "--episodes", "2",
                           "--out", str(out), "--seed", "4", "--frames-per-episode", "80"))
    assert rc == 0
    assert "2 episodes" in capsys.readouterr().out
    runs = find_runs([out])
    assert len(runs) == 2
    town = load_town("town1")
    cam = load_vehicle_config("sim").camera
    weathers = set()
    for path in runs:
        run = RunReader(path)
        assert (path / "labels.csv").read_text().splitlines()[0] == ",".join(LABEL_COLUMNS)
        meta = run.meta
        weathers.add(meta["weather"])
        assert meta["town"] == "town1" and meta["vehicle"] == "sim" and meta["frames"] == 80
        assert meta["camera"]["crop_top"] == cam.crop_top and meta["camera"]["width"] == 320
        rows = run.rows
        assert len(rows) == 80 and [r.frame for r in rows] == list(range(80))
        assert all(r.source == "expert" and r.command in (2, 3, 4, 5) for r in rows)
        t = np.array([r.t_s for r in rows])
        assert np.allclose(np.diff(t), 1.0 / cam.fps, atol=1e-6)
        for r in rows:
            assert -1 <= r.steer <= 1 and 0 <= r.throttle <= 1 and 0 <= r.brake <= 1
            assert not (r.throttle > 0 and r.brake > 0)
        # positions are on the town's roads, near its home
        for r in rows[::20]:
            x, y = town.frame.to_enu(r.lat_deg, r.lon_deg)
            assert town.on_road(x, y)
        img = run.image(0)
        assert img.shape == (240, 320, 3)
        assert meta["route"]["start"] in town.places
    assert weathers == {"clear_noon", "wet_noon"}


def test_a_full_episode_reaches_the_goal_with_commands_and_noise(tmp_path):
    out = tmp_path / "full"
    main_collect(args("--town", "town2", "--allow-heldout", "--weathers", "test", "--episodes", "1", "--out", str(out),
                      "--seed", "1", "--fps", "10"))  # a held-out evaluation set (docs/heldout.md)
    run = RunReader(find_runs([out])[0])
    rows = run.rows
    assert run.meta["weather"] in ("wet_cloudy_noon", "soft_rain_sunset")
    cmds = {r.command for r in rows}
    assert 2 in cmds and cmds & {3, 4, 5}  # FOLLOW and at least one intersection command
    perturbed = np.array([r.perturbed for r in rows])
    assert 0.02 < perturbed.mean() < 0.5
    # last frame at the goal, truck nearly stopped
    town = load_town("town2")
    gx, gy = town.frame.to_enu(rows[-1].lat_deg, rows[-1].lon_deg)
    route = town.route(run.meta["route"]["start"], run.meta["route"]["goal"])
    assert route.project(gx, gy)[0] == pytest.approx(route.length_m, abs=0.5)
    # the training preprocessing takes the frames as they are
    meta_json = json.loads((run.path / "meta.json").read_text())
    assert meta_json["frames"] == len(rows)


def test_never_overwrites_and_user_errors(tmp_path):
    out = tmp_path / "d"
    for _ in range(2):
        main_collect(args("--episodes", "1", "--out", str(out), "--frames-per-episode", "3"))
    assert len(find_runs([out])) == 2
    with pytest.raises(UserError, match="weather"):
        main_collect(args("--weathers", "snow", "--out", str(out)))
    with pytest.raises(UserError, match="town"):
        main_collect(args("--town", "atlantis", "--out", str(out)))
    with pytest.raises(UserError, match="noise-fraction"):
        main_collect(args("--noise-fraction", "0.9", "--out", str(out)))
    with pytest.raises(UserError, match="episodes"):
        main_collect(args("--episodes", "0", "--out", str(out)))
    with pytest.raises(UserError, match="--through Z"):
        main_collect(args("--through", "Z", "--out", str(out)))
    with pytest.raises(UserError, match="--through F:UP"):
        main_collect(args("--through", "F:UP", "--out", str(out)))
    with pytest.raises(UserError, match="lead-cars"):
        main_collect(args("--lead-cars", "0.5", "--out", str(out)))


def test_traffic_lead_car_makes_the_expert_follow_and_through_picks_the_node(tmp_path, capsys):
    out = tmp_path / "t"
    main_collect(args("--town", "town1", "--weathers", "clear_noon", "--episodes", "2", "--out", str(out),
                      "--seed", "5", "--fps", "10", "--traffic", "3", "--lead-cars", "1", "--through", "F:RIGHT"))
    printed = capsys.readouterr().out
    assert "0 collisions" in printed
    town = load_town("town1")
    for path in find_runs([out]):
        meta = RunReader(path).meta
        assert meta["traffic"] == 3 and meta["lead_car"] is True
        r = town.route(meta["route"]["start"], meta["route"]["goal"])
        assert ("F", "RIGHT") in [(m.node, m.command.name) for m in r.manoeuvres]
        speeds = np.array([row.speed_mps for row in RunReader(path).rows])
        # Behind a 0.5-1.2 m/s car the expert (cruise 1.2-2.8 m/s) never gets faster than the car for long.
        assert np.median(speeds[20:]) < 1.25
    n_ahead = int(printed.split("with a car ahead")[0].rsplit("(", 1)[1].split("% perturbed, ")[1])
    assert n_ahead > 50


def test_cover_drives_every_manoeuvre_of_the_town():
    from sitl.collect import ManoeuvreCover, manoeuvre_key

    town = load_town("town2")
    cover = ManoeuvreCover(town)
    rng = np.random.default_rng(0)
    n_keys = len(cover.counts)
    assert n_keys >= 10
    picks = 0
    while min(cover.counts.values()) == 0:
        r = cover.pick(town, rng)
        assert [manoeuvre_key(r, m) for m in r.manoeuvres]  # every route turns or crosses somewhere
        picks += 1
        assert picks <= n_keys  # each pick drives at least one manoeuvre not driven before
    restricted = ManoeuvreCover(town, through=["%s:RIGHT" % sorted(town.intersections)[0]])
    node = sorted(town.intersections)[0]
    assert restricted.counts and all(k[0] == node and k[2] == "RIGHT" for k in restricted.counts)
    assert all(keys for keys in restricted.keys_of.values())


def test_pace_options_fixed_cruise_speed_noise_and_end_radius(tmp_path):
    """Issue 18's collection: one cruise speed, speed noise, and episodes that end where sitl bench ends."""
    out = tmp_path / "pace"
    main_collect(args("--town", "town1", "--weathers", "clear_noon", "--episodes", "1", "--out", str(out),
                      "--seed", "2", "--fps", "10", "--cruise", "2.0", "--speed-noise-fraction", "0.2",
                      "--noise-fraction", "0", "--end-radius", "2"))
    run = RunReader(find_runs([out])[0])
    rows = run.rows
    assert run.meta["expert"]["cruise_mps"] == [2.0, 2.0] and run.meta["expert"]["end_radius_m"] == 2.0
    v = np.array([r.speed_mps for r in rows])
    assert v.max() <= 2.0 + 0.1  # one cruise speed (the start speed is below it)
    pert = [r for r in rows if r.perturbed]
    assert pert and all(r.throttle > 0 and r.brake == 0 for r in pert)  # slowed by noise, labelled gas
    town = load_town("town1")
    route = town.route(run.meta["route"]["start"], run.meta["route"]["goal"])
    x, y = town.frame.to_enu(rows[-1].lat_deg, rows[-1].lon_deg)
    assert route.length_m - route.project(x, y)[0] == pytest.approx(2.0, abs=0.5)  # stopped 2 m short
    for bad, msg in ((["--cruise", "fast"], "--cruise"), (["--cruise", "3,1"], "--cruise"),
                     (["--speed-noise-fraction", "0.8"], "speed-noise"), (["--end-radius", "-1"], "end-radius")):
        with pytest.raises(UserError, match=msg):
            main_collect(args("--out", str(tmp_path / "x"), *bad))
