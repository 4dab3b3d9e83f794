"""Nothing lost, nothing wrong in the job folder: one process at a
time, --set checked before it is saved, clear errors for damaged job.json, full or read-only disks,
cleanup after a kill, cancel and exit codes, and a stage hash that sees every input."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import stage_plugins  # noqa: F401  (registers the toy stages)
from worker_helpers import start_worker, worker_env

from meshrefine_core.cli import main
from meshrefine_core.job import folder as jobdir
from meshrefine_core.job.errors import EXIT_CANCELLED, EXIT_ERROR, InputError, JobDirError, MeshRefineError
from meshrefine_core.job.folder import JobDir
from meshrefine_core.job.runner import STAGES, apply_overrides, is_up_to_date, run_stages, stage_hash


def _wait_for_progress(p) -> dict:
    for raw in p.stdout:
        msg = json.loads(raw)
        if msg["type"] == "progress":
            return msg
    raise AssertionError(f"no progress line; stderr: {p.stderr.read().decode()[-2000:]}")


def _lines(raw: bytes) -> list[dict]:
    return [json.loads(x) for x in raw.decode().splitlines() if x.strip()]


@pytest.fixture
def job(tmp_path):
    j = JobDir.create(tmp_path / "job", {"prompt": "a mouse"})
    (j.root / "input.txt").write_text("abc")
    return j


def _bytes(job) -> bytes:
    return (job.root / "job.json").read_bytes()


# --------------------------------------------------------------------------- item 3: one process at a time
def test_second_run_is_refused_naming_the_first(job):
    p = start_worker(job.root, "sleepy", text=False)
    try:
        _wait_for_progress(p)
        with pytest.raises(JobDirError, match=rf"another process is using the job .*process {p.pid}") as e:
            run_stages(JobDir.open(job.root), ["toy_a"])
        assert "sleepy" in e.value.message and "cancel" in e.value.hint
        with pytest.raises(JobDirError, match="another process"):
            apply_overrides(JobDir.open(job.root), {"sleepy": {"steps": 3}})
        assert "toy_a" not in JobDir.open(job.root).data["stages"]  # the refused run wrote nothing
        p.stdin.write(b"cancel\n")
        p.stdin.flush()
        assert p.wait(timeout=60) == EXIT_CANCELLED
    finally:
        p.kill()
    assert run_stages(JobDir.open(job.root), ["toy_a"]) == {"toy_a": "ran"}  # free again


def test_worker_refused_while_cli_runs(job):
    """The other direction, through the worker's protocol: an error line naming the holder."""
    with job.lock("a test run"):
        p = start_worker(job.root, "toy_a", text=False)
        out, _ = p.communicate(timeout=60)
    err = [m for m in _lines(out) if m["type"] == "error"]
    assert p.returncode == EXIT_ERROR and err and f"process {os.getpid()}" in err[0]["message"]
    assert "a test run" in err[0]["message"]


def test_killed_holder_releases_the_lock_and_its_stage_is_interrupted(job):
    p = start_worker(job.root, "sleepy", text=False)
    _wait_for_progress(p)
    p.kill()  # SIGKILL: no cleanup at all
    p.wait(timeout=30)
    assert JobDir.open(job.root).data["stages"]["sleepy"]["status"] == "running"
    (job.root / "a").mkdir()
    stray = job.root / "a" / ".out.txt.k3j_9x0a.tmp"  # what atomic_write_bytes leaves when killed
    stray.write_text("half")
    mine = job.root / "a" / "notes.tmp"  # a user's file of a similar name stays
    mine.write_text("mine")
    logs = []
    assert run_stages(JobDir.open(job.root), ["toy_a"], log=logs.append) == {"toy_a": "ran"}
    rec = JobDir.open(job.root).data["stages"]["sleepy"]
    assert rec["status"] == "interrupted" and rec["hash"] is None
    assert not stray.exists() and mine.read_text() == "mine"
    assert any("interrupted" in m for m in logs) and any(".out.txt.k3j_9x0a.tmp" in m for m in logs)


def test_stale_copy_never_overwrites_a_newer_record(job):
    """Two JobDir objects opened before either wrote: each change is read-modify-write."""
    a, b = JobDir.open(job.root), JobDir.open(job.root)
    run_stages(a, ["toy_a"])
    b.set_stage("sleepy", status="pending")  # b's memory predates a's run
    b.update_params({"toy_a": {"suffix": "?"}})
    d = JobDir.open(job.root).data
    assert d["stages"]["toy_a"]["status"] == "done" and d["params"]["toy_a"] == {"suffix": "?"}
    assert d["params"]["prompt"] == "a mouse"


# --------------------------------------------------------------------------- item 4: --set checked first
@pytest.mark.parametrize(
    "override, words",
    [
        ({"refine": {"iterz": 5}}, "unknown refine parameter"),
        ({"refin": {"iters": 3}}, "unknown stage or parameter 'refin'"),
        ({"refine": {"iters": "many"}}, "refine.iters = 'many' is not an integer"),
        ({"refine": 7}, "not an object"),
        ({"seed": -1}, "seed = -1 is outside"),
        ({"prompt": 3}, "prompt = 3 is not a string"),
    ],
)
def test_bad_override_is_refused_and_not_saved(job, override, words):
    before = _bytes(job)
    with pytest.raises(InputError, match=words):
        apply_overrides(job, override)
    assert _bytes(job) == before
    apply_overrides(job, {"refine": {"iters": 3}})  # the job still takes good values
    assert JobDir.open(job.root).params["refine"] == {"iters": 3}


def test_cli_set_typo_exits_1_and_leaves_job_json(job, capsys):
    before = _bytes(job)
    assert main(["reconstruct", str(job.root), "--set", "refine.iterz=5", "--quiet", "--device", "cpu"]) == EXIT_ERROR
    assert main(["reconstruct", str(job.root), "--set", "refin.iters=3", "--quiet", "--device", "cpu"]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert "unknown refine parameter(s): iterz" in err and "unknown stage or parameter 'refin'" in err
    assert "hint:" in err and _bytes(job) == before


def test_worker_set_typo_is_error_line_and_leaves_job_json(job):
    before = _bytes(job)
    p = start_worker(job.root, "toy_a", "--set", "toy_a.suffix=1", "--set", "refine.lr=NaN", text=False)
    out, _ = p.communicate(timeout=60)
    err = [m for m in _lines(out) if m["type"] == "error"]
    assert p.returncode == EXIT_ERROR and "refine.lr = nan is not a finite number" in err[0]["message"]
    assert _bytes(job) == before


def test_run_checks_every_stage_before_any_work(job):
    """A bad refine parameter stops `run` before render/toy stages spend time."""
    job.update_params({"refine": {"resolution": 12000}})  # written by hand, bypassing the checks
    with pytest.raises(InputError, match=r"refine.resolution = 12000 is outside \[0, 2048\]"):
        run_stages(job, ["toy_a", "refine"])
    assert "toy_a" not in JobDir.open(job.root).data["stages"]


# --------------------------------------------------------------------------- item 10: damaged job.json
@pytest.mark.parametrize(
    "damage, words",
    [
        (lambda d: [d], "not a MeshRefine job file"),
        (lambda d: {**d, "stages": None}, "'stages' is null, not an object"),
        (lambda d: {**d, "params": [1]}, "'params' is \\[1\\], not an object"),
        (lambda d: {**d, "stages": {"render": "done"}}, "record of stage\\(s\\) render is not an object"),
    ],
)
def test_damaged_job_json_is_a_clear_error(job, damage, words):
    f = job.root / "job.json"
    f.write_text(json.dumps(damage(json.loads(f.read_text()))))
    with pytest.raises(JobDirError, match=words) as e:
        JobDir.open(job.root)
    assert e.value.hint
    assert main(["reconstruct", str(job.root), "--quiet", "--device", "cpu"]) == EXIT_ERROR


def test_job_json_not_utf8_is_a_clear_error(job):
    (job.root / "job.json").write_bytes(b"\xff\xfe{}")
    with pytest.raises(JobDirError, match="unreadable"):
        JobDir.open(job.root)


# --------------------------------------------------------------------------- item 9: full or read-only disk
@pytest.fixture
def small_disk(tmp_path):
    """A 2 MiB tmpfs (needs mount rights: root or a user namespace)."""
    where = tmp_path / "small"
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(where)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (not root?): {r.stderr.strip()}")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


def test_disk_full_before_the_work(small_disk):
    j = JobDir.create(small_disk / "job")  # job.json fits, the 64 MB a run needs does not
    with pytest.raises(JobDirError, match=r"only \d+ MB free on the disk holding the job") as e:
        run_stages(j, ["hog"])
    assert "free at least 64 MB" in e.value.hint
    assert "hog" not in JobDir.open(j.root).data["stages"]


def test_disk_full_during_a_stage_is_recorded(small_disk, monkeypatch):
    monkeypatch.setattr(jobdir, "MIN_FREE_BYTES", 2**20 // 2)
    j = JobDir.create(small_disk / "job", {"hog": {"bytes": 4 * 2**20}})
    with pytest.raises(JobDirError, match="the disk is full") as e:
        run_stages(j, ["hog"])
    assert str(small_disk) in e.value.message and "free space" in e.value.hint
    rec = JobDir.open(j.root).data["stages"]["hog"]  # recorded although the disk is still full
    assert rec["status"] == "failed" and rec["hash"] is None and "disk is full" in rec["error"]


def test_read_only_output_folder_found_before_the_work(job):
    ro = job.root / "a"
    ro.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here (not root?): {r.stderr.strip()}")
    try:
        with pytest.raises(JobDirError, match=rf"{ro} is not writable") as e:
            run_stages(job, ["toy_a"])
        assert "write to" in e.value.hint
        assert "toy_a" not in JobDir.open(job.root).data["stages"]  # nothing ran, nothing recorded
    finally:
        subprocess.run(["umount", "-l", str(ro)], check=False)


# --------------------------------------------------------------------------- item 11: worker stdin
def test_worker_ignores_garbage_on_stdin_and_still_cancels(job):
    p = start_worker(job.root, "sleepy", text=False)
    try:
        _wait_for_progress(p)
        p.stdin.write(b'\xff\xfe\x00 not utf-8\n{"type": "nonsense"}\n\n')
        p.stdin.flush()
        time.sleep(0.5)
        assert p.poll() is None  # garbage neither stopped nor cancelled it
        p.stdin.write(b"cancel\n")
        p.stdin.flush()
        assert p.wait(timeout=60) == EXIT_CANCELLED
    finally:
        p.kill()
    assert JobDir.open(job.root).data["stages"]["sleepy"]["status"] == "cancelled"


def test_worker_garbage_does_not_count_as_eof(job):
    apply_overrides(job, {"sleepy": {"steps": 60}})
    p = start_worker(job.root, "sleepy", "--cancel-on-eof", text=False)
    try:
        _wait_for_progress(p)
        p.stdin.write(b"\x80\x81\x82\n\xc3\x28\n")
        p.stdin.flush()
        out = p.stdout.read()  # stdin stays open until the job is done
        assert p.wait(timeout=60) == 0, p.stderr.read().decode()[-2000:]
    finally:
        p.kill()
    assert _lines(out)[-1]["type"] == "done"


# --------------------------------------------------------------------------- item 12: cancel, exit codes
def test_ctrl_c_in_a_stage_records_cancelled(job):
    with pytest.raises(KeyboardInterrupt):
        run_stages(job, ["interrupted"])
    rec = JobDir.open(job.root).data["stages"]["interrupted"]
    assert rec["status"] == "cancelled" and rec["hash"] is None and rec["error"] == "cancelled by the user"


def test_sigterm_to_the_cli_records_cancelled(job, tmp_path):
    """The CLI's own main() with the toy "sleepy" stage behind `reconstruct`, stopped by SIGTERM."""
    script = tmp_path / "run_cli.py"
    script.write_text(
        "import sys, stage_plugins\n"
        "from meshrefine_core import cli\n"
        "from meshrefine_core.job.folder import JobDir\n"
        "from meshrefine_core.job.runner import run_stages\n"
        "cli.cmd_reconstruct = lambda args: run_stages(JobDir.open(args.job_dir), ['sleepy']) and 0\n"
        "sys.exit(cli.main(['reconstruct', sys.argv[1]]))\n"
    )
    p = subprocess.Popen([sys.executable, str(script), str(job.root)], stderr=subprocess.PIPE, env=worker_env())
    deadline = time.time() + 60
    while time.time() < deadline and JobDir.open(job.root).data["stages"].get("sleepy", {}).get("status") != "running":
        time.sleep(0.1)
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=60) == EXIT_CANCELLED, p.stderr.read().decode()[-2000:]
    rec = JobDir.open(job.root).data["stages"]["sleepy"]
    assert rec["status"] == "cancelled" and rec["hash"] is None


@pytest.mark.parametrize("argv", [["run"], ["nonsense"], ["reconstruct", "--iters", "x", "j"], []])
def test_usage_errors_exit_1(argv, capsys):
    assert main(argv) == EXIT_ERROR


def test_empty_stage_list_is_an_error(job, capsys):
    with pytest.raises(MeshRefineError, match="no stages"):
        run_stages(job, [])
    p = start_worker(job.root, "", text=False)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == EXIT_ERROR and _lines(out)[-1]["type"] == "error"
    assert "no stages given" in _lines(out)[-1]["message"]
    mesh = job.root / "input.txt"
    assert (
        main(["run", str(mesh), "--prompt", "x", "--job", str(job.root / "j2"), "--stages", "", "--quiet"])
        == EXIT_ERROR
    )
    assert "no stages given" in capsys.readouterr().err


# --------------------------------------------------------------------------- item 18: the stage hash
@pytest.mark.parametrize("name", ["render", "single", "multiview", "masks", "refine", "texture"])
def test_hash_sees_globals_version_params_and_upstream(job, name):
    stage = STAGES[name]
    h = stage_hash(job, stage)
    for key in stage.param_keys:  # prompt, negative_prompt, seed, models: each changes the hash
        job.update_params({key: {"dir": "/elsewhere"} if key == "models" else 12345 if key == "seed" else "other"})
        assert stage_hash(job, stage) != h, f"{name}'s hash ignores {key}"
        h = stage_hash(job, stage)
    job.update_params({name: {"anything": 1}})
    assert stage_hash(job, stage) != h
    h = stage_hash(job, stage)
    bumped = type(stage)(**{**stage.__dict__, "version": stage.version + "+1"})
    assert stage_hash(job, bumped) != h, f"{name}'s hash ignores the stage version"
    for up in stage.depends:
        job.set_stage(up, hash="a different upstream result")
        assert stage_hash(job, stage) != h
    assert ("prompt" in stage.param_keys) == (name == "single")  # the prompt reaches the pipeline through single


@pytest.mark.parametrize("name", ["single", "multiview", "masks"])
def test_hash_ignores_the_model_memory_budget(job, name):
    """models.keep_gb (how many GB of models stay loaded) changes no result, so no stage's hash."""
    stage = STAGES[name]
    job.update_params({"models": {"dir": "/models"}})
    h = stage_hash(job, stage)
    job.update_params({"models": {"keep_gb": 0.5}})
    assert job.params["models"] == {"dir": "/models", "keep_gb": 0.5}
    assert stage_hash(job, stage) == h
    job.update_params({"models": {"dir": "/elsewhere"}})
    assert stage_hash(job, stage) != h


def test_changed_keep_gb_does_not_rerun_a_stage(job, monkeypatch):
    monkeypatch.setattr(STAGES["toy_prompt"], "param_keys", ["prompt", "models"])
    assert run_stages(job, ["toy_prompt"]) == {"toy_prompt": "ran"}
    apply_overrides(job, {"models": {"keep_gb": 2}})
    assert run_stages(job, ["toy_prompt"]) == {"toy_prompt": "skipped"}
    apply_overrides(job, {"models": {"dtype": "float16"}})
    assert run_stages(job, ["toy_prompt"]) == {"toy_prompt": "ran"}


def test_cli_run_honours_the_jobs_model_budget(tmp_path, monkeypatch):
    """``meshrefine run --set models.keep_gb=G`` bounds the process's resident cache as the worker's does."""
    from pathlib import Path

    from meshrefine_core.job.cache import RESIDENT

    monkeypatch.setattr(RESIDENT, "keep_gb", 8.0)
    spot = Path(__file__).resolve().parent.parent / "meshrefine_core/data/meshes/spot.obj"
    argv = ["run", str(spot), "--prompt", "x", "--job", str(tmp_path / "j"), "--stages", "render", "--quiet"]
    assert main([*argv, "--set", "models.keep_gb=0.5"]) == 0
    assert RESIDENT.keep_gb == 0.5


def test_changed_prompt_reruns_the_stage_and_what_follows(job):
    assert run_stages(job, ["toy_prompt", "toy_after"]) == {"toy_prompt": "ran", "toy_after": "ran"}
    assert run_stages(job, ["toy_prompt", "toy_after"]) == {"toy_prompt": "skipped", "toy_after": "skipped"}
    apply_overrides(job, {"prompt": "a cat"})
    assert run_stages(job, ["toy_prompt", "toy_after"]) == {"toy_prompt": "ran", "toy_after": "ran"}
    assert (job.root / "q/out.txt").read_text() == "cba:tac a"


def test_version_bump_and_force_rerun(job, monkeypatch):
    run_stages(job, ["toy_prompt", "toy_after"])
    monkeypatch.setattr(STAGES["toy_prompt"], "version", "2")
    assert not is_up_to_date(job, STAGES["toy_prompt"])
    assert run_stages(job, ["toy_prompt", "toy_after"]) == {"toy_prompt": "ran", "toy_after": "ran"}
    assert run_stages(job, ["toy_prompt", "toy_after"], force=True) == {"toy_prompt": "ran", "toy_after": "ran"}


def test_stage_that_writes_nothing_is_failed(job):
    with pytest.raises(MeshRefineError, match="finished without writing lazy/out.txt"):
        run_stages(job, ["lazy"])
    rec = JobDir.open(job.root).data["stages"]["lazy"]
    assert rec["status"] == "failed" and rec["hash"] is None
