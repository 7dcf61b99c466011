"""Results that say how sure they are (sitl/stats.py): Wilson intervals and the exact McNemar test on known
values, the paired bootstrap, and ``sitl bench compare`` on two small synthetic reports."""
import json

import pytest

from firmware_bridge.errors import UserError
from sitl.cli import main
from sitl.stats import compare, fmt_rate, holm, mcnemar_exact, paired_bootstrap, wilson


@pytest.mark.parametrize("k,n,lo,hi", [
    # Newcombe (1998), "Two-sided confidence intervals for the single proportion", Stat Med 17:857, Table I,
    # method 3 (Wilson score, no continuity correction); the same to 1e-12 from scipy.stats.binomtest(k, n)
    # .proportion_ci(method="wilson") (scipy 1.17) when this test was written.
    (81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718),
    # benchmark-sized cells: 3 of 3 is not "100%", 72 of 72 is at least 95%
    (3, 3, 0.4385, 1.0), (2, 3, 0.2077, 0.9385), (72, 72, 0.9493, 1.0), (68, 72, 0.8657, 0.9782), (5, 10, 0.2366, 0.7634),
])
def test_wilson_known_values(k, n, lo, hi):
    got = wilson(k, n)
    assert got == pytest.approx((lo, hi), abs=5e-5)
    assert 0.0 <= got[0] <= k / n <= got[1] <= 1.0


def test_wilson_edges_and_format():
    assert wilson(0, 0) == (0.0, 1.0)
    assert wilson(0, 7)[0] == 0.0 and wilson(7, 7)[1] == 1.0
    with pytest.raises(ValueError):
        wilson(4, 3)
    assert fmt_rate(3, 3) == "100% (44-100%)" and fmt_rate(0, 0) == "-"


@pytest.mark.parametrize("b,c,p", [
    (1, 9, 22 / 1024),  # 2 * (C(10,0) + C(10,1)) / 2^10
    (0, 5, 2 / 32),  # 2 * 1 / 2^5
    (4, 14, 0.0308837890625),  # 2 * sum_{i<=4} C(18,i) / 2^18 = 2 * 4048 / 262144
    (2, 12, 0.012939453125),  # 2 * (1 + 14 + 91) / 2^14
    (3, 1, 0.625),  # 2 * (1 + 4) / 16
    (10, 10, 1.0), (0, 0, 1.0),
])
def test_mcnemar_exact_known_values(b, c, p):
    assert mcnemar_exact(b, c) == pytest.approx(p, rel=1e-12)
    assert mcnemar_exact(c, b) == pytest.approx(p, rel=1e-12)  # two-sided: symmetric


def test_paired_bootstrap_is_reproducible_and_brackets_the_mean():
    diffs = [0.05, 0.1, -0.02, 0.08, 0.12, 0.03, 0.07, 0.0, 0.09, 0.06]
    a, b = paired_bootstrap(diffs, 2000, seed=3), paired_bootstrap(diffs, 2000, seed=3)
    assert a == b and a.n == 10 and a.lo < a.mean < a.hi and a.lo > 0 and a.p < 0.01
    assert a.mean == pytest.approx(sum(diffs) / 10)
    flat = paired_bootstrap([0.1, -0.1] * 10, 2000)
    assert flat.lo < 0 < flat.hi and flat.p > 0.5
    assert paired_bootstrap([]) is None


def test_holm_adjustment():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5]) == [0.5]


def _report(model, episodes):
    return {"model": model, "suite": "corl2017", "episodes": [
        {"task": t, "town": town, "weather": w, "start": s, "goal": g, "success": ok, "pace": pace}
        for t, town, w, s, g, ok, pace in episodes]}


def _pair_reports():
    """A and B on the same 40 episodes: B fails 12 navigation episodes A passes (and passes 1 A fails), and on
    the straights both pass, B 0.1 faster in pace with little spread; one episode only A ran."""
    a, b = [], []
    for i in range(20):
        a.append(("straight", "town1", "clear_noon", "S%d" % i, "G%d" % i, True, 0.80 + 0.01 * (i % 3)))
        b.append(("straight", "town1", "clear_noon", "S%d" % i, "G%d" % i, True, 0.90 + 0.01 * (i % 3) + 0.002 * (i % 2)))
    for i in range(20):
        a_ok = i != 0
        b_ok = i == 0 or i >= 13
        a.append(("navigation", "gen:1000000", "wet_cloudy_noon", "N%d" % i, "M%d" % i, a_ok, 0.9 if a_ok else None))
        b.append(("navigation", "gen:1000000", "wet_cloudy_noon", "N%d" % i, "M%d" % i, b_ok, 0.9 if b_ok else None))
    a.append(("one_turn", "town1", "clear_noon", "X", "Y", True, 0.9))
    return _report("a.onnx", a), _report("b.onnx", b)


def test_compare_finds_the_real_differences_and_only_those():
    a, b = _pair_reports()
    cmp = compare(a, b, "a", "b", resamples=2000)
    assert (cmp.matched, cmp.only_in_a, cmp.only_in_b) == (40, 1, 0)
    rows = {r.scope: r for r in cmp.rows}
    nav = rows["task navigation"]
    assert (nav.episodes, nav.a_success, nav.b_success, nav.only_a, nav.only_b) == (20, 19, 8, 12, 1)
    assert nav.p_success == pytest.approx(mcnemar_exact(12, 1))
    assert nav.p_success_adj == pytest.approx(min(1.0, 2 * mcnemar_exact(12, 1)))  # Holm over the two tasks
    assert nav.success_verdict == "A better"
    st = rows["task straight"]
    assert st.only_a == st.only_b == 0 and st.success_verdict == "no real difference"
    assert st.pace.mean == pytest.approx(0.1 + 0.001, abs=1e-9) and st.pace.lo > 0.09 and st.pace_verdict == "B faster"
    assert rows["all"].success_verdict == "A better"
    # a benchmark cell of 3 against 3 never says more than the data does
    small = compare(_report("x", [("straight", "t", "w", "a", "b", True, 0.9)] * 1 +
                            [("straight", "t", "w", "c", "d", True, 0.9), ("straight", "t", "w", "e", "f", True, 0.9)]),
                    _report("y", [("straight", "t", "w", "a", "b", False, None), ("straight", "t", "w", "c", "d", False, None),
                                  ("straight", "t", "w", "e", "f", False, None)]))
    assert small.rows[0].p_success == pytest.approx(0.25) and small.rows[0].success_verdict == "no real difference"


def test_compare_cli_prints_the_verdicts_and_writes_them(tmp_path, capsys):
    a, b = _pair_reports()
    (tmp_path / "A").mkdir()
    (tmp_path / "A" / "bench.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    assert main(["bench", "compare", str(tmp_path / "A"), str(tmp_path / "b.json"), "--out", str(tmp_path / "cmp"),
                 "--resamples", "2000"]) == 0
    out = capsys.readouterr().out
    assert "| task navigation | 20 | 95% (76-99%) | 40% (22-61%) | 12 | 1 |" in out
    assert "real differences (p < 0.05): all: A better" in out and "task straight (pace): B faster" in out
    doc = json.loads((tmp_path / "cmp.json").read_text())
    assert doc["matched_episodes"] == 40 and doc["bootstrap"] == {"resamples": 2000, "seed": 0}
    assert (tmp_path / "cmp.md").read_text().startswith("# Paired comparison")
    # the same report against itself: nothing is real
    assert main(["bench", "compare", str(tmp_path / "b.json"), str(tmp_path / "b.json")]) == 0
    assert "no real difference at p < 0.05 on 40 paired episodes" in capsys.readouterr().out


def test_compare_refuses_what_it_cannot_pair_in_one_line(tmp_path, capsys):
    a, b = _pair_reports()
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "bad.json").write_text("{\"model\": 1}")
    (tmp_path / "other.json").write_text(json.dumps(_report("c", [("straight", "town9", "w", "a", "b", True, 1.0)])))
    (tmp_path / "twice.json").write_text(json.dumps(_report("d", [("straight", "t", "w", "a", "b", True, 1.0)] * 2)))
    for other, msg in (("bad.json", "no sitl bench episodes"), ("other.json", "share no episode"),
                       ("missing.json", "cannot read"), ("twice.json", "appears twice")):
        assert main(["bench", "compare", str(tmp_path / "a.json"), str(tmp_path / other)]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(UserError, match="share no episode"):
        compare(a, json.loads((tmp_path / "other.json").read_text()))
