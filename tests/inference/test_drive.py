import dataclasses
import gc
import io
import json
import math

import numpy as np
import pytest
from fakes import FakeCamera, FakeClock, FakeLink
from probe_models import DATA

from firmware_bridge.pwm import value_to_pwm
from firmware_bridge.safety import NeutralReason
from inference.config import PolicyConfig, VehicleConfig, load_vehicle_config
from inference.drive import DriveLoop, DryRunLink, FixedCommand, capture_preprocessor, model_preprocessor
from inference.policy import Policy
from inference.preprocess import preprocess
from inference.recording import RunReader, RunWriter
from inference.types import Command, CommandCode, PreparedFrame

CPU = PolicyConfig(providers=("CPUExecutionProvider",), warmup_runs=1, intra_op_threads=1)


def probe(name):
    p = DATA / (name + ".onnx")
    if not p.exists():
        pytest.skip(f"{p} missing: run .venv/bin/python tests/inference/probe_models.py")
    pol = Policy(p, CPU)
    pol.warmup()
    return pol


def cfg(**loop):
    # The probe models' speed head is not a driving speed: the sim config's speed tracking would lift their gas.
    base = load_vehicle_config("sim", ["governor.enabled=false"])
    return dataclasses.replace(base, loop=dataclasses.replace(base.loop, rate_hz=20.0, **loop))


def slow_wave(i):
    return 0.5 + 0.2 * math.sin(2 * math.pi * i / 100.0)  # steer 2m-1 in [-0.4, 0.4], <0.013 per step


def make(policy, level_fn=slow_wave, config=None, **kw):
    clock = FakeClock()
    config = config or cfg()
    cam = FakeCamera(clock, level_fn)
    link = FakeLink(clock, config.channels)
    loop = DriveLoop(cam, policy, FixedCommand("FOLLOW"), link, clock, config, **kw)
    return loop, cam, link, clock


def test_pwm_follows_the_model_for_hundreds_of_steps():
    log = io.StringIO()
    loop, cam, link, clock = make(probe("probe_cil"), run_log=log)
    summary = loop.run(max_steps=300, sleep=clock.sleep)
    assert summary.steps == 300 and summary.reason == "max steps" and summary.overruns == 0
    steer_cap = loop.config.limits.throttle_cap
    errs = []
    for i, (level, pwm) in enumerate(zip(cam.levels, link.pwm)):
        assert pwm is not None, f"step {i} released"
        want_steer = 2 * level - 1  # the probe's steer for FOLLOW; post-processing and safety pass it as is
        errs.append(abs(pwm[0] - value_to_pwm(want_steer, loop.config.channels.steering)))
        assert pwm[1] == value_to_pwm(min(0.4, steer_cap), loop.config.channels.throttle)
    assert max(errs) <= 2  # 1 us of PWM rounding + float32 means
    swing = [p[0] for p in link.pwm]
    assert max(swing) - min(swing) > 250  # it really moved with the model, +-0.4 of a 400 us half range
    rows = [json.loads(x) for x in log.getvalue().splitlines()]
    assert len(rows) == 300
    r = rows[10]
    assert r["raw"]["gas"] == pytest.approx(0.4) and r["applied"]["engaged"] and r["sent"]["engaged"]
    assert r["raw"]["steer"] == pytest.approx(2 * cam.levels[10] - 1, abs=1e-3)
    assert set(r["ms"]) >= {"preprocess", "inference", "post", "send", "step", "latency"}
    assert {n for n, _ in link.named} >= {"bp_steer", "bp_thr", "bp_lat_ms"}
    assert link.events[-1] == "release"  # run() ends by releasing


def test_stalled_camera_sends_neutral_and_recovers():
    loop, cam, link, clock = make(probe("probe_cil"))
    results = []
    for i in range(60):
        cam.stall = 20 <= i < 40
        clock.advance(0.05)
        results.append(loop.step())
    assert all(r.sent.engaged for r in results[5:20])
    stalled = results[20:40]
    assert all(not r.sent.engaged and r.prediction is None for r in stalled)
    assert all(link.pwm[i] is None for i in range(20, 40))
    assert stalled[0].reason == "camera stalled" and stalled[0].cause is NeutralReason.STALE_FRAME
    assert all(r.sent.engaged for r in results[45:])


def test_stale_frame_is_neutral_even_if_the_camera_claims_fine():
    loop, cam, link, clock = make(probe("probe_cil"))
    cam.age_s = 0.5  # > 3 loop periods at 20 Hz
    r = loop.step()
    assert not r.sent.engaged and r.cause is NeutralReason.STALE_FRAME and r.prediction is None
    assert r.reason == "stale frame (0.500 s)"  # the text for humans, from the enum and the age


@pytest.mark.parametrize("ahead_s", [1e-9, 0.002, 0.5])
def test_frame_from_the_future_is_held_neutral_and_never_reaches_the_policy(ahead_s):
    # A frame stamped ahead of the loop's clock (a source on another clock; every real source stamps on the
    # loop's, so this is never rounding): its age is unknown, so it is as stale, by any margin.
    loop, cam, link, clock = make(probe("probe_cil"))
    for _ in range(3):
        clock.advance(0.05)
        assert loop.step().policy_ran
    runs = loop.timings["inference"].count
    cam.age_s = -ahead_s
    clock.advance(0.05)
    r = loop.step()
    assert not r.sent.engaged and link.pwm[-1] is None  # released to the radio
    assert r.cause is NeutralReason.STALE_FRAME and not r.policy_ran and r.prediction is None
    assert loop.timings["inference"].count == runs
    assert r.reason.startswith("stale frame: from the future (-")
    cam.age_s = 0.0  # stamped at exactly the loop's now: fresh
    clock.advance(0.05)
    assert loop.step().policy_ran


def test_frame_from_the_future_resets_the_sequence_history():
    loop, cam, link, clock = make(probe("probe_seq3"))
    for _ in range(4):
        clock.advance(0.05)
        loop.step()
    assert len(loop._seq) > 0
    cam.age_s = -0.002
    clock.advance(0.05)
    assert not loop.step().policy_ran
    assert len(loop._seq) == 0  # never mix frames across a clock disagreement


def test_nan_model_sends_neutral():
    bright = lambda i: 0.2 if i < 10 else 0.9  # noqa: E731 - the probe is NaN above 0.5
    loop, cam, link, clock = make(probe("probe_nan_bright"), level_fn=bright)
    results = []
    for _ in range(20):
        clock.advance(0.05)
        results.append(loop.step())
    assert all(r.sent.engaged for r in results[:10])
    for r in results[10:]:
        assert math.isnan(r.prediction.steer)
        assert not r.applied.engaged and not r.sent.engaged and r.cause is NeutralReason.NON_FINITE
    assert all(p is None for p in link.pwm[10:])


class Boom:
    def __init__(self, policy):
        self.meta = policy.meta
        self.n = 0

    def predict(self, *a):
        self.n += 1
        if self.n == 5:
            raise RuntimeError("inference blew up")
        return Policy.predict(self._real, *a)


def test_exception_sends_neutral_and_releases_before_reraising():
    real = probe("probe_cil")
    boom = Boom(real)
    boom._real = real
    loop, cam, link, clock = make(boom)
    with pytest.raises(RuntimeError, match="blew up"):
        loop.run(max_steps=50, sleep=clock.sleep)
    # Four good steps, then neutral + release at once, and the finish() release.
    assert link.events[:4] == ["send"] * 4
    assert link.events[4:6] == ["send", "release"]
    assert not link.sent[4].engaged


def test_route_goal_brakes_releases_and_ends():
    class Goal:
        def __init__(self):
            self.n = 0

        def command(self, tel, now):
            self.n += 1
            if self.n >= 30:
                return Command(code=CommandCode.FOLLOW, t_mono_ns=now, stop=True, goal_reached=True, reason="goal")
            return Command(code=CommandCode.FOLLOW, t_mono_ns=now)

    loop, cam, link, clock = make(probe("probe_cil"))
    loop.route = Goal()
    link.speed_mps = 1.5
    summary = loop.run(max_steps=500, sleep=clock.sleep)
    assert summary.reason == "goal reached" and summary.steps == 30
    assert link.sent[-1].throttle <= 0.0  # braking (negative only where reverse_allowed; else zero)
    assert link.events[-1] == "release"


def test_sequence_model_through_frame_buffer():
    loop, cam, link, clock = make(probe("probe_seq3"), level_fn=lambda i: 0.25 + 0.05 * (i % 2))
    for _ in range(6):
        clock.advance(0.05)
        r = loop.step()
        # The probe reads the newest of its T frames: this step's frame.
        assert r.prediction.steer == pytest.approx(2 * cam.levels[-1] - 1, abs=1e-3)


def test_overruns_are_counted():
    class Slow:
        def __init__(self, policy, clock):
            self.meta, self._p, self._clock = policy.meta, policy, clock

        def predict(self, *a):
            self._clock.advance(0.08)  # longer than the 50 ms period
            return self._p.predict(*a)

    clock = FakeClock()
    config = cfg()
    loop = DriveLoop(FakeCamera(clock, slow_wave), Slow(probe("probe_cil"), clock), FixedCommand("FOLLOW"),
                     FakeLink(clock, config.channels), clock, config)
    summary = loop.run(max_steps=5, sleep=clock.sleep)
    assert summary.overruns == 5


def test_duration_bound_uses_the_clock():
    loop, cam, link, clock = make(probe("probe_cil"))
    summary = loop.run(duration_s=1.0, sleep=clock.sleep)
    assert summary.reason == "duration" and 19 <= summary.steps <= 21  # 20 Hz


def test_record_only_and_intervention_marks(tmp_path):
    config = cfg()
    ch = config.channels
    human = (value_to_pwm(-0.3, ch.steering), 1500, value_to_pwm(0.25, ch.throttle))
    rec = RunWriter(tmp_path / "rec", camera={"width": 160}, vehicle="sim")
    loop, cam, link, clock = make(probe("probe_cil"), config=config, recorder=rec)
    link.rc_pwm = human
    link.fix = True
    for i in range(30):
        link.allowed = not (10 <= i < 20)  # the human takes over for 10 frames
        clock.advance(0.05)
        loop.step()
    loop.finish()
    rows = RunReader(rec.path).rows
    assert len(rows) == 30
    assert [r.source for r in rows] == ["policy"] * 10 + ["human"] * 10 + ["policy"] * 10
    assert [r.intervention for r in rows] == [False] * 10 + [True] * 10 + [False] * 10
    h = rows[12]
    assert h.steer == pytest.approx(-0.3, abs=0.01) and h.throttle == pytest.approx(0.25, abs=0.01)
    assert h.brake == 0.0 and h.command == 2 and h.lat_deg == pytest.approx(47.0)
    p = rows[3]
    assert p.steer == pytest.approx(2 * cam.levels[3] - 1, abs=0.01) and p.throttle == pytest.approx(0.4, abs=1e-3)


def test_record_without_model(tmp_path):
    config = cfg()
    rec = RunWriter(tmp_path / "rec", camera={}, vehicle="sim")
    loop, cam, link, clock = make(None, config=config, recorder=rec)
    link.rc_pwm = (1700, 1500, 1300)
    summary = loop.run(max_steps=12, sleep=clock.sleep)
    assert summary.steps == 12
    assert all(not c.engaged for c in link.sent)  # nothing overridden
    rows = RunReader(rec.path).rows
    assert len(rows) == 12 and all(r.source == "human" and not r.intervention for r in rows)
    assert rows[0].steer == pytest.approx(0.5) and rows[0].throttle == 0.0 and rows[0].brake == pytest.approx(0.5)


def test_dry_run_link_prints():
    out = io.StringIO()
    clock = FakeClock()
    config = cfg()
    link = DryRunLink(config, out=out, clock=clock, speed_mps=1.0)
    loop = DriveLoop(FakeCamera(clock, slow_wave), probe("probe_cil"), FixedCommand(2), link, clock, config)
    loop.run(max_steps=3, sleep=clock.sleep)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("steer=") and "engaged=1" in lines[0] and lines[-1] == "release"


def test_fixed_command():
    fc = FixedCommand("left")
    assert fc.command(None, 5).code is CommandCode.LEFT
    with pytest.raises(Exception, match="FOLLOW=2"):
        FixedCommand(7)


def test_default_config_drive_loop_shape():
    assert VehicleConfig().loop_rate_hz == 30.0
    assert np.isfinite(DriveLoop(FakeCamera(FakeClock(), slow_wave), None, None, FakeLink(FakeClock()),
                                 FakeClock(), VehicleConfig()).period_s)


def test_reengagement_ramps_steer_from_centre():
    loop, cam, link, clock = make(probe("probe_cil"), level_fn=lambda i: 0.9)  # the probe steers +0.8
    link.allowed = False
    for _ in range(5):
        clock.advance(0.05)
        assert not loop.step().sent.engaged
    link.allowed = True
    steer = []
    for _ in range(6):
        clock.advance(0.05)
        steer.append(loop.step().sent.steer)
    step_max = loop.config.limits.steer_rate_per_s * 0.05
    want = 2 * cam.levels[-1] - 1  # 0.8 up to the frame's grey-level quantisation
    assert steer[0] == pytest.approx(min(want, step_max), abs=1e-3)
    assert all(b - a <= step_max + 1e-6 for a, b in zip(steer, steer[1:]))
    assert steer[-1] == pytest.approx(want, abs=1e-3)


def test_route_stop_holds_the_truck_until_it_clears():
    class Lost:
        def __init__(self):
            self.n = 0

        def command(self, tel, now):
            self.n += 1
            lost = 10 <= self.n < 20
            return Command(code=CommandCode.FOLLOW, t_mono_ns=now, stop=lost, reason="gps lost" if lost else "")

    loop, cam, link, clock = make(probe("probe_cil"))
    loop.route = Lost()
    summary = loop.run(max_steps=40, sleep=clock.sleep)
    assert summary.steps == 40 and summary.reason == "max steps"
    assert all(c.throttle == 0.0 for c in link.sent[9:19])
    assert all(c.throttle > 0.0 for c in link.sent[25:])


def test_rolling_percentiles_match_numpy():
    from inference.drive import Rolling

    r = Rolling(n=50)
    assert math.isnan(r.pct(50))
    rng = np.random.default_rng(3)
    xs = rng.exponential(0.003, 120)
    for x in xs:
        r.add(float(x))
    r.add(float("nan"))  # not a sample
    window = xs[-50:]
    p50, p99 = r.pcts(50, 99)
    assert p50 == pytest.approx(np.percentile(window, 50), rel=1e-12)
    assert p99 == pytest.approx(np.percentile(window, 99), rel=1e-12)
    assert r.pct(0) == pytest.approx(window.min()) and r.count == 120 and r.max == pytest.approx(xs.max())


def test_ground_station_values_are_spread_over_steps():
    from inference.observers import GCS_PERIOD_S, GCS_SENDS_PER_STEP

    loop, cam, link, clock = make(probe("probe_cil"))
    per_step = []
    for _ in range(60):  # 3 s at 20 Hz
        before = len(link.named)
        loop.step()
        per_step.append(len(link.named) - before)
        clock.sleep(loop.period_s)
    assert max(per_step) <= GCS_SENDS_PER_STEP
    names = [n for n, _ in link.named]
    want = {"bp_steer", "bp_thr", "bp_eng", "bp_lat_ms", "bp_inf_ms", "bp_ovr", "bp_cmd", "bp_turn_m", "bp_rstop"}
    assert set(names) == want
    # Each value keeps its cadence: a snapshot every GCS_PERIOD_S, or as soon as the previous one is out.
    steps_per_snapshot = max(GCS_PERIOD_S / loop.period_s, math.ceil(len(want) / GCS_SENDS_PER_STEP))
    assert names.count("bp_rstop") >= int(60 / steps_per_snapshot) - 1


def test_capture_thread_preprocess_drives_the_same_as_the_step():
    pol = probe("probe_cil")
    sent = {}
    for in_capture in (True, False):
        clock = FakeClock()
        config = cfg(preprocess_in_capture=in_capture)
        hook = capture_preprocessor(pol, config)
        assert (hook is not None) == in_capture
        cam = FakeCamera(clock, slow_wave, prepare=hook)
        link = FakeLink(clock, config.channels)
        loop = DriveLoop(cam, pol, FixedCommand("FOLLOW"), link, clock, config)
        results = [loop.step() for _ in range(60)]
        assert all(r.sent.engaged for r in results)
        if in_capture:
            assert isinstance(cam._frame, PreparedFrame)
            assert results[-1].timings_s["preprocess"] >= 0.0005  # the capture thread's cost is counted
        loop.finish()
        sent[in_capture] = list(link.pwm)
    assert sent[True] == sent[False]


def test_capture_hook_and_the_loop_prepare_the_same_input():
    """One preprocessing path: the camera's hook and the loop's own preprocessing give the same array."""
    pol = probe("probe_cil")
    config = cfg()
    hook = capture_preprocessor(pol, config)
    image = np.random.default_rng(3).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    out = np.empty(hook.shape, np.float32)
    np.testing.assert_array_equal(hook(image), model_preprocessor(pol, config)(image, out=out))
    np.testing.assert_array_equal(out, preprocess(image, pol.meta, config.camera.crop_top, config.camera.crop_bottom))


def test_run_keeps_the_startup_heap_out_of_the_collector():
    loop, cam, link, clock = make(probe("probe_cil"))
    seen = []
    inner = loop.step

    def step():
        seen.append(gc.get_freeze_count())
        return inner()

    loop.step = step
    before = gc.get_freeze_count()
    loop.run(max_steps=3, sleep=clock.sleep)
    assert min(seen) > before  # frozen during the loop: a full collection scans only what the loop made
    assert gc.get_freeze_count() == before


class _SpacedProbe:
    """A sequence policy trained at 10 fps (T=3, frame_spacing_s 0.1): records the frames it is given."""

    def __init__(self, policy, spacing_s):
        self.meta = dataclasses.replace(policy.meta, frame_spacing_s=spacing_s)
        self._p = policy
        self.seen = []

    def predict(self, x, speed, code):
        self.seen.append(x[:, 0, 0, 0].copy())
        return self._p.predict(x, speed, code)


@pytest.mark.parametrize("spacing_s,back", [(0.1, 3), (0.0, 1)])
def test_sequence_history_is_fed_at_the_trained_spacing_on_a_faster_camera(spacing_s, back):
    """A 30 fps camera and loop: with frame_spacing_s 0.1 the model's three frames are 0.1 s (3 frames) apart,
    as in training; a model without a spacing (frame_spacing_s 0) gets consecutive frames."""
    config = cfg()
    config = dataclasses.replace(config, loop=dataclasses.replace(config.loop, rate_hz=30.0))
    pol = _SpacedProbe(probe("probe_seq3"), spacing_s)
    loop, cam, link, clock = make(pol, level_fn=lambda i: (i % 40) / 50.0, config=config)
    for _ in range(20):
        clock.advance(1.0 / 30.0)
        loop.step()
    levels = np.round(np.array(cam.levels, np.float32) * 255).astype(int)
    got = np.round(np.array(pol.seen[-1]) * 255).astype(int).tolist()
    n = len(levels)
    assert got == [levels[n - 1 - 2 * back], levels[n - 1 - back], levels[n - 1]]
