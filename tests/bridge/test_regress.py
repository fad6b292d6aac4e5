"""`tsdit-sumo regress`: a small grid suite against its own baseline, stricter baselines, bad input,
crashing cases and reproducibility."""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
from pathlib import Path

import pytest

from bridge.errors import InputError
from bridge.regress import register, regress

REPO = Path(__file__).resolve().parents[2]
GRID = REPO / "networks" / "grid"

SUITE = """
name: small
steps: 200
seeds: [0]
policies: [sumo, cv]
scenarios:
  - grid/grid.sumocfg
metrics:
  events.collisions: {abs: 1, worse: higher}
  monitor.all.collisions: {abs: 1, worse: higher}
  traffic.mean_speed_mps: {rel: 0.05, worse: lower}
  vehicle_km: {rel: 0.05, worse: lower}
"""


def write_suite(folder: Path, text: str = SUITE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "grid").exists():
        shutil.copytree(GRID, folder / "grid")
    path = folder / "suite.yaml"
    path.write_text(text)
    return path


def numbers(report: dict) -> dict:
    return report["cases"]


@pytest.fixture(scope="module")
def baseline_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("suite")
    suite = write_suite(folder)
    code, report = regress(suite, folder / "out0", update_baseline=True, jobs=2)
    return suite, code, report


def test_suite_passes_against_a_baseline_made_from_itself(baseline_run, tmp_path):
    suite, code0, report0 = baseline_run
    assert code0 == 0
    baseline = json.loads(suite.with_name("suite-baseline.json").read_text())
    assert set(baseline["cases"]) == {"grid-sumo-s0", "grid-cv-s0"}
    code, report = regress(suite, tmp_path / "out", jobs=2)
    assert code == 0 and report["passed"]
    assert numbers(report) == numbers(report0)  # same numbers on a second run (timings aside)
    assert report["timing"]["wall_s"] > 0
    for f in ("report.json", "report.md", "report.png"):
        assert (tmp_path / "out" / f).stat().st_size > 0
    assert (tmp_path / "out" / "grid-cv-s0" / "summary.json").is_file()
    assert (tmp_path / "out" / "grid-cv-s0" / "monitor.json").is_file()


def test_a_stricter_baseline_fails_naming_case_and_metric(baseline_run, tmp_path):
    suite, _, _ = baseline_run
    base = json.loads(suite.with_name("suite-baseline.json").read_text())
    base["cases"]["grid-sumo-s0"]["traffic.mean_speed_mps"] *= 1.5
    strict = tmp_path / "strict.json"
    strict.write_text(json.dumps(base))
    code, report = regress(suite, tmp_path / "out", baseline_path=strict, jobs=2)
    assert code == 1
    assert any("grid-sumo-s0" in r and "traffic.mean_speed_mps" in r for r in report["regressions"])
    assert report["cases"]["grid-sumo-s0"]["metrics"]["traffic.mean_speed_mps"]["status"] == "fail"
    assert report["cases"]["grid-cv-s0"]["pass"]
    md = (tmp_path / "out" / "report.md").read_text()
    assert "REGRESSED" in md and "**fail**" in md


def test_missing_scenario_is_bad_input_in_one_line(tmp_path):
    suite = write_suite(tmp_path, SUITE.replace("grid/grid.sumocfg", "nowhere/none.sumocfg"))
    with pytest.raises(InputError) as e:
        regress(suite, tmp_path / "out", update_baseline=True)
    assert "nowhere/none.sumocfg" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    "text, words",
    [
        (
            "steps: 10\nscenarios: [grid/grid.sumocfg]\nmetrics: {vehicle_km: {rel: 1}}\ncolour: red\n",
            "unknown key",
        ),
        ("steps: [oops\n", "malformed YAML"),
        ("steps: 10\nscenarios: [grid/grid.sumocfg]\nmetrics: {vehicle_km: {rel: 1, worse: up}}\n", "worse"),
        ("steps: 10\nnoise_scale: 2\nscenarios: [grid/grid.sumocfg]\nmetrics: {vehicle_km: {rel: 1}}\n", "noise_scale"),
        ("steps: 10\ntrack_s: -1\nscenarios: [grid/grid.sumocfg]\nmetrics: {vehicle_km: {rel: 1}}\n", "track_s"),
        ("steps: 10\ncandidates: 0\nscenarios: [grid/grid.sumocfg]\nmetrics: {vehicle_km: {rel: 1}}\n", "candidates"),
        ("steps: 10\nmove_off: 1\nscenarios: [grid/grid.sumocfg]\nmetrics: {vehicle_km: {rel: 1}}\n", "move_off"),
        ("steps: 10\nsampling_steps: 0\nscenarios: [grid/grid.sumocfg]\nmetrics: {vehicle_km: {rel: 1}}\n",
         "sampling_steps"),
    ],
)
def test_bad_suites_are_input_errors(tmp_path, text, words):
    suite = write_suite(tmp_path, text)
    with pytest.raises(InputError, match=words):
        regress(suite, tmp_path / "out", update_baseline=True)


def test_handler_is_registered_and_missing_baseline_is_bad_input(tmp_path):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    suite = write_suite(tmp_path)
    args = parser.parse_args(["regress", str(suite), "--out", str(tmp_path / "out")])
    with pytest.raises(InputError, match="no such baseline"):
        args.func(args)


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_ray_missing_is_a_one_line_input_error(tmp_path):
    suite = write_suite(tmp_path)
    with pytest.raises(InputError, match=r"ray is not installed \(pip install 'tsdit-sumo\[ray\]'\)"):
        regress(suite, tmp_path / "out", update_baseline=True, ray_address="auto")


def die_on_cv(case, out_dir):
    """A worker that kills its process for the cv case and reports fixed numbers otherwise."""
    if case.policy == "cv":
        os._exit(3)
    return {"summary": {"vehicle_km": 1.0, "events": {"collisions": 0}, "traffic": {"mean_speed_mps": 5.0}},
            "monitor": {"all": {"collisions": 0}}}  # fmt: skip


def test_a_dying_worker_is_reported_and_the_rest_finish(tmp_path):
    suite = write_suite(tmp_path)
    code, report = regress(suite, tmp_path / "out", update_baseline=True, jobs=2, case_fn=die_on_cv)
    assert code == 1
    cv, sumo = report["cases"]["grid-cv-s0"], report["cases"]["grid-sumo-s0"]
    assert not cv["ok"] and "died" in cv["error"]
    assert sumo["ok"] and sumo["pass"]
    assert any(r.startswith("grid-cv-s0: failed") for r in report["regressions"])


def test_a_malformed_scenario_fails_its_case_only(tmp_path):
    folder = tmp_path / "s"
    write_suite(folder)
    (folder / "bad.sumocfg").write_text("<configuration><input>")  # a real file, malformed XML
    text = SUITE.replace("policies: [sumo, cv]", "policies: [sumo]").replace(
        "  - grid/grid.sumocfg", "  - grid/grid.sumocfg\n  - bad.sumocfg"
    )
    suite = write_suite(folder, text)
    code, report = regress(suite, tmp_path / "out", update_baseline=True, jobs=2)
    assert code == 1
    bad = report["cases"]["bad-sumo-s0"]
    assert not bad["ok"] and "malformed XML" in bad["error"]
    assert report["cases"]["grid-sumo-s0"]["ok"]


def test_a_suites_sampler_settings_reach_its_tsdit_runs(tmp_path):
    from bridge.regress import load_suite, run_case

    text = SUITE.replace("policies: [sumo, cv]", "policies: [tsdit]\nsampling_steps: 2\nnoise_scale: 0.5")
    suite = load_suite(write_suite(tmp_path, text.replace("steps: 200", "steps: 30")))
    (case,) = suite.cases
    assert (case.sampling_steps, case.noise_scale) == (2, 0.5)
    summary = run_case(case, str(tmp_path / "out"))["summary"]
    assert (summary["sampling_steps"], summary["start_noise_scale"]) == (2, 0.5)
