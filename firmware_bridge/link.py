"""VehicleLink: the one object that owns the MAVLink link to the autopilot.

Handshake (``connect``), liveness, controls out behind the engagement gate, arming and modes live here; the
link is composed of parts, each given the one ``LinkCore`` (link_core.py: the codec, transport, tlog and
signing, the lock, send, receive, wait, the autopilot's identity and the counters) as its only dependency on
the others: the missions (link_missions.py ``Missions``), the parameters, the actuation echo's calibration
and the ground-station values (link_gcs.py ``Parameters``, ``EchoCalibrationReader``, ``GcsMessages``). Its
other concerns have their own modules: telemetry decoding into ``Telemetry`` (telemetry.py), the engagement
gate (safety.py ``engagement_gate``), RC_CHANNELS_OVERRIDE / MANUAL_CONTROL packing (control_out.py),
COMMAND_LONG/ACK and rate requests (commands.py). Everything that happens on the wire is driven by two
non-blocking calls: ``poll()`` (process pending bytes) and ``tick()`` (send what is due: 1 Hz companion
heartbeat, command retries, mission steps). ``start()`` runs them in a receive thread (about 50 Hz when idle,
at once when bytes arrive); a lockstep simulation calls them itself. Blocking calls (connect, arm,
set_mode, missions) only wait, with a timeout, for state those two calls produce.
"""
import collections
import logging
import math
import time
from typing import Any, Callable, Deque, Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge import mavlink_helpers as mh
from firmware_bridge.commands import COMMAND_ATTEMPTS, MAV_RESULT_ACCEPTED, RATE_REQUESTS_BUDGET_S, Commands
from firmware_bridge.config import ChannelConfig, LinkConfig, channel_problem, link_problem
from firmware_bridge.control_out import Frame, drive_frame, release_frame
from firmware_bridge.errors import UserError
from firmware_bridge.link_core import LinkCore, LinkStats
from firmware_bridge.link_gcs import EchoCalibrationReader, GcsMessages, Parameters
from firmware_bridge.link_missions import Missions
from firmware_bridge.rc import SwitchFilter
from firmware_bridge.safety import engagement_gate
from firmware_bridge.telemetry import TelemetryDecoder
from firmware_bridge.transport import Transport
from firmware_bridge.types import Controls, MissionItem, Telemetry

log = logging.getLogger(__name__)

# Companion heartbeat period: MAVLink's recommended 1 Hz; ArduPilot's GCS failsafe needs one within FS_GCS_TIMEOUT (5 s).
HEARTBEAT_PERIOD_S = 1.0
# After a refused command, how long to wait for the STATUSTEXT that explains it (ArduPilot sends it
# in the same GCS loop as the ACK; 0.3 s covers reordering on a radio link).
REASON_GRACE_S = 0.3
# Heartbeats carry armed and mode. Liveness is judged by any message from the autopilot (10 Hz telemetry,
# so link.heartbeat_timeout_s holds many of them), but the armed/mode state is only as good as the last
# heartbeat: this long without one (5 of its 1 Hz periods; = ArduPilot's default FS_GCS_TIMEOUT) ends
# engagement even while telemetry flows. One or two lost heartbeats (30 % loss) never do.
HEARTBEAT_STATE_MAX_AGE_S = 5.0
# Recent STATUSTEXTs kept for error messages.
STATUSTEXT_KEEP = 32
# Distinct "TYPE from sys/comp" entries kept of what was heard besides the autopilot (the connect error
# lists them): bounded, so a sender spraying ids cannot grow it.
HEARD_KEEP = 64

# Heartbeats from these are not autopilots, whatever their autopilot field says.
_NOT_AUTOPILOT_TYPES = (
    mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_TYPE_GIMBAL,
    mavlink2.MAV_TYPE_ADSB, mavlink2.MAV_TYPE_CAMERA,
)

# A handler of one message type from the autopilot: (message, monotonic ns it arrived).
Handler = Callable[[Any, int], None]


class VehicleLink:
    """See the module docstring. ``on_wait`` (optional) is called while a blocking call waits for a
    reply instead of sleeping: a lockstep simulation steps its autopilot there."""

    def __init__(
        self,
        link_cfg: LinkConfig,
        channels: ChannelConfig,
        transport: Optional[Transport] = None,
        clock: Callable[[], int] = time.monotonic_ns,
        on_wait: Optional[Callable[[], None]] = None,
        read_only: bool = False,
    ) -> None:
        problem = channel_problem(channels) or link_problem(link_cfg)
        if problem is not None:  # the loader refuses these already; a link built by hand must too
            raise UserError(f"{problem[0]}: {problem[1]}")
        self.cfg = link_cfg
        self.channels = channels
        # Shadow mode (drive --shadow): the link listens and talks to the ground station, but no RC override
        # ever leaves it, not even a release: the human's radio has the truck throughout.
        self.read_only = read_only
        core = LinkCore(link_cfg, transport, clock, on_wait, on_message=self._handle, on_tick=self.tick)
        self._core = core
        self._tel = TelemetryDecoder(core.implausible)
        self._commands = Commands(core.send, core.require_target, core.notify)
        self._missions = Missions(core)
        self._params = Parameters(core, channels)
        self._echo_cal = EchoCalibrationReader(core, self._params, channels, self._tel)
        self._gcs = GcsMessages(core)
        self._switch = SwitchFilter(channels.autonomy_switch_channel, channels.autonomy_switch_threshold_pwm)

        # The link's own state, guarded by core.lock.
        self._vehicle_type = 0
        self._connected = False
        self._heard: Dict[str, int] = collections.OrderedDict()
        self._latest: Dict[str, Tuple[Any, int]] = {}
        self._statustexts: Deque[Tuple[int, int, str]] = collections.deque(maxlen=STATUSTEXT_KEEP)
        self._next_heartbeat_ns = 0
        self._was_alive = False
        self._last_sent = Controls()
        self._gate_reason = ""
        self._warned_foreign_ns: Optional[int] = None
        self._peer_signs = False  # the autopilot's heartbeats carry a MAVLink 2 signature
        # Each message type from the autopilot to its handler: the link's own, then the parts', then the
        # telemetry values (GPS, position, speed, battery, servo outputs), which are the decoder's.
        tel = self._tel
        self._handlers: Dict[str, Handler] = {
            "RC_CHANNELS": self._on_rc_channels,
            "STATUSTEXT": self._on_statustext,
            "COMMAND_ACK": self._on_command_ack,
            "PARAM_VALUE": self._on_param_value,
            "MISSION_CURRENT": self._missions.on_mission_current,
            "GPS_RAW_INT": tel.on_gps_raw_int,
            "GLOBAL_POSITION_INT": tel.on_global_position_int,
            "VFR_HUD": tel.on_vfr_hud,
            "SYS_STATUS": tel.on_sys_status,
            "SERVO_OUTPUT_RAW": tel.on_servo_output_raw,
        }

    # ------------------------------------------------------------------ state

    @property
    def transport(self) -> Optional[Transport]:
        return self._core.transport

    @property
    def target(self) -> Optional[Tuple[int, int]]:
        """(system id, component id) of the autopilot, once its heartbeat was heard."""
        return self._core.target

    def stats(self) -> LinkStats:
        return self._core.stats()

    def latest(self, msg_type: str) -> Optional[Tuple[Any, float]]:
        """Newest message of ``msg_type`` from the autopilot and its age in seconds, or None."""
        with self._core.lock:
            entry = self._latest.get(msg_type)
        if entry is None:
            return None
        return entry[0], max(0.0, (self._core.clock() - entry[1]) / 1e9)

    def statustexts(self, since_ns: int = 0) -> List[Tuple[int, str]]:
        """(severity, text) of the autopilot STATUSTEXTs received after ``since_ns``."""
        with self._core.lock:
            return [(sev, text) for t, sev, text in self._statustexts if t > since_ns]

    # ------------------------------------------------------------------ receive

    def poll(self, max_messages: int = 1000) -> int:
        """Process whatever bytes are pending, without blocking; returns messages handled. A no-op while
        the receive thread runs: two readers of one byte stream would interleave its frames."""
        return self._core.poll(max_messages)

    def _handle(self, msg: Any, now: int) -> bool:
        """One good frame (LinkCore counted the bad ones and wrote this one to the tlog)."""
        typ = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        core = self._core
        with core.lock:
            core.counts["messages_received"] += 1
            if typ == "HEARTBEAT":
                self._on_heartbeat(msg, src, now)
                return True
            target = core.target
            if target is None or src != target:
                # Vehicle state only from the autopilot component itself (issue 27: a GLOBAL_POSITION_INT from
                # component 2 of system 1 moved the truck to 10 deg, 10 deg; its RC_CHANNELS reached the switch).
                self._note_heard(f"{typ} from {src[0]}/{src[1]}")
                if target is not None and src[0] == target[0]:
                    self._foreign(typ, src, target, now)
                return True
            self._heard_from_target(now)
            self._latest[typ] = (msg, now)
            handler = self._handlers.get(typ)
            if handler is not None:
                handler(msg, now)
            self._missions.on_message(msg, now)
        return True

    def _on_heartbeat(self, msg: Any, src: Tuple[int, int], now: int) -> None:
        core = self._core
        is_autopilot = msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_AUTOPILOT_TYPES
        if core.target is None and is_autopilot:
            core.target = src
            core.autopilot = msg.autopilot
            self._vehicle_type = msg.type
        if core.target != src:
            self._note_heard("HEARTBEAT from {}/{} ({}, {})".format(
                src[0], src[1], mh.enum_name("MAV_TYPE", msg.type), mh.enum_name("MAV_AUTOPILOT", msg.autopilot)))
            return
        self._heard_from_target(now)
        flags = getattr(getattr(msg, "_header", None), "incompat_flags", 0)
        self._peer_signs = bool(flags & mavlink2.MAVLINK_IFLAG_SIGNED)
        transport = core.transport
        if transport is not None:
            transport.confirm_source()  # UDP listen: from now on only this sender is the autopilot
        self._latest["HEARTBEAT"] = (msg, now)
        self._tel.on_heartbeat(bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
                               mh.mode_name(core.autopilot, msg.custom_mode), now)

    def _note_heard(self, key: str) -> None:
        if key in self._heard or len(self._heard) < HEARD_KEEP:
            self._heard[key] = self._heard.get(key, 0) + 1

    def _foreign(self, typ: str, src: Tuple[int, int], target: Tuple[int, int], now: int) -> None:
        self._core.counts["foreign_component"] += 1
        if self._warned_foreign_ns is None or now - self._warned_foreign_ns > 5_000_000_000:
            self._warned_foreign_ns = now
            log.warning("dropping %s from component %d of the autopilot's system %d: vehicle state is taken only "
                        "from the autopilot (component %d)", typ, src[1], src[0], target[1])

    def _heard_from_target(self, now: int) -> None:
        """Any message from the autopilot: liveness, and a reconnect when the link was dead before it."""
        prev = self._tel.rx_t_ns
        self._tel.rx_t_ns = now
        gap_s = (now - prev) / 1e9 if prev else 0.0
        if self._connected and prev and gap_s > self.cfg.heartbeat_timeout_s:
            self._on_reconnect(gap_s, now)

    def _on_reconnect(self, gap_s: float, now: int) -> None:
        """Heartbeats resumed after a gap (autopilot reboot, cable, radio): its stream rates are
        back to defaults and its mission may have changed, so ask again for both."""
        self._core.counts["reconnects"] += 1
        log.warning("autopilot heard again after %.1f s of silence: re-requesting rates%s", gap_s,
                    " and re-checking the mission" if self._missions.known else "")
        self._commands.start_rate_requests(self.cfg.telemetry_rate_hz, now)
        if self._core.is_ardupilot:
            self._echo_cal.request(now)
        self._missions.start_recheck(now)

    def _on_rc_channels(self, msg: Any, now: int) -> None:
        self._switch.update(self._tel.on_rc_channels(msg, now), now)

    def _on_statustext(self, msg: Any, now: int) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        text = text.rstrip("\x00")
        self._statustexts.append((now, int(msg.severity), text))
        log.info("autopilot: %s", text)

    def _on_command_ack(self, msg: Any, now: int) -> None:
        self._commands.on_ack(msg.command, msg.result, now)

    def _on_param_value(self, msg: Any, now: int) -> None:
        if self._params.on_param_value(msg, now):
            self._echo_cal.on_param_value(now)

    # ------------------------------------------------------------------ periodic

    def tick(self) -> None:
        """Send what is due (companion heartbeat, retries, mission steps). Non-blocking."""
        core = self._core
        now = core.clock()
        if now >= self._next_heartbeat_ns:
            self._next_heartbeat_ns = now + int(HEARTBEAT_PERIOD_S * 1e9)
            core.send(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink2.MAV_STATE_ACTIVE, 3))
        with core.lock:
            self._commands.tick(now)
            self._echo_cal.tick(now)
            self._missions.tick(now)
            alive = self._alive(now)
            if self._was_alive and not alive:
                log.warning("link lost: nothing from the autopilot for %.1f s (or no heartbeat for %.1f s)",
                            self.cfg.heartbeat_timeout_s, max(HEARTBEAT_STATE_MAX_AGE_S, self.cfg.heartbeat_timeout_s))
            self._was_alive = alive

    # ------------------------------------------------------------------ thread

    def start(self) -> None:
        """Start the receive thread (poll + tick); idempotent."""
        self._core.start()

    def close(self) -> None:
        """Release the channels, stop the thread, close the transport and the tlog."""
        if self._core.codec_ready and self._core.target is not None and not self.read_only:
            try:
                self.release()
            except Exception:
                log.exception("release on close failed")
        self._core.close()

    # ------------------------------------------------------------------ handshake

    def connect(self, timeout_s: Optional[float] = None) -> None:
        """Wait for the autopilot heartbeat, identify it, refuse non-ground vehicles, check
        SYSID_MYGCS (ArduPilot), request telemetry rates. UserError naming the problem otherwise."""
        core = self._core
        timeout = self.cfg.connect_timeout_s if timeout_s is None else timeout_s
        core.codec()
        name = core.open().name
        self.tick()
        if not core.wait(lambda: core.target is not None, timeout):
            raise UserError(
                f"no autopilot heartbeat on {name} within {timeout:.1f} s; heard: {self._heard_summary()}; "
                "check the cable, the baud rate, SERIALn_PROTOCOL=2 and the connection string"
            )
        sysid, compid = core.require_target()
        ap_name = mh.AUTOPILOT_NAMES.get(core.autopilot, mh.enum_name("MAV_AUTOPILOT", core.autopilot))
        type_name = mh.enum_name("MAV_TYPE", self._vehicle_type)
        if self._vehicle_type not in mh.GROUND_TYPES:
            raise UserError(
                f"autopilot {sysid}/{compid} on {name} is a {type_name} ({ap_name}), not a ground rover: "
                "refusing to drive it; connect to a Rover (ArduPilot Rover or PX4 rover airframe)"
            )
        log.info("autopilot %s %s at system %d component %d on %s", ap_name, type_name, sysid, compid, name)
        if core.is_ardupilot:
            self._params.check_gcs_sysid(name, self._peer_signs)
            self._params.check_channel_params(name)
        with core.lock:
            self._commands.start_rate_requests(self.cfg.telemetry_rate_hz, core.clock())
        if not core.wait(lambda: self._commands.rates_done, RATE_REQUESTS_BUDGET_S):
            raise UserError(f"autopilot on {name} stopped answering while telemetry rates were requested: check the link")
        with core.lock:
            self._connected = True
            self._was_alive = True
        if core.is_ardupilot:
            self._echo_cal.request(core.clock())
        self.statustext("branchpilot companion connected")

    def _heard_summary(self) -> str:
        counts = self._core.counts
        with self._core.lock:
            parts = [f"{k} x{n}" for k, n in list(self._heard.items())[:8]]
            bad = counts["bad_frames"] + counts["signature_rejects"]
        if counts["signature_rejects"]:
            parts.append(f"{counts['signature_rejects']} frames with a missing or wrong signature (signing key?)")
        elif bad:
            parts.append(f"{bad} chunks of non-MAVLink bytes (wrong baud rate?)")
        return ", ".join(parts) if parts else "nothing"

    # ------------------------------------------------------------------ telemetry

    def _alive(self, now: int) -> bool:
        """A message from the autopilot within heartbeat_timeout_s and its armed/mode state (the heartbeat)
        younger than HEARTBEAT_STATE_MAX_AGE_S (or the timeout, if longer)."""
        rx = self._tel.rx_t_ns
        hb = self._tel.heartbeat_t_ns
        hb_max_ns = max(HEARTBEAT_STATE_MAX_AGE_S, self.cfg.heartbeat_timeout_s) * 1e9
        return bool(hb) and (now - rx) <= self.cfg.heartbeat_timeout_s * 1e9 and (now - hb) <= hb_max_ns

    def telemetry(self) -> Telemetry:
        core = self._core
        now = core.clock()
        with core.lock:
            target = core.target
            return self._tel.snapshot(
                now, self._alive(now),
                autopilot=mh.AUTOPILOT_NAMES.get(core.autopilot, "") if target is not None else "",
                vehicle_type=mh.enum_name("MAV_TYPE", self._vehicle_type) if target is not None else "",
                system_id=target[0] if target is not None else 0)

    # ------------------------------------------------------------------ controls

    def engagement(self) -> Tuple[bool, str]:
        """(allowed, reason): overrides go out only when armed, in an allowed mode, with the RC
        autonomy switch on and the link alive."""
        core = self._core
        now = core.clock()
        with core.lock:  # read the state directly: this runs every loop step, a Telemetry snapshot costs more
            tel = self._tel
            connected = core.target is not None
            return engagement_gate(
                connected=connected, link_alive=connected and self._alive(now), armed=tel.armed, mode=tel.mode,
                allowed_modes=self.cfg.allowed_modes, rc_t_ns=tel.rc_t_ns, now_ns=now,
                rc_timeout_s=self.cfg.heartbeat_timeout_s, switch_channel=self.channels.autonomy_switch_channel,
                switch=self._switch.state())

    def send_controls(self, controls: Controls) -> Controls:
        """Send ``controls`` if engagement allows it, a release otherwise; returns what was sent.

        The range of ``controls`` is the safety layer's to enforce (``firmware_bridge.safety`` clamps them,
        once): here a value outside [-1, 1], or not finite, is refused (a release), never clamped."""
        allowed, reason = self.engagement()
        stamp = controls.t_mono_ns or self._core.clock()
        if self.read_only:
            return Controls(engaged=False, t_mono_ns=stamp)
        steer, throttle = controls.steer, controls.throttle
        finite = math.isfinite(steer) and math.isfinite(throttle)
        in_range = finite and -1.0 <= steer <= 1.0 and -1.0 <= throttle <= 1.0
        target = self._core.target
        if controls.engaged and allowed and in_range and target is not None:
            self._send_frame(drive_frame(self.cfg.control_message, self._core.autopilot, self.channels, target,
                                         steer, throttle))
            sent = Controls(steer=steer, throttle=throttle, engaged=True, t_mono_ns=stamp)
            why = "engaged"
        else:
            self._send_release()
            sent = Controls(engaged=False, t_mono_ns=stamp)
            why = (reason if not allowed else "non-finite controls" if not finite
                   else "controls out of range" if not in_range else "released by the companion")
        self._announce(sent.engaged, why)
        self._last_sent = sent
        return sent

    def send_echo_test(self, steer: float) -> bool:
        """``drive --check``'s actuation echo: one RC override of ``steer`` (in [-1, 1]) with the throttle at its
        trim, sent only while the autopilot is an ArduPilot that reports itself disarmed on a live link (a
        disarmed Rover holds its throttle output at trim or off whatever comes in, and in MANUAL passes the
        steering through: docs/ardupilot.md). Returns whether it was sent; ``release()`` ends the test. Outside
        the engagement gate on purpose: the gate is for driving, this moves the steering of a truck that
        cannot drive."""
        core = self._core
        now = core.clock()
        with core.lock:
            target = core.target
            ok = (target is not None and not self.read_only and self._alive(now) and not self._tel.armed
                  and core.is_ardupilot and math.isfinite(steer) and -1.0 <= steer <= 1.0)
        if not ok or target is None:
            return False
        self._send_frame(drive_frame("rc_override", core.autopilot, self.channels, target, steer, 0.0))
        return True

    def release(self) -> None:
        """Hand the steering and throttle channels back to the radio now (a read-only link never took them)."""
        if self.read_only:
            return
        self._send_release()
        self._announce(False, "released by the companion")
        self._last_sent = Controls(t_mono_ns=self._core.clock())

    def _announce(self, engaged: bool, why: str) -> None:
        """Log every engaged <-> released transition and tell the ground station with STATUSTEXT."""
        was = self._last_sent.engaged
        if engaged and not was:
            log.warning("companion control ENGAGED")
            self.statustext("companion ON: engaged", severity=mavlink2.MAV_SEVERITY_NOTICE)
        elif was and not engaged:
            log.warning("companion control released: %s", why)
            self.statustext(f"companion off: {why}", severity=mavlink2.MAV_SEVERITY_WARNING)
        elif not engaged and why != self._gate_reason:
            log.info("companion control not engaged: %s", why)
        self._gate_reason = why

    def _send_release(self) -> None:
        target = self._core.target
        if target is None or not self._core.codec_ready:
            return
        frame = release_frame(self.cfg.control_message, self._core.autopilot, self.channels, target)
        if frame is not None:
            self._send_frame(frame)

    def _send_frame(self, frame: Frame) -> None:
        packer, values = frame
        self._core.send_packed(packer, *values)

    # ------------------------------------------------------------------ commands

    def _command(self, what: str, command: int, params: Tuple[float, ...], timeout_s: float) -> None:
        core = self._core
        core.require_target()
        since = core.clock()
        with core.lock:
            op = self._commands.start(command, params, core.clock(), timeout_s=max(0.05, timeout_s / COMMAND_ATTEMPTS))
        core.wait(lambda: op.done, timeout_s + 0.1)
        if op.result == MAV_RESULT_ACCEPTED:
            return
        if op.result is None:
            raise UserError(f"{what}: no COMMAND_ACK from the autopilot within {timeout_s:.1f} s: check the link")
        core.wait(lambda: bool(self.statustexts(since)), REASON_GRACE_S)
        reasons = "; ".join(t for _, t in self.statustexts(since)) or "no reason given"
        raise UserError(f"{what} refused by the autopilot ({mh.enum_name('MAV_RESULT', op.result)}): {reasons}")

    def arm(self, arm: bool, timeout_s: float = 3.0) -> None:
        """Arm (True) or disarm (False) with MAV_CMD_COMPONENT_ARM_DISARM; UserError on refusal."""
        self._command("arm" if arm else "disarm", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                      (1.0 if arm else 0.0,), timeout_s)

    def set_mode(self, name: str, timeout_s: float = 3.0) -> None:
        """Set the flight mode by name (e.g. MANUAL, HOLD, AUTO) with MAV_CMD_DO_SET_MODE."""
        self._core.require_target()
        autopilot = self._core.autopilot
        nums = mh.mode_number(autopilot, name)
        if nums is None:
            raise UserError(f"mode {name!r} unknown for this autopilot: use one of {', '.join(mh.mode_names(autopilot))}")
        self._command(f"set mode {name.upper()}", mavlink2.MAV_CMD_DO_SET_MODE,
                      (float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(nums[0]), float(nums[1])), timeout_s)

    # ------------------------------------------------------------------ missions (link_missions.py)

    @property
    def mission_version(self) -> int:
        """Increments whenever a re-check (after a reconnect, or a change MISSION_CURRENT showed) found a
        different mission."""
        return self._missions.version

    @property
    def mission_recheck_pending(self) -> bool:
        """True while the mission is being re-read after a reconnect or a change: don't trust the old one."""
        return self._missions.recheck_pending

    def mission_items(self) -> Optional[List[MissionItem]]:
        """Every item of the last mission read (download or re-check), home (seq 0) included; None before any."""
        return self._missions.items()

    @property
    def mission(self) -> Optional[List[MissionItem]]:
        """The last downloaded mission (navigation items), or None."""
        return self._missions.mission

    def download_mission(self, timeout_s: float = 30.0, navigation_only: bool = True,
                         include_home: bool = False) -> List[MissionItem]:
        """The autopilot's mission in sequence order, ArduPilot's home (seq 0) skipped unless
        ``include_home``: navigation waypoints only, or every item (DO_ commands too) when
        ``navigation_only`` is False."""
        return self._missions.download(timeout_s, navigation_only, include_home)

    def upload_mission(self, items: List[MissionItem], timeout_s: float = 30.0) -> None:
        """Replace the autopilot's mission with ``items``. For ArduPilot a home item (seq 0, the first
        item's position) is put first, as ArduPilot expects and overwrites."""
        self._missions.upload(items, timeout_s)

    # ------------------------------------------------------------------ parameters and ground station (link_gcs.py)

    def read_param(self, name: str, timeout_s: float = 2.0) -> Optional[float]:
        """Autopilot parameter ``name`` (PARAM_REQUEST_READ, retried), or None when it did not answer
        within ``timeout_s`` (ArduPilot does not answer for a name it does not have)."""
        return self._params.read(name, timeout_s)

    def send_named_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (ground stations plot it); ``name`` at most 10 characters."""
        self._gcs.send_named_float(name, value)

    def send_named_int(self, name: str, value: int) -> None:
        self._gcs.send_named_int(name, value)

    def statustext(self, text: str, severity: int = 6) -> None:
        """STATUSTEXT to the ground station; longer than 50 characters goes out in MAVLink 2 chunks."""
        self._gcs.statustext(text, severity)
