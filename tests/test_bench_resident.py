"""``meshrefine bench resident`` (cli/bench/resident.py) on the tiny models: a real serving worker, the probe's
stamps, one row per request, cold vs warm."""

from __future__ import annotations

import json

import pytest

from meshrefine_core.cli import main
from meshrefine_core.cli.bench.resident import ResidentSettings, bench_resident, summary
from meshrefine_core.job.errors import EXIT_ERROR
from meshrefine_core.testing.denoiser_probe import MARK, stamps


def test_cold_then_warm_requests_on_tiny_models(tmp_path):
    out = tmp_path / "resident.json"
    lines: list[str] = []
    res = bench_resident(ResidentSettings(requests=2, steps=2, resolution=64, tiny=True), str(out), log=lines.append)
    assert json.loads(out.read_text())["rows"] == res["rows"]
    cold, warm = res["rows"]
    assert cold["kind"] == "cold" and cold["models"]["loads"] >= 1 and cold["models"]["hits"] == 0
    assert warm["kind"] == "warm" and warm["models"]["loads"] == 0 and warm["models"]["hits"] >= 1
    for r in (cold, warm):  # the probe saw the request's first denoiser call between started and done
        assert 0 < r["started_s"] <= r["denoise_s"] <= r["first_step_s"] <= r["done_s"], r
        assert r["step_s"] > 0
    assert warm["denoise_s"] < cold["denoise_s"]  # no import, no load
    assert res["summary"]["warm_denoise_median_s"] == warm["denoise_s"]
    assert any(line.startswith("request 2 (warm)") for line in lines) and "goal 0.5 s" in lines[-1]


def test_summary_and_probe_stamps():
    rows = [{"denoise_s": 9.0}, {"denoise_s": 0.7}, {"denoise_s": 0.3}, {"denoise_s": 0.4}]
    s = summary(rows)
    assert s["cold_denoise_s"] == 9.0 and s["warm_denoise_median_s"] == 0.4 and s["goal_met"]
    assert not summary(rows[:2])["goal_met"]
    assert stamps(f"noise\n{MARK} 12.5\n{MARK} 13.25\nother 1.0\n") == [12.5, 13.25]


@pytest.mark.parametrize("argv", [["--requests", "1"], ["--steps", "1"], ["--resolution", "100"]])
def test_bad_settings_are_usage_errors(argv, capsys):
    assert main(["bench", "resident", "--tiny", *argv]) == EXIT_ERROR
    assert "bench resident" in capsys.readouterr().err
