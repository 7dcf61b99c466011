"""Realtime scheduling for the drive process (the idea of openpilot's ``config_realtime_process``).

At normal priority the drive loop shares the CPU fairly with everything else on the computer: a
log rotation, the recorder's JPEG writes, a ``pip`` in another shell. Then now and then a step comes
late: an ONNX run whose second thread was scheduled out is an overrun (``bench/bench_inference.py``
counts them; the figures are in the README's "Benchmarks"). ``SCHED_FIFO`` lets the drive thread, and the
threads created after it (onnxruntime's pool, the capture thread, the MAVLink receiver), run as
soon as they are runnable. They sleep between frames, and the kernel's RT throttling
(``/proc/sys/kernel/sched_rt_runtime_us``, 95% by default) still leaves the rest of the system
some time even if one spun.

New threads and processes inherit the policy (``SCHED_RESET_ON_FORK`` would also take it from the
threads, which are clones too). ``drive`` starts no processes; a benchmark's simulated autopilot,
which stands for other hardware, puts itself back on normal scheduling (``normal_scheduling()``).

Needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority (the systemd unit sets
``LimitRTPRIO``). Where it is not permitted, or not Linux, the process says so in one line (once the
loop starts) and runs at normal priority.
"""
import logging
import os
import sys
from typing import Optional, Tuple

log = logging.getLogger(__name__)

# os.sched_setscheduler and SCHED_FIFO exist on Linux (the TX2, every CI machine) and not on macOS/Windows.
_POSIX_SCHED = sys.platform.startswith("linux")


class Scheduling:
    """What ``enter_realtime`` did: ``active`` (SCHED_FIFO is on), ``refused`` (why not, one line; empty
    when it is on or was not asked for), and ``restore()``, which puts the calling thread back on the
    policy it had (threads started meanwhile keep theirs; they end with the drive)."""

    def __init__(self, priority: int) -> None:
        self.priority = priority
        self.active = False
        self.refused = ""
        self._old: Optional[Tuple[int, os.sched_param]] = None  # (policy, param) to restore

    def restore(self) -> None:
        if self._old is None:
            return
        try:
            os.sched_setscheduler(0, *self._old)
        except (OSError, ValueError):
            log.debug("could not restore the scheduling policy", exc_info=True)
        self._old = None
        self.active = False


def enter_realtime(priority: int) -> Scheduling:
    """SCHED_FIFO at ``priority`` (1..99) for the calling thread and the threads it starts from now on.

    Nothing is logged here: the caller reports ``refused`` once the drive really starts, so a bad model
    or camera still fails with its one line. ``priority`` 0 does nothing.
    """
    sched = Scheduling(priority)
    if priority <= 0:
        return sched
    if not _POSIX_SCHED:
        sched.refused = "realtime priority %d: not available on this OS; running at normal priority" % priority
        return sched
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        sched.refused = ("realtime priority %d not permitted (%s): running at normal priority; allow it with "
                         "LimitRTPRIO=%d in the systemd unit, CAP_SYS_NICE, or set loop.realtime_priority = 0"
                         % (priority, (exc.strerror if isinstance(exc, OSError) else None) or exc, priority))
        return sched
    sched._old = old
    sched.active = True
    return sched


def report(sched: Scheduling) -> None:
    """One log line: the realtime priority in force, or why there is none."""
    if sched.refused:
        log.warning("%s", sched.refused)
    elif sched.active:
        log.info("drive loop at realtime priority SCHED_FIFO %d", sched.priority)


def normal_scheduling() -> None:
    """Put the calling thread (a process's first thread: the process) back on SCHED_OTHER."""
    if _POSIX_SCHED:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            log.debug("could not reset the scheduling policy", exc_info=True)
