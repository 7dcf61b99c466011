"""One ONNX Runtime call for several lockstep benchmark episodes at once (``sitl bench --batch N``).

Role: the benchmark's lever on inference cost. In the closed loop on this machine's CPU the bundled CIL
model took 1.22-1.48 ms a frame one frame at a time and 0.72-0.88 ms a frame in batches of 6 (one thread;
docs/sim_world.md, "The full protocol"): the weights are read once per call, not once per frame.

``run_batched`` runs a group of episodes, each in its own thread with its own ``LockstepEpisode`` (own
clock, autopilot, drive loop), and hands each a ``BatchClient`` as its policy. The threads take turns
like coroutines: exactly one runs at a time; at ``predict`` it queues its frame and hands the turn to the
next episode that has not queued one yet, in a fixed order; the last to queue runs the whole batch and
hands the turn back to the first. So the episodes never run at the same time (no contention for the
interpreter lock or the caches: one core per process, as ``--jobs`` assumes), the schedule does not
depend on the operating system's, and the episodes share nothing but the session.

Results equal those of one call per frame exactly where the model's batch rows do not depend on each
other to the last bit: ``rows_exact`` checks that once per policy on random inputs (true for the
bundled models and ONNX Runtime's CPU kernels measured here); ``sitl bench`` records it in its report
and warns where it is false (the outcomes are then this batching's, the same for every --jobs).
"""
import logging
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from inference.policy import checked_inputs
from inference.types import CommandCode, Prediction

log = logging.getLogger(__name__)

Request = Tuple[np.ndarray, float, int]  # (model input, speed m/s, command code)


class BatchedPolicy:
    """Gathers the ``predict`` calls of episode threads that take turns into one session run (module doc)."""

    def __init__(self, policy, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.policy = policy
        self.meta = policy.meta
        self.session = policy.session
        self._clock = clock
        outs = {o.name for o in self.session.get_outputs()}
        self._out_names = ["controls", "speed_pred"] + (["branches"] if getattr(policy, "has_branches", False)
                                                        and "branches" in outs else [])
        ins = {i.name: i.type for i in self.session.get_inputs()}
        self._image_dtype = np.float16 if ins.get("image") == "tensor(float16)" else np.float32
        self._cond = threading.Condition()
        self._live: List[int] = []  # client ids still running, in turn order
        self._turn: Optional[int] = None  # the client that may run now
        self._pending: Dict[int, Request] = {}
        self._results: Dict[int, Prediction] = {}
        self._share_cpu_s: Dict[int, float] = {}  # per client: its part of the batches' CPU time
        self._error: Optional[BaseException] = None
        self.batches = 0
        self.frames = 0

    def client(self) -> "BatchClient":
        """A new episode's policy; clients take turns in the order they were made."""
        with self._cond:
            cid = len(self._share_cpu_s) + 1
            self._share_cpu_s[cid] = 0.0
            self._live.append(cid)
            if self._turn is None:
                self._turn = cid
            return BatchClient(self, cid)

    # ------------------------------------------------------------------ turns (all with the lock held)

    def _wait_turn(self, cid: int) -> None:
        while self._turn != cid and self._error is None:
            self._cond.wait()
        if self._error is not None:
            raise RuntimeError("the batched policy failed in another episode") from self._error

    def _pass_turn(self, after: int, client: "BatchClient") -> None:
        """Hand the turn on from ``after``: to the next live episode without a queued frame, or, when every
        live episode has one queued, run the batch here and start the next round with the first."""
        if not self._live:
            self._turn = None
            return
        later = [c for c in self._live if c > after] + [c for c in self._live if c <= after]
        nxt = next((c for c in later if c not in self._pending), None)
        if nxt is None:
            self._run_pending(client)
            nxt = self._live[0]
        self._turn = nxt
        self._cond.notify_all()

    def _run_pending(self, client: "BatchClient") -> None:
        reqs = sorted(self._pending.items())  # by client id: the same stacking whatever happened before
        self._pending = {}
        t_cpu = time.thread_time()
        try:
            preds = self._run(reqs)
        except BaseException as exc:  # every waiting episode must learn of it, not wait for ever
            self._error = exc
            self._cond.notify_all()
            raise
        cpu = time.thread_time() - t_cpu
        client.ran_cpu_s += cpu
        for (cid, _), pred in zip(reqs, preds):
            self._results[cid] = pred
            self._share_cpu_s[cid] += cpu / len(reqs)
        self.batches += 1
        self.frames += len(reqs)

    def _run(self, reqs: Sequence[Tuple[int, Request]]) -> List[Prediction]:
        images = np.stack([r[1][0] for r in reqs]).astype(self._image_dtype, copy=False)
        speed = np.array([[r[1][1]] for r in reqs], np.float32)
        command = np.array([r[1][2] for r in reqs], np.int64)
        t0 = time.perf_counter()
        out = self.session.run(self._out_names, {"image": images, "speed": speed, "command": command})
        dt = (time.perf_counter() - t0) / len(reqs)  # each frame's share of the run
        now = self._clock()
        preds = []
        for i, (_, (_, _, code)) in enumerate(reqs):
            c = out[0][i].reshape(-1)
            branches = out[2][i].reshape(4, 3) if len(out) > 2 and out[2][i].size == 12 else None
            preds.append(Prediction(steer=float(c[0]), gas=float(c[1]), brake=float(c[2]),
                                    speed_pred_mps=float(out[1][i].reshape(-1)[0]), branch=self.meta.branch_of(code),
                                    t_mono_ns=now, inference_s=dt, branches=branches))
        return preds

    # ------------------------------------------------------------------ the client's calls

    def _start(self, client: "BatchClient") -> None:
        with self._cond:
            self._wait_turn(client.id)

    def _predict(self, client: "BatchClient", image: np.ndarray, speed_mps: float, command: CommandCode) -> Prediction:
        code, speed = checked_inputs(self.meta, image, speed_mps, command)  # before anything is queued
        with self._cond:
            if self._error is not None:
                raise RuntimeError("the batched policy failed in another episode") from self._error
            self._pending[client.id] = (np.array(image, copy=True), speed, code)
            self._pass_turn(client.id, client)
            self._wait_turn(client.id)
            return self._results.pop(client.id)

    def _leave(self, client: "BatchClient") -> None:
        with self._cond:
            self._live.remove(client.id)
            self._pending.pop(client.id, None)
            if self._turn == client.id or self._turn is None:
                self._pass_turn(client.id, client)
            self._cond.notify_all()


class BatchClient:
    """One episode's policy (``inference.interfaces.DrivePolicy``): ``meta`` and ``predict``."""

    def __init__(self, owner: BatchedPolicy, cid: int) -> None:
        self.owner, self.id = owner, cid
        self.meta = owner.meta
        self.ran_cpu_s = 0.0  # CPU seconds this episode's thread spent running batches (for all of them)

    def start(self) -> None:
        """Wait for this episode's first turn."""
        self.owner._start(self)

    def predict(self, image: np.ndarray, speed_mps: float, command: CommandCode) -> Prediction:
        return self.owner._predict(self, image, speed_mps, command)

    def done(self) -> None:
        """The episode ends: the others no longer wait for it."""
        self.owner._leave(self)

    def cpu_s(self) -> float:
        """This thread's CPU seconds with the batches counted by share: the thread's own time, less what it
        spent on the others' frames, plus its part of every batch it was in."""
        return time.thread_time() - self.ran_cpu_s + self.owner._share_cpu_s.get(self.id, 0.0)


def rows_exact(policy, batch: int = 6, seed: int = 0) -> bool:
    """Do a batch's rows equal the single-frame runs bit for bit (random inputs, every command)?"""
    rng = np.random.default_rng(seed)
    shape = tuple(policy.meta.image_shape)
    session = policy.session
    names = [o.name for o in session.get_outputs() if o.name in ("controls", "speed_pred", "branches")]
    dtype = np.float16 if {i.name: i.type for i in session.get_inputs()}.get("image") == "tensor(float16)" \
        else np.float32
    images = rng.standard_normal((batch,) + shape).astype(dtype)
    speed = rng.uniform(0.0, 3.0, (batch, 1)).astype(np.float32)
    command = np.array([2 + i % 4 for i in range(batch)], np.int64)
    whole = session.run(names, {"image": images, "speed": speed, "command": command})
    for i in range(batch):
        one = session.run(names, {"image": images[i:i + 1], "speed": speed[i:i + 1], "command": command[i:i + 1]})
        if not all(np.array_equal(w[i:i + 1], o) for w, o in zip(whole, one)):
            return False
    return True


def run_batched(make_episode: Callable[[object, int], object], count: int, policy,
                cpu_clock_attr: str = "cpu_time") -> List[Tuple[object, object]]:
    """Run ``count`` episodes taking turns on one ``BatchedPolicy`` over ``policy``; ``make_episode(client,
    k)`` builds the k-th episode with ``client`` as its policy (an object with ``run()``). Returns (episode,
    its ``run()`` result) in order, or raises the first episode's exception."""
    batched = BatchedPolicy(policy)
    clients = [batched.client() for _ in range(count)]
    results: List[Optional[Tuple[object, object]]] = [None] * count
    errors: List[Optional[BaseException]] = [None] * count

    def work(k: int) -> None:
        client = clients[k]
        try:
            client.start()
            ep = make_episode(client, k)
            setattr(ep, cpu_clock_attr, client.cpu_s)
            results[k] = (ep, ep.run())
        except BaseException as exc:  # re-raised in the caller's thread below
            errors[k] = exc
        finally:
            client.done()

    threads = [threading.Thread(target=work, args=(k,), name="episode-%d" % k, daemon=True) for k in range(count)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    first = next((e for e in errors if e is not None and not isinstance(e, RuntimeError)), None) or \
        next((e for e in errors if e is not None), None)
    if first is not None:
        raise first
    log.debug("batched %d episodes: %d runs, %.1f frames a run", count, batched.batches,
              batched.frames / max(1, batched.batches))
    return results  # type: ignore[return-value]
