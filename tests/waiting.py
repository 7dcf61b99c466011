"""Waiting in tests: on a condition, with a deadline, as pymavlink's ``recv_match(timeout=)`` does; never a
fixed sleep that hopes the thread, frame, server, file or process line has arrived by then.

    from waiting import wait_until
    wait_until(lambda: len(ap.messages("RC_CHANNELS_OVERRIDE")) >= 10, 2.0, "10 overrides at the autopilot")

Importable from every test folder: pytest puts ``tests/`` on ``sys.path`` for ``tests/conftest.py``.
Standard library only: it runs on the vehicle's Python 3.8 too.
"""
import time
from typing import Any, Callable, Optional, TypeVar

T = TypeVar("T")

# Short against the bounds the tests wait for (0.3-60 s), long enough not to starve the threads they watch.
POLL_S = 0.01


def wait_until(predicate: Callable[[], T], timeout_s: float, what: str, *,
               detail: Optional[Callable[[], Any]] = None, poll_s: float = POLL_S) -> T:
    """Ask ``predicate()`` every ``poll_s`` until it returns something truthy, and return that. Past
    ``timeout_s`` (it is asked once more at the deadline) fail the test with one line naming ``what`` it
    waited for and, with ``detail``, the state ``detail()`` reports then."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        left = deadline - time.monotonic()
        if left <= 0:
            why = "waited %.1f s for %s" % (timeout_s, what)
            raise AssertionError(why if detail is None else "%s; now: %r" % (why, detail()))
        time.sleep(min(poll_s, left))
