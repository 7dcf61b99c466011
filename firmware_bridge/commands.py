"""COMMAND_LONG / COMMAND_ACK handling: retries, the ACK each command waits for, and the telemetry rate
requests (SET_MESSAGE_INTERVAL per message, REQUEST_DATA_STREAM for those refused).

Non-blocking, like the rest of the link's wire logic: ``start``, ``on_ack`` and ``tick`` change state,
``VehicleLink`` waits on it. Not thread-safe: the link calls it under its own lock.
"""
import logging
from typing import Callable, Dict, List, Optional, Tuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_bridge import mavlink_helpers as mh

log = logging.getLogger(__name__)

# Per-attempt ACK wait and attempts for COMMAND_LONG. ArduPilot answers within one 50 Hz GCS loop;
# 0.5 s also covers a 57600-baud telemetry radio's buffering. 3 attempts = MAVLink command protocol practice.
COMMAND_ACK_TIMEOUT_S = 0.5
COMMAND_ATTEMPTS = 3
# Battery state changes over minutes; 1 Hz is plenty and keeps a 57600 radio free for the rest.
SYS_STATUS_RATE_HZ = 1.0

MAV_RESULT_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS

# (message id, MAV_DATA_STREAM used by REQUEST_DATA_STREAM when SET_MESSAGE_INTERVAL is refused).
# Streams per ArduPilot GCS_Common: POSITION carries GLOBAL_POSITION_INT, EXTENDED_STATUS carries
# SYS_STATUS and GPS_RAW_INT, RC_CHANNELS carries RC_CHANNELS and SERVO_OUTPUT_RAW, EXTRA2 carries VFR_HUD.
TELEMETRY_MESSAGES = (
    (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink2.MAV_DATA_STREAM_POSITION),
    (mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS),
    (mavlink2.MAVLINK_MSG_ID_VFR_HUD, mavlink2.MAV_DATA_STREAM_EXTRA2),
    (mavlink2.MAVLINK_MSG_ID_RC_CHANNELS, mavlink2.MAV_DATA_STREAM_RC_CHANNELS),
    (mavlink2.MAVLINK_MSG_ID_SYS_STATUS, mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS),
    # Its item count tells a mission changed by a ground station while we drive (1 Hz, as SYS_STATUS).
    (mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT, mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS),
    # The servo outputs: the actuation echo of what the companion sends (firmware_bridge/echo.py). ArduPilot's
    # RC_CHANNELS stream carries SERVO_OUTPUT_RAW beside RC_CHANNELS.
    (mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, mavlink2.MAV_DATA_STREAM_RC_CHANNELS),
)
# Longest the rate requests can take: every message's every attempt timed out, plus a margin.
RATE_REQUESTS_BUDGET_S = len(TELEMETRY_MESSAGES) * COMMAND_ACK_TIMEOUT_S * COMMAND_ATTEMPTS + 1.0


class CommandOp:
    """One COMMAND_LONG waiting for its COMMAND_ACK, with retries (confirmation counts up)."""

    def __init__(self, command: int, params: Tuple[float, ...], timeout_s: float, attempts: int) -> None:
        self.command = command
        self.params = tuple(params) + (0.0,) * (7 - len(params))
        self.timeout_ns = int(timeout_s * 1e9)
        self.attempts = attempts
        self.sent = 0
        self.sent_ns = 0
        self.result: Optional[int] = None  # MAV_RESULT; None while waiting, and after the last attempt timed out
        self.done = False


class _RateRequests:
    """SET_MESSAGE_INTERVAL for each telemetry message in turn (COMMAND_ACK does not say which
    message it answers, so one at a time); REQUEST_DATA_STREAM for those refused."""

    def __init__(self, items: Tuple[Tuple[int, float, int], ...]) -> None:
        self.items = list(items)  # (msg id, rate_hz, stream id)
        self.index = 0
        self.op: Optional[CommandOp] = None
        self.accepted: List[int] = []
        self.fallback_streams: Dict[int, float] = {}
        self.done = False


class Commands:
    """Commands in flight (one per MAV_CMD: a COMMAND_ACK names only the command) and the rate requests.

    ``send(msg)`` puts a message on the wire; ``target()`` is the autopilot's (system, component);
    ``on_rates_done()`` wakes whoever waits for the rate requests.
    """

    def __init__(self, send: Callable[[object], None], target: Callable[[], Tuple[int, int]],
                 on_rates_done: Callable[[], None]) -> None:
        self._send = send
        self._target = target
        self._on_rates_done = on_rates_done
        self._ops: Dict[int, CommandOp] = {}
        self._rates: Optional[_RateRequests] = None

    @property
    def rates_done(self) -> bool:
        return self._rates is not None and self._rates.done

    def start(self, command: int, params: Tuple[float, ...], now: int, timeout_s: float = COMMAND_ACK_TIMEOUT_S,
              attempts: int = COMMAND_ATTEMPTS) -> CommandOp:
        op = CommandOp(command, params, timeout_s, attempts)
        self._ops[command] = op
        self._send_op(op, now)
        return op

    def _send_op(self, op: CommandOp, now: int) -> None:
        ts, tc = self._target()
        self._send(mavlink2.MAVLink_command_long_message(ts, tc, op.command, op.sent, *op.params))
        op.sent += 1
        op.sent_ns = now

    def on_ack(self, command: int, result: int, now: int) -> None:
        op = self._ops.get(command)
        if op is None or op.done:
            return
        if result == MAV_RESULT_IN_PROGRESS:
            op.sent_ns = now  # still working: restart its timeout
            return
        op.result = int(result)
        op.done = True
        self._advance_rates(now)

    def tick(self, now: int) -> None:
        """Retry what timed out; give up (result None) after the last attempt."""
        for op in list(self._ops.values()):
            if not op.done and now - op.sent_ns >= op.timeout_ns:
                if op.sent >= op.attempts:
                    op.done = True
                else:
                    self._send_op(op, now)
        self._advance_rates(now)

    def start_rate_requests(self, rate_hz: float, now: int) -> None:
        """Ask for every TELEMETRY_MESSAGES stream at ``rate_hz`` (SYS_STATUS and MISSION_CURRENT at 1 Hz)."""
        slow = (mavlink2.MAVLINK_MSG_ID_SYS_STATUS, mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT)
        items = tuple((mid, SYS_STATUS_RATE_HZ if mid in slow else rate_hz, stream)
                      for mid, stream in TELEMETRY_MESSAGES)
        self._rates = _RateRequests(items)
        self._advance_rates(now)

    def _advance_rates(self, now: int) -> None:
        rr = self._rates
        if rr is None or rr.done:
            return
        while True:
            if rr.op is not None and not rr.op.done:
                return
            if rr.op is not None:
                mid, rate, stream = rr.items[rr.index]
                if rr.op.result == MAV_RESULT_ACCEPTED:
                    rr.accepted.append(mid)
                else:
                    rr.fallback_streams[stream] = max(rr.fallback_streams.get(stream, 0.0), rate)
                    log.info("SET_MESSAGE_INTERVAL %s %s: falling back to REQUEST_DATA_STREAM",
                             mavlink2.mavlink_map[mid].msgname,
                             "timed out" if rr.op.result is None else mh.enum_name("MAV_RESULT", rr.op.result))
                rr.index += 1
                rr.op = None
            if rr.index >= len(rr.items):
                ts, tc = self._target()
                for stream, rate in rr.fallback_streams.items():
                    self._send(mavlink2.MAVLink_request_data_stream_message(ts, tc, stream, max(1, int(round(rate))), 1))
                rr.done = True
                self._on_rates_done()
                return
            mid, rate, _ = rr.items[rr.index]
            rr.op = CommandOp(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (mid, 1e6 / rate), COMMAND_ACK_TIMEOUT_S,
                              COMMAND_ATTEMPTS)
            self._ops[rr.op.command] = rr.op
            self._send_op(rr.op, now)
