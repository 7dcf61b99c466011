"""How sure a benchmark result is: Wilson intervals, the exact McNemar test, a paired bootstrap, and the
paired comparison of two ``sitl bench`` reports (``sitl bench compare A.json B.json``).

Role: a success rate of 3 episodes cannot rank two models; these say what can. Pure Python and numpy, no
state, no I/O except ``load_report``.

* ``wilson(k, n)``: the 95% score interval of a proportion (Wilson 1927); unlike the normal
  approximation it stays inside [0, 1] and is honest at 0/n and n/n, where benchmark cells often are.
* ``mcnemar_exact(b, c)``: two models on the same episodes; ``b`` = episodes only A succeeded on, ``c`` =
  only B. Under "no difference" each discordant episode is a fair coin: two-sided exact binomial p-value.
  Episodes both pass or both fail say nothing about which is better, so they do not enter.
* ``paired_bootstrap(diffs)``: the mean of per-episode differences (pace B - pace A on the episodes both
  finished) with a percentile 95% interval from resampling episodes, a fixed seed so a report is
  reproducible.
* ``compare(a, b)``: both, over all episodes and per task / town / weather split, each breakdown's
  p-values Holm-adjusted within its family (tasks, towns, splits), and a verdict per row: "A better",
  "B better" or "no real difference" at the 5% level.
"""
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from firmware_bridge.errors import UserError

Z95 = 1.959963984540054  # the standard normal's 97.5% quantile
ALPHA = 0.05
BOOTSTRAP_RESAMPLES = 10000
BOOTSTRAP_SEED = 0


def wilson(k: int, n: int, z: float = Z95) -> Tuple[float, float]:
    """The Wilson score interval of k successes in n trials ((0, 1) when n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    if not (0 <= k <= n):
        raise ValueError("wilson: %d successes of %d" % (k, n))
    p = k / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    lo, hi = centre - half, centre + half
    # Exactly 0 and 1 at the ends (rounding would leave 1e-17 outside or inside).
    return (0.0 if k == 0 else max(0.0, lo)), (1.0 if k == n else min(1.0, hi))


def fmt_rate(k: int, n: int) -> str:
    """``75% (48-92%)``: the rate and its 95% Wilson interval, in whole percent."""
    if n <= 0:
        return "-"
    lo, hi = wilson(k, n)
    return "%.0f%% (%.0f-%.0f%%)" % (100.0 * k / n, 100.0 * lo, 100.0 * hi)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for b and c discordant pairs (1.0 when there are none)."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


@dataclass(frozen=True)
class Bootstrap:
    n: int
    mean: float
    lo: float
    hi: float
    p: float  # two-sided: twice the share of resampled means on the other side of 0 (at most 1)


def paired_bootstrap(diffs: Sequence[float], resamples: int = BOOTSTRAP_RESAMPLES,
                     seed: int = BOOTSTRAP_SEED) -> Optional[Bootstrap]:
    """Mean of ``diffs`` with a percentile 95% interval over ``resamples`` resamplings (None if empty)."""
    d = np.asarray(list(diffs), dtype=np.float64)
    if d.size == 0:
        return None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(resamples, d.size))
    means = d[idx].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    mean = float(d.mean())
    if mean > 0:
        p = 2.0 * float(np.mean(means <= 0.0))
    elif mean < 0:
        p = 2.0 * float(np.mean(means >= 0.0))
    else:
        p = 1.0
    return Bootstrap(int(d.size), mean, float(lo), float(hi), min(1.0, p))


def holm(pvalues: Sequence[float]) -> List[float]:
    """Holm-Bonferroni adjusted p-values (same order as given)."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    out = [1.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        out[i] = running
    return out


# --------------------------------------------------------------------------- comparing two reports

EpisodeKey = Tuple[str, str, str, str, str]  # task, town, weather, start, goal


def load_report(path: str) -> Dict:
    """A ``sitl bench`` bench.json; one line naming the file and the fix when it is not one."""
    p = Path(path).expanduser()
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError("%s: cannot read (%s): give a bench.json written by sitl bench" % (p, exc.strerror)) from None
    except ValueError as exc:
        raise UserError("%s: not JSON (%s): give a bench.json written by sitl bench" % (p, exc)) from None
    eps = doc.get("episodes") if isinstance(doc, dict) else None
    if not isinstance(eps, list) or not all(isinstance(e, dict) and {"task", "town", "weather", "start", "goal",
                                                                       "success"} <= set(e) for e in eps):
        raise UserError("%s: no sitl bench episodes (task, town, weather, start, goal, success): give a "
                        "bench.json written by sitl bench" % p)
    return doc


def episode_key(e: Dict) -> EpisodeKey:
    return (str(e["task"]), str(e["town"]), str(e["weather"]), str(e["start"]), str(e["goal"]))


def _split(weather: str) -> str:
    from sitl.weather import TEST_WEATHERS, TRAIN_WEATHERS

    return "training weathers" if weather in TRAIN_WEATHERS else "new weathers" if weather in TEST_WEATHERS \
        else weather


@dataclass(frozen=True)
class Row:
    scope: str  # "all", "task navigation", "town gen:1000003", "training weathers"...
    family: str  # "all", "task", "town", "weathers": Holm adjusts within a family
    episodes: int
    a_success: int
    b_success: int
    only_a: int  # episodes only A succeeded on (McNemar's b)
    only_b: int  # only B (McNemar's c)
    p_success: float  # exact McNemar
    p_success_adj: float  # Holm within the family (= p_success for "all")
    pace: Optional[Bootstrap]  # pace B - pace A on the episodes both finished with a pace
    p_pace_adj: float
    a_pace: Optional[float]
    b_pace: Optional[float]

    @property
    def success_verdict(self) -> str:
        if self.p_success_adj >= ALPHA:
            return "no real difference"
        return "B better" if self.only_b > self.only_a else "A better"

    @property
    def pace_verdict(self) -> str:
        if self.pace is None or self.p_pace_adj >= ALPHA or self.pace.lo <= 0.0 <= self.pace.hi:
            return "no real difference" if self.pace is not None else "-"
        return "B faster" if self.pace.mean > 0 else "A faster"


@dataclass
class Comparison:
    a_name: str
    b_name: str
    matched: int
    only_in_a: int
    only_in_b: int
    rows: List[Row]
    resamples: int
    seed: int

    def to_json(self) -> Dict:
        out = []
        for r in self.rows:
            d = {k: getattr(r, k) for k in ("scope", "family", "episodes", "a_success", "b_success", "only_a",
                                            "only_b", "p_success", "p_success_adj", "p_pace_adj", "a_pace",
                                            "b_pace")}
            d["a_rate_ci95"] = list(wilson(r.a_success, r.episodes))
            d["b_rate_ci95"] = list(wilson(r.b_success, r.episodes))
            d["pace_diff"] = None if r.pace is None else {"n": r.pace.n, "mean": r.pace.mean, "ci95": [r.pace.lo, r.pace.hi],
                                                         "p": r.pace.p}
            d["success_verdict"], d["pace_verdict"] = r.success_verdict, r.pace_verdict
            out.append(d)
        return {"a": self.a_name, "b": self.b_name, "matched_episodes": self.matched, "only_in_a": self.only_in_a,
                "only_in_b": self.only_in_b, "alpha": ALPHA, "bootstrap": {"resamples": self.resamples,
                                                                          "seed": self.seed}, "rows": out}

    def to_markdown(self) -> str:
        lines = ["# Paired comparison", "",
                 "A = `%s`, B = `%s`: %d episodes in both (same task, town, weather, start and goal)%s." % (
                     self.a_name, self.b_name, self.matched,
                     "; left out: %d only in A, %d only in B" % (self.only_in_a, self.only_in_b)
                     if self.only_in_a or self.only_in_b else ""), "",
                 "Success: exact McNemar test on the episodes one model passed and the other failed (A-only, B-only). "
                 "Pace (expert time / policy time): paired bootstrap of B - A on the episodes both finished, "
                 "%d resamples, seed %d, 95%% interval. Rows other than `all` are Holm-adjusted within their "
                 "family (tasks, towns, weather splits); a difference is real at p < %g." % (
                     self.resamples, self.seed, ALPHA), "",
                 "| scope | episodes | A success | B success | A-only | B-only | p (adj.) | success | A pace | B pace "
                 "| pace B - A (95% CI) | p (adj.) | pace |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in self.rows:
            pace = "-" if r.pace is None else "%+.3f (%+.3f..%+.3f), n %d" % (r.pace.mean, r.pace.lo, r.pace.hi,
                                                                          r.pace.n)
            lines.append("| %s | %d | %s | %s | %d | %d | %s | %s | %s | %s | %s | %s | %s |" % (
                r.scope, r.episodes, fmt_rate(r.a_success, r.episodes), fmt_rate(r.b_success, r.episodes), r.only_a,
                r.only_b, _fmt_p(r.p_success, r.p_success_adj), r.success_verdict,
                "-" if r.a_pace is None else "%.3f" % r.a_pace, "-" if r.b_pace is None else "%.3f" % r.b_pace,
                pace, "-" if r.pace is None else _fmt_p(r.pace.p, r.p_pace_adj), r.pace_verdict))
        return "\n".join(lines) + "\n"


def _fmt_p(p: float, adj: float) -> str:
    return "%.3g" % p if abs(p - adj) < 1e-12 else "%.3g (%.3g)" % (p, adj)


def _row_stats(pairs: List[Tuple[Dict, Dict]], resamples: int, seed: int):
    a_ok = sum(bool(a["success"]) for a, _ in pairs)
    b_ok = sum(bool(b["success"]) for _, b in pairs)
    only_a = sum(bool(a["success"]) and not b["success"] for a, b in pairs)
    only_b = sum(bool(b["success"]) and not a["success"] for a, b in pairs)
    both = [(a.get("pace"), b.get("pace")) for a, b in pairs if a["success"] and b["success"]]
    both = [(x, y) for x, y in both if x is not None and y is not None]
    boot = paired_bootstrap([y - x for x, y in both], resamples, seed) if both else None
    a_pace = _mean([x for x, _ in both])
    b_pace = _mean([y for _, y in both])
    return a_ok, b_ok, only_a, only_b, mcnemar_exact(only_a, only_b), boot, a_pace, b_pace


def _mean(xs: Sequence[float]) -> Optional[float]:
    return float(sum(xs) / len(xs)) if xs else None


def compare(a: Dict, b: Dict, a_name: str = "A", b_name: str = "B", resamples: int = BOOTSTRAP_RESAMPLES,
            seed: int = BOOTSTRAP_SEED) -> Comparison:
    """The paired comparison of two bench.json documents on the episodes both ran."""
    def index(doc: Dict, name: str) -> Dict[EpisodeKey, Dict]:
        out: Dict[EpisodeKey, Dict] = {}
        for e in doc["episodes"]:
            k = episode_key(e)
            if k in out:
                raise UserError("%s: episode %s appears twice: compare reports of one sitl bench run each (merge "
                                "split runs with models/zoo/bench_tables.py first)" % (name, "/".join(k)))
            out[k] = e
        return out

    ia, ib = index(a, a_name), index(b, b_name)
    keys = [k for k in ia if k in ib]  # A's order
    if not keys:
        raise UserError("%s and %s share no episode (task, town, weather, start, goal): run both with the same "
                        "--towns, --weathers, --episodes-per-task and --seed" % (a_name, b_name))
    groups: List[Tuple[str, str, List[EpisodeKey]]] = [("all", "all", keys)]
    for family, label, of in (("task", "task %s", lambda k: k[0]), ("town", "town %s", lambda k: k[1]),
                              ("weathers", "%s", lambda k: _split(k[2]))):
        values: List[str] = []
        for k in keys:
            if of(k) not in values:
                values.append(of(k))
        if len(values) > 1:
            groups += [(label % v, family, [k for k in keys if of(k) == v]) for v in values]
    stats = [_row_stats([(ia[k], ib[k]) for k in ks], resamples, seed) for _, _, ks in groups]
    adj_s = [0.0] * len(groups)
    adj_p = [1.0] * len(groups)
    for family in ("all", "task", "town", "weathers"):
        idx = [i for i, g in enumerate(groups) if g[1] == family]
        if not idx:
            continue
        for i, v in zip(idx, holm([stats[i][4] for i in idx])):
            adj_s[i] = v
        with_pace = [i for i in idx if stats[i][5] is not None]
        for i, v in zip(with_pace, holm([stats[i][5].p for i in with_pace])):
            adj_p[i] = v
    rows = [Row(scope, family, len(ks), *st[:5], adj_s[i], st[5], adj_p[i], st[6], st[7])
            for i, ((scope, family, ks), st) in enumerate(zip(groups, stats))]
    return Comparison(a_name, b_name, len(keys), len(ia) - len(keys), len(ib) - len(keys), rows, resamples, seed)
