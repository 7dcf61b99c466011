"""Progress of a long loop (a training epoch's batches) on stderr.

On a terminal it is tqdm's live bar (the train extra installs tqdm; without it, a one-line bar of our own).
Anywhere else (a log file, systemd's journal, a CI log, a pipe) a bar's carriage returns pile up into one
unreadable line, so it prints plain lines instead, one at most every ``every_s`` seconds and one at the end
when there were any: ``epoch 3/10: 120/480 batch (25%), 12 s, about 37 s left, loss=0.1234``.
"""
import sys
import time
from typing import Any, Callable, Dict, Iterable, Iterator, Optional, TextIO

# A plain line every 30 s: a 20-minute epoch logs 40 lines, a 10-second one none (its end is logged anyway).
DEFAULT_EVERY_S = 30.0


class Progress:
    """Iterate ``iterable`` (``total`` items) and show its progress; ``set_postfix`` and ``close`` as tqdm's."""

    def __init__(self, iterable: Iterable, total: Optional[int], desc: str, enabled: bool = True,
                 stream: Optional[TextIO] = None, every_s: Optional[float] = None, unit: str = "it",
                 clock: Callable[[], float] = time.monotonic):
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled, self.clock = enabled, clock
        self.every_s = DEFAULT_EVERY_S if every_s is None else every_s
        self.n = 0
        self.postfix: Dict[str, Any] = {}
        self.t0 = self.clock()
        self.last_line = self.t0
        self.lines = 0
        self._bar = None
        self._own_bar = False
        self.closed = False
        if enabled and _isatty(self.stream):
            try:
                from tqdm import tqdm
            except ImportError:
                self._own_bar = True
            else:
                self._bar = tqdm(total=total, desc=desc, file=self.stream, leave=False, unit=unit)

    def __iter__(self) -> Iterator:
        for item in self.iterable:
            yield item
            self.update()

    def update(self, n: int = 1) -> None:
        self.n += n
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
        elif self._own_bar:
            self.stream.write("\r" + self._text() + " " * 4)
            self.stream.flush()
        elif self.clock() - self.last_line >= self.every_s:
            self._line()

    def set_postfix(self, **values: Any) -> None:
        self.postfix = dict(values)
        if self._bar is not None:
            self._bar.set_postfix(**values)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self._bar is not None:
            self._bar.close()
        elif self._own_bar:
            self.stream.write("\r" + " " * (len(self._text()) + 4) + "\r")
            self.stream.flush()
        elif self.enabled and self.lines:
            self._line(done=True)

    def _line(self, done: bool = False) -> None:
        self.stream.write(self._text(done) + "\n")
        self.stream.flush()
        self.last_line = self.clock()
        self.lines += 1

    def _text(self, done: bool = False) -> str:
        elapsed = self.clock() - self.t0
        if self.total:
            text = "%s: %d/%d %s (%d%%), %.0f s" % (self.desc, self.n, self.total, self.unit,
                                                   100 * self.n // self.total, elapsed)
            if not done and 0 < self.n < self.total:
                text += ", about %.0f s left" % (elapsed / self.n * (self.total - self.n))
        else:
            text = "%s: %d %s, %.0f s" % (self.desc, self.n, self.unit, elapsed)
        if done:
            text += ", done"
        if self.postfix:
            text += ", " + ", ".join("%s=%s" % kv for kv in self.postfix.items())
        return text


def _isatty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False
