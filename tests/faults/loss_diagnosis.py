"""Why does the 30 % loss row sometimes release for stale telemetry? (issue 27 item 10: "in one of four runs
with 30 % packet loss, 5 releases for telemetry 0.84 s old under load: find out whether that is right").

Runs the fault matrix's 30 % loss row ``--runs`` times, optionally with ``--burn N`` processes spinning on
the CPU, and for every step that did not drive records three clocks of the velocity telemetry that the
stale-telemetry rule judges:

- sent:      when the endpoint last put a GLOBAL_POSITION_INT or VFR_HUD on the wire (after its own loss),
- received:  when the bridge's receive thread last decoded one (Telemetry.velocity_t_ns),
- judged:    when the drive loop judged it.

A release whose sent-gap exceeds the limit is the loss itself (then the release is what the rule is for); one
whose sent-gap is small but whose received-gap is large is the receive thread starved (the telemetry really
was that old for the companion: right, too); one where both are small would be a bug of the rule.

    PYTHONPATH=$PWD .venv/bin/python tests/faults/loss_diagnosis.py --runs 4 --burn 2
"""
import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fault_endpoint import FaultEndpoint  # noqa: E402
from fault_rig import DriveRig  # noqa: E402

VELOCITY = ("GLOBAL_POSITION_INT", "VFR_HUD")


class TimedEndpoint(FaultEndpoint):
    """Notes when each velocity message really left (not dropped by the endpoint's own loss)."""

    def __init__(self, *a, **kw) -> None:
        self.velocity_sent = []
        self._pending = None
        super().__init__(*a, **kw)

    def send(self, msg) -> None:
        self._pending = msg.get_type()
        super().send(msg)
        self._pending = None

    def _out(self, data: bytes) -> None:
        before = self.frames_out
        super()._out(data)
        if self.frames_out > before and self._pending in VELOCITY:
            self.velocity_sent.append(time.monotonic())


def _burn(stop) -> None:
    while not stop.is_set():
        sum(i * i for i in range(10000))


def one_run(seed: int) -> dict:
    import fault_rig

    fault_rig.FaultEndpoint = TimedEndpoint  # the rig builds its endpoint by this name
    rig = DriveRig()
    try:
        rig.wait_engaged()
        rig.settle(0.3)
        rig.ep.rng.seed(seed)
        rig.ep.drop_out = rig.ep.drop_in = 0.3
        t0 = time.monotonic()
        judged = []
        step = rig.loop.step

        def spy():
            r = step()
            if not r.sent.engaged and time.monotonic() > t0:
                tel = rig.link.telemetry()
                now = time.monotonic()
                sent = [t for t in rig.ep.velocity_sent if t <= now]
                judged.append({"t_s": round(now - t0, 3), "reason": r.reason,
                               "judged_age_s": round(r.telemetry_age_s, 3),
                               "received_gap_s": round((tel.t_mono_ns - tel.velocity_t_ns) / 1e9, 3),
                               "sent_gap_s": round(now - sent[-1], 3) if sent else None})
            return r

        rig.loop.step = spy
        time.sleep(10.0)
        return {"seed": seed, "releases": judged,
                "max_sent_gap_s": round(max(b - a for a, b in zip(rig.ep.velocity_sent, rig.ep.velocity_sent[1:])
                                            if a > t0), 3)}
    finally:
        rig.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--burn", type=int, default=0, help="processes spinning on the CPU meanwhile")
    args = ap.parse_args()
    stop = multiprocessing.Event()
    burners = [multiprocessing.Process(target=_burn, args=(stop,), daemon=True) for _ in range(args.burn)]
    for b in burners:
        b.start()
    try:
        for i in range(args.runs):
            print(json.dumps(one_run(17 + i)), flush=True)
    finally:
        stop.set()


if __name__ == "__main__":
    main()
