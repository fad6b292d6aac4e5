import json

from bridge import bench

STABLE_CASE_KEYS = {"vehicles", "lanes", "replan_every", "native_ms", "learned_ms", "realtime_factor", "rss_mb"}
PHASES = {"read", "tensorize", "infer", "write", "sumo", "total"}


def test_the_bench_reports_every_phase_under_its_stable_keys_and_plots_them(tmp_path, monkeypatch):
    """A small real case (SUMO's tools build the grid, the bundled checkpoint drives): the JSON has the
    keys that commits are compared by, every phase of the loop, and the plot is written beside it."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # the scenario is built here
    result = bench.run_bench(quick=True, cases=[bench.BenchCase(60, grid=6)])
    out = tmp_path / "bench.json"
    out.write_text(json.dumps(result))
    bench.plot_bench(out.with_suffix(".png"), result)
    (case,) = result["cases"]
    assert STABLE_CASE_KEYS <= case.keys() and set(case["learned_ms"]) == PHASES
    assert case["vehicles"] > 20 and case["native_ms"] > 0 and case["learned_ms"]["infer"] > 0
    # native is run before and after the learned loop (one round with --quick) and pooled
    assert result["rounds"] == 1
    lo, hi = sorted([case["native_before_ms"], case["native_after_ms"]])
    assert lo > 0 and lo - 1e-3 <= case["native_ms"] <= hi + 1e-3
    assert case["learned_ms"]["total"] >= case["learned_ms"]["infer"]
    # each round's overhead against the native runs beside it: one round, the pooled ratio itself
    (by_round,) = case["overhead_vs_native_by_round"]
    assert by_round > 0 and abs(by_round - case["overhead_vs_native"]) < 0.01
    assert [g["agents"] for g in result["generate"]] == [100, 500]
    assert all(g["sampling_steps"] == result["model"]["sampling_steps"] and g["ms"] > 0 for g in result["generate"])
    assert {"agents", "world_ms", "agent_ms", "speedup"} <= result["world_vs_agent_centric"].keys()
    assert out.with_suffix(".png").stat().st_size > 10_000
    # one case: no pair of cases to compare
    assert result["scaling"] == {"vehicles_2000_over_500": None, "lanes_32_over_10": None}
    # the host's state beside the figures: fixed work timed at the start, before each case and at the end
    for probe in (result["host_probe_ms"]["start"], case["host_probe_ms"], result["host_probe_ms"]["end"]):
        assert set(probe) == {"cpu", "memory"} and min(probe.values()) > 0


def test_a_vehicle_count_no_case_has_is_refused_with_the_counts_there_are(capsys):
    assert bench.main(["--vehicles", "7"]) == 2
    assert "--vehicles 7: no such case (cases of 100, 500, 2000 vehicles)" in capsys.readouterr().err


def test_the_scaling_ratios_compare_the_totals_of_the_matching_cases():
    def case(vehicles, grid=10, replan_every=1, safety=True, total=1.0):
        return {"inserted": vehicles, "grid": grid, "replan_every": replan_every, "safety": safety,
                "learned_ms": {"total": total}}  # fmt: skip

    cases = [case(500, total=50.0), case(2000, total=160.0), case(500, replan_every=5, total=10.0),
             case(500, grid=32, total=60.0), case(500, safety=False, total=40.0)]  # fmt: skip
    assert bench.scaling(cases) == {"vehicles_2000_over_500": 3.2, "lanes_32_over_10": 1.2}


def test_cases_taking_turns_each_report_their_own_scenario(tmp_path, monkeypatch):
    """Two cases run in turns over two rounds: each keeps its own vehicle count, lanes and replanning,
    and its figures come from its own runs (the larger grid's native step is the slower one, and the
    model runs at the median step only where it replans every step)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    small, large = bench.BenchCase(30, grid=4), bench.BenchCase(90, grid=7, replan_every=5)
    result = bench.run_bench(quick=True, cases=[small, large], rounds=2)
    a, b = result["cases"]
    assert result["rounds"] == 2
    assert (a["grid"], a["replan_every"], b["grid"], b["replan_every"]) == (4, 1, 7, 5)
    assert 0 < a["vehicles"] <= 30 < b["vehicles"] <= 90 and a["lanes"] < b["lanes"]
    assert a["native_ms"] < b["native_ms"]
    # one ratio a round, each against the native runs beside it, around the pooled one
    for case in (a, b):
        rounds = case["overhead_vs_native_by_round"]
        assert len(rounds) == 2 and min(rounds) > 0
        assert min(rounds) / 1.5 <= case["overhead_vs_native"] <= max(rounds) * 1.5
    # replanning every step, the model runs at every step; every 5 steps, at most steps it does not
    assert a["learned_ms"]["infer"] > 0 and b["learned_ms"]["infer"] == 0.0
