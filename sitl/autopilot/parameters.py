"""SimAutopilot, the parameter protocol: list, read by name or index, set (the values live in sitl/params.py).

Owns each link's queue of parameters still to stream after PARAM_REQUEST_LIST (trickled a few per step,
as ArduPilot does); reads and sets the core's parameters and answers on the core's links.
"""
import logging
import math
from collections import deque
from typing import Deque, Dict

from sitl.autopilot.base import _PARAMS_PER_STEP, Core, _Link

log = logging.getLogger("sitl.autopilot")


class Parameters:
    """See the module docstring."""

    def __init__(self, core: Core) -> None:
        self._core = core
        self._queues: Dict[_Link, Deque[int]] = {}

    def attach(self, link: _Link) -> None:
        self._queues[link] = deque()

    def _param_value(self, link: _Link, name: str) -> None:
        params = self._core.params
        link.mav.param_value_send(name.encode("ascii"), params[name], params.type_of(name),
                                  len(params), params.index_of(name))

    def on_request_list(self, link: _Link, msg, now: int) -> None:
        self._queues[link] = deque(range(len(self._core.params)))

    def trickle(self, link: _Link) -> None:
        """Send the next few parameters of a list request (called once per step and link)."""
        queue = self._queues[link]
        for _ in range(min(_PARAMS_PER_STEP, len(queue))):
            name = self._core.params.name_at(queue.popleft())
            if name is not None:
                self._param_value(link, name)

    @staticmethod
    def _param_name(raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return raw.split("\x00", 1)[0].strip()

    def on_request_read(self, link: _Link, msg, now: int) -> None:
        params = self._core.params
        if msg.param_index >= 0:
            name = params.name_at(msg.param_index)
        else:
            name = self._param_name(msg.param_id)
        if name is not None and name in params:
            self._param_value(link, name)

    def on_set(self, link: _Link, msg, now: int) -> None:
        params = self._core.params
        name = self._param_name(msg.param_id)
        if name not in params or not math.isfinite(msg.param_value):
            return  # ArduPilot ignores an unknown parameter (the sender times out)
        params.set(name, msg.param_value)
        log.info("param %s = %s (from %d)", name, params[name], msg.get_srcSystem())
        for other in self._core.links:  # ArduPilot tells every link
            self._param_value(other, name)
