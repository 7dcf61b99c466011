"""SimAutopilot, The parameter protocol: list, read by name or index, set (the values live in sitl/params.py).

A mixin of ``SimAutopilot`` (sitl/autopilot/core.py): its methods use the state that ``SimAutopilot.__init__`` sets up.
"""
import logging
import math
from collections import deque

from sitl.autopilot.base import _PARAMS_PER_STEP, _Link

log = logging.getLogger("sitl.autopilot")


class ParametersSide:
    """See the module docstring."""

    # ------------------------------------------------------------------ parameters

    def _param_value(self, link: _Link, name: str) -> None:
        link.mav.param_value_send(name.encode("ascii"), self.params[name], self.params.type_of(name),
                                  len(self.params), self.params.index_of(name))

    def _on_param_request_list(self, link: _Link, msg, now: int) -> None:
        link.param_queue = deque(range(len(self.params)))

    def _param_trickle(self, link: _Link) -> None:
        for _ in range(min(_PARAMS_PER_STEP, len(link.param_queue))):
            name = self.params.name_at(link.param_queue.popleft())
            if name is not None:
                self._param_value(link, name)

    @staticmethod
    def _param_name(raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return raw.split("\x00", 1)[0].strip()

    def _on_param_request_read(self, link: _Link, msg, now: int) -> None:
        if msg.param_index >= 0:
            name = self.params.name_at(msg.param_index)
        else:
            name = self._param_name(msg.param_id)
        if name is not None and name in self.params:
            self._param_value(link, name)

    def _on_param_set(self, link: _Link, msg, now: int) -> None:
        name = self._param_name(msg.param_id)
        if name not in self.params or not math.isfinite(msg.param_value):
            return  # ArduPilot ignores an unknown parameter (the sender times out)
        self.params.set(name, msg.param_value)
        log.info("param %s = %s (from %d)", name, self.params[name], msg.get_srcSystem())
        for other in self.links:  # ArduPilot tells every link
            self._param_value(other, name)
