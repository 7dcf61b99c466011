"""Realtime scheduling for the drive process (the idea of openpilot's ``config_realtime_process``).

At normal priority the drive loop shares the CPU fairly with everything else on the computer: a
log rotation, the recorder's JPEG writes, a ``pip`` in another shell. Then one step in a few
thousand comes late, and on this 2-core development machine a 2-minute loop at 30 Hz shows one
or two overruns, each an ONNX run whose second thread was scheduled out (measured:
``bench/bench_inference.py``, README "Benchmarks"). ``SCHED_FIFO`` lets the drive thread, and the
threads created after it (onnxruntime's pool, the capture thread, the MAVLink receiver), run as
soon as they are runnable. They sleep between frames, and the kernel's RT throttling
(``/proc/sys/kernel/sched_rt_runtime_us``, 95% by default) still leaves the rest of the system
some time even if one spun.

New threads and processes inherit the policy (``SCHED_RESET_ON_FORK`` would also take it from the
threads, which are clones too). ``drive`` starts no processes; a benchmark's simulated autopilot,
which stands for other hardware, puts itself back on normal scheduling (``normal_scheduling()``).

Needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority (the systemd unit sets
``LimitRTPRIO``). Where it is not permitted, or not Linux, the process says so in one line and
runs at normal priority.
"""
import logging
import os
from typing import Callable

log = logging.getLogger(__name__)


def _noop() -> None:
    return None


def enter_realtime(priority: int) -> Callable[[], None]:
    """SCHED_FIFO at ``priority`` (1..99) for the calling thread and the threads it starts from now on.

    Returns a function that puts the calling thread back on the policy it had (threads started
    meanwhile keep theirs; they end with the drive). ``priority`` 0 does nothing.
    """
    if priority <= 0:
        return _noop
    if not hasattr(os, "sched_setscheduler"):
        log.warning("realtime priority %d: not available on this OS; running at normal priority", priority)
        return _noop
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        log.warning("realtime priority %d not permitted (%s): running at normal priority; allow it with "
                    "LimitRTPRIO=%d in the systemd unit, CAP_SYS_NICE, or set loop.realtime_priority = 0",
                    priority, getattr(exc, "strerror", None) or exc, priority)
        return _noop
    log.info("drive loop at realtime priority SCHED_FIFO %d", priority)

    def restore() -> None:
        try:
            os.sched_setscheduler(0, old_policy, old_param)
        except (OSError, ValueError):
            log.debug("could not restore the scheduling policy", exc_info=True)

    return restore


def normal_scheduling() -> None:
    """Put the calling thread (a process's first thread: the process) back on SCHED_OTHER."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            log.debug("could not reset the scheduling policy", exc_info=True)
