"""``make bench``: run every ``bench/bench_*.py`` module, write bench/results/latest.json and latest.md.

Each module has ``run() -> list[dict]``; each dict is one row with at least ``name`` and may carry
any measured figures (``p50_ms``, ``p99_ms``, ``ratio``, ``target``, ``met`` ...). Benchmarks measure and
report; targets are checked here and shown in the table, never asserted in unit tests.

  python -m bench.run [--only NAME ...] [--out bench/results]
"""
import argparse
import importlib
import json
import platform
import sys
import time
import traceback
from pathlib import Path


def _fmt(v):
    if isinstance(v, float):
        return "%.4g" % v
    return str(v)


def write_markdown(report: dict, path: Path) -> None:
    """The markdown table of a results document (latest.json's shape), one section per module."""
    lines = ["# Benchmarks", "", "%s, Python %s, %s" % (report["machine"], report["python"], report["created"]), ""]
    for name, sec in report["sections"].items():
        rows = sec["rows"]
        lines += ["## %s" % name[len("bench_"):], "", "measured %s in %.0f s" % (sec.get("created", "?"), sec["wall_s"]), ""]
        if not rows:
            lines += ["(no rows)", ""]
            continue
        # Rows of different shapes (latencies, ratios against targets, ...) get a table each, in order.
        groups = []
        for r in rows:
            keys = list(r)
            if groups and groups[-1][0] == keys:
                groups[-1][1].append(r)
            else:
                groups.append((keys, [r]))
        for cols, group in groups:
            lines.append("| " + " | ".join(cols) + " |")
            lines.append("|" + "---|" * len(cols))
            for r in group:
                lines.append("| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |")
            lines.append("")
    path.write_text("\n".join(lines))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench")
    p.add_argument("--only", nargs="*", default=None, help="module names without bench_ (e.g. models)")
    p.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = p.parse_args(argv)
    here = Path(__file__).parent
    names = sorted(x.stem for x in here.glob("bench_*.py"))
    if args.only:
        names = [n for n in names if n[len("bench_"):] in args.only]
    report = {"created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": platform.platform(),
              "processor": platform.processor(), "python": sys.version.split()[0], "sections": {}}
    failed = 0
    for name in names:
        print("== %s" % name, flush=True)
        t0 = time.perf_counter()
        try:
            rows = importlib.import_module("bench." + name).run()
            ok = True
        except Exception:  # a broken benchmark is reported, the others still run
            traceback.print_exc()
            rows, ok = [{"name": name, "error": traceback.format_exc(limit=1).strip().splitlines()[-1]}], False
            failed += 1
        report["sections"][name] = {"rows": rows, "ok": ok, "wall_s": round(time.perf_counter() - t0, 1),
                                    "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        for r in rows:
            print("  " + ", ".join("%s=%s" % (k, _fmt(v)) for k, v in r.items()), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    previous = out / "latest.json"
    if args.only and previous.exists():
        # A partial run updates its sections and keeps the others (each section carries its own time).
        try:
            kept = json.loads(previous.read_text()).get("sections", {})
        except ValueError:
            kept = {}
        kept.update(report["sections"])
        report["sections"] = dict(sorted(kept.items()))
    (out / "latest.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    write_markdown(report, out / "latest.md")
    print("wrote %s and %s" % (out / "latest.json", out / "latest.md"))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
