"""``sitl bench --jobs N``: one worker process (``python -m sitl.bench_worker``; the parent's side is
``sitl.bench.run_groups``).

Role: run groups of benchmark episodes (``sitl.bench.episode_groups``) for the parent. The worker reads its
``EpisodeRunner`` settings, then one group at a time, from stdin and answers each with the group's results
on stdout, as length-prefixed pickles (``sitl.bench.write_frame``). The parent hands the next group to
whichever worker answers first, so long and short groups even out.
Explicit processes rather than ``multiprocessing``: nothing re-imports the caller's main script, nothing
is forked from a process holding ONNX Runtime's or OpenCV's threads, and a worker that dies is one line
naming it, not a pool that respawns it for ever.
"""
import logging
import sys
import traceback

from firmware_bridge.errors import UserError


def main() -> int:
    """The worker: settings, then ("group", specs, batch) messages until ("stop",) or EOF."""
    out, inp = sys.stdout.buffer, sys.stdin.buffer
    sys.stdout = sys.stderr  # stdout carries only the answers
    from sitl.bench import EpisodeRunner, read_frame, write_frame

    try:
        kwargs = read_frame(inp)
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
        logging.getLogger("firmware_bridge.link").setLevel(kwargs.pop("link_log_level", logging.ERROR))
        runner = EpisodeRunner(**kwargs)
        write_frame(out, ("ready",))
        while True:
            try:
                msg = read_frame(inp)
            except EOFError:
                return 0
            if msg[0] == "stop":
                return 0
            _, group, batch = msg
            write_frame(out, ("done", runner.run_group(group, batch)))
    except UserError as exc:
        write_frame(out, ("user_error", str(exc)))
        return 2
    except BaseException:  # the parent says which worker failed and shows this
        write_frame(out, ("error", traceback.format_exc()))
        return 1


if __name__ == "__main__":
    sys.exit(main())
