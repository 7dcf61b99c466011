"""inference/realtime.py: SCHED_FIFO for the drive process where permitted, one line and normal priority where not."""
import logging
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from inference import realtime

FIFO = getattr(os, "SCHED_FIFO", None)
RESET = getattr(os, "SCHED_RESET_ON_FORK", 0)
ROOT = str(Path(__file__).resolve().parents[2])


def _in_thread(fn):
    """Run ``fn`` in a thread of its own, so the test runner's thread never changes policy."""
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            out["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join(30)
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_priority_zero_changes_nothing(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: calls.append(a), raising=False)
    sched = realtime.enter_realtime(0)
    sched.restore()
    assert calls == [] and not sched.active and not sched.refused


def test_not_permitted_is_one_warning_and_normal_priority(monkeypatch, caplog):
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: 0, raising=False)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: None, raising=False)
    with caplog.at_level(logging.INFO, logger="inference.realtime"):
        sched = realtime.enter_realtime(10)
        assert caplog.records == []  # nothing yet: drive reports it once everything opened
        realtime.report(sched)
    sched.restore()  # a no-op, does not raise
    assert not sched.active
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "not permitted" in msgs[0] and "LimitRTPRIO=10" in msgs[0]
    assert "\n" not in msgs[0] and caplog.records[0].levelno == logging.WARNING


def _permitted() -> bool:
    if FIFO is None:
        return False

    def probe():
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        try:
            os.sched_setscheduler(0, FIFO, os.sched_param(1))
        except OSError:
            return False
        os.sched_setscheduler(0, *old)
        return True

    return _in_thread(probe)


@pytest.mark.skipif(not _permitted(), reason="SCHED_FIFO not permitted here (needs root or RLIMIT_RTPRIO)")
def test_fifo_for_the_thread_and_its_threads_not_for_children_and_restored():
    def body():
        before = os.sched_getscheduler(0)
        sched = realtime.enter_realtime(5)
        assert sched.active and not sched.refused
        mine = os.sched_getscheduler(0) & ~RESET
        prio = os.sched_getparam(0).sched_priority
        inherited = {}
        t = threading.Thread(target=lambda: inherited.setdefault("policy", os.sched_getscheduler(0) & ~RESET))
        t.start()
        t.join()
        code = ("import os, sys; a = os.sched_getscheduler(0); sys.path.insert(0, %r); "
                "from inference.realtime import normal_scheduling; normal_scheduling(); "
                "print(a, os.sched_getscheduler(0))" % ROOT)
        child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               check=True).stdout.split()
        sched.restore()
        return before, mine, prio, inherited["policy"], [int(x) for x in child], os.sched_getscheduler(0)

    before, mine, prio, inherited, child, after = _in_thread(body)
    assert mine == FIFO and prio == 5
    assert inherited == FIFO  # threads started afterwards (onnxruntime's pool, capture, MAVLink) inherit it
    assert child == [FIFO, os.SCHED_OTHER]  # a child inherits it too, and can put itself back
    assert after == before
