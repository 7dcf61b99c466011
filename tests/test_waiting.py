"""tests/waiting.py: the tests' one way to wait for something."""
import threading
import time

import pytest
from waiting import wait_until


def test_returns_the_first_truthy_value_as_soon_as_it_holds():
    box = []
    threading.Timer(0.05, lambda: box.append("frame 7")).start()
    t0 = time.monotonic()
    assert wait_until(lambda: box and box[0], 5.0, "the frame") == "frame 7"
    assert time.monotonic() - t0 < 4.0  # it did not sit out the deadline


def test_fails_naming_what_it_waited_for_and_the_state_then():
    t0 = time.monotonic()
    with pytest.raises(AssertionError, match=r"^waited 0\.2 s for the autopilot's heartbeat; now: 'silent'$"):
        wait_until(lambda: False, 0.2, "the autopilot's heartbeat", detail=lambda: "silent")
    assert time.monotonic() - t0 >= 0.2


def test_asks_once_more_at_the_deadline():
    asked = []

    def late():
        asked.append(time.monotonic())
        return len(asked) > 1  # true on the second question, which a 1 s poll puts at the deadline

    assert wait_until(late, 0.1, "the second question", poll_s=1.0)
    assert 0.05 < asked[1] - asked[0] < 0.9  # at the 0.1 s deadline, not after the whole 1 s poll
