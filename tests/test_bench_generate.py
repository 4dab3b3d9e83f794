"""``meshrefine bench generate``: its arithmetic, the full-size models cache, and one run on the tiny models."""

from __future__ import annotations

import json

import pytest

from meshrefine_core import cli
from meshrefine_core.cli.bench import generate as bg
from meshrefine_core.testing import full_size

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest


def test_per_step_and_projection():
    assert bg.per_step([1.0]) is None
    assert bg.per_step([1.0, 1.5, 2.5]) == pytest.approx(0.75)
    assert bg.at_defaults(10.0, 2, 20, 0.5) == (19.0, True)
    assert bg.at_defaults(10.0, 20, 20, 0.5) == (10.0, False)
    assert bg.at_defaults(10.0, 1, 20, None) == (10.0, False)  # no step time: nothing to project with


def _row(stage, seconds, projected=False):
    return bg.StageRow(stage, 256, 1.0, 0.0, 2, 0.5, 0.1, seconds, 20, seconds, projected, 100.0, "process RSS")


def test_fast_vs_standard_ratio_and_goal():
    fv = bg.fast_vs_standard([_row("single", 40.0, True), _row("single-fast", 8.0)])
    assert fv["ratio"] == pytest.approx(0.2) and fv["met"] and fv["standard_projected"]
    assert not bg.fast_vs_standard([_row("single", 40.0), _row("single-fast", 12.0)])["met"]
    assert bg.fast_vs_standard([_row("single", 40.0)]) is None


def test_settings_are_checked():
    with pytest.raises(ValueError, match="unknown stage"):
        bg.BenchSettings(stages=("single", "paint")).validate()
    with pytest.raises(ValueError, match="--steps"):
        bg.BenchSettings(steps=0).validate()
    with pytest.raises(ValueError, match="--resolution"):
        bg.BenchSettings(resolution=500).validate()
    assert bg.BenchSettings().single_resolution() == 256 and bg.BenchSettings().multiview_resolution(256) == 128
    assert bg.BenchSettings(device="cuda").single_resolution() == 512


def test_cli_refuses_bad_arguments(capsys):
    assert cli.main(["bench", "generate", "--device", "cpu", "--stages", "single,paint"]) != 0
    assert "unknown stage" in capsys.readouterr().err


def test_full_size_cache_builds_once_and_rebuilds_a_stale_version(tmp_path, monkeypatch):
    built = []

    def fake(folder, root):
        built.append(folder.name)
        folder.mkdir(parents=True)
        (folder / "config.json").write_text("{}")

    monkeypatch.setattr(full_size, "BUILDERS", {n: fake for n in full_size.NAMES})
    got = full_size.full_size_models(tmp_path, ["controlnet-depth"])
    assert got == {"controlnet-depth": tmp_path / "controlnet-depth"}
    assert built == [".sd15.building", ".controlnet-depth.building"]  # what it is made from comes first
    assert full_size.is_built(tmp_path / "sd15") and not (tmp_path / ".sd15.building").exists()
    full_size.full_size_models(tmp_path, ["sd15", "controlnet-depth"])
    assert len(built) == 2  # cached
    monkeypatch.setattr(full_size, "VERSION", full_size.VERSION + 1)
    full_size.full_size_models(tmp_path, ["sd15"])
    assert built[-1] == ".sd15.building"
    with pytest.raises(ValueError, match="no full-size builder"):
        full_size.full_size_models(tmp_path, ["sd99"])


def test_tiny_run_of_every_stage(tmp_path):
    out = tmp_path / "bench.json"
    s = bg.BenchSettings(device="cpu", steps=2, tiny=True, cache=str(tmp_path / "models"))
    res = bg.bench_generate(s, json_path=str(out), verbose=False)
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    rows = {r["stage"]: r for r in res["rows"]}
    assert list(rows) == list(bg.STAGES)
    assert rows["single"]["steps"] == 2 and rows["single"]["projected"] and rows["single"]["default_steps"] == 20
    assert rows["single-fast"]["steps"] == 4 and not rows["single-fast"]["projected"]
    assert "LCMScheduler" in rows["single-fast"]["note"] and "UniPC" in rows["single"]["note"]
    assert rows["multiview"]["steps"] == 2 and rows["multiview"]["default_steps"] == 50
    assert rows["masks"]["steps"] == 2 and rows["masks"]["default_steps"] == 6
    for r in rows.values():
        assert r["cold_load_s"] > 0 and r["warm_load_s"] < r["cold_load_s"] and r["peak_mib"] > 100
        assert r["step_s"] > 0 and r["default_run_s"] >= r["run_s"] > 0
    assert rows["single"]["decode_s"] > 0 and rows["multiview"]["decode_s"] > 0
    assert res["fast_vs_standard"]["resolution"] == 128 and res["models"].startswith("tiny")
    assert "fast vs standard" in bg.format_table(res)
