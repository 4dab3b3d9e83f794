"""The resident worker (``--serve``, job/resident.py) as a real subprocess, and its cache (job/cache.py).

The tiny-model tests share one serving process (module fixture), as the add-on does: each sends
its own requests on its own job and checks their answers, so the order of the tests only decides
what is already loaded, which each test measures from its own requests.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from worker_helpers import Served

from meshrefine_core.job.cache import GB, ResidentCache
from meshrefine_core.job.folder import JobDir
from meshrefine_core.job.images import depth_to_control, write_depth_png
from meshrefine_core.models.loading import model_bytes
from meshrefine_core.testing.tiny_sd import shared_tiny_models


def sphere_depth(res: int = 128, radius: float = 0.3) -> np.ndarray:
    yy, xx = (np.mgrid[:res, :res] + 0.5) / res - 0.5
    r2 = (xx**2 + yy**2) / radius**2
    return depth_to_control(2.0 - radius * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0)), r2 < 1.0)


def single_job(root, models_dir, steps: int = 2) -> JobDir:
    """A job whose ``single`` stage can run (its depth written) on the tiny models."""
    job = JobDir.create(
        root,
        {
            "prompt": "a mouse",
            "seed": 1,
            "models": {"dir": str(models_dir)},
            "single": {"steps": steps, "resolution": 64},
        },
    )
    write_depth_png(job.path("render/depth_start.png"), sphere_depth())
    return job


def toy_job(root) -> JobDir:
    job = JobDir.create(root)
    (job.root / "input.txt").write_text("abc")
    return job


@pytest.fixture(scope="module")
def tiny():
    return shared_tiny_models()


@pytest.fixture(scope="module")
def server():
    s = Served("--plugin", "slow_unet")
    s.until(lambda m: m["type"] == "ready")
    yield s
    assert s.close() == 0


# --------------------------------------------------------------------------- the cache, in process
def test_cache_keeps_within_budget_least_recently_used_first():
    released = []
    cache = ResidentCache(keep_gb=2.5)

    def put(slot, key, gb):
        return cache.get(
            slot, key, lambda: f"{slot}{key}", measure=lambda obj: int(gb * GB), release=lambda: released.append(slot)
        )

    put("a", 1, 1.0), put("b", 1, 1.0)
    assert put("a", 1, 9.0) == "a1" and cache.stats.hits == 1  # found again: a is now the most recent
    put("c", 1, 1.0)  # 3 GB > 2.5: b, the least recently used, goes
    assert list(cache.resident()) == ["a", "c"] and released == ["b"]
    put("c", 2, 1.0)  # a new key replaces the slot's entry
    assert released == ["b", "c"] and cache.stats.loads == 4
    put("d", 1, 5.0)  # alone over the budget: kept (it is in use), every other one goes
    assert list(cache.resident()) == ["d"] and cache.stats.evictions == 4
    cache.fit()  # between requests nothing is in use: the budget holds
    assert cache.resident() == {} and cache.clear() == []


def test_model_bytes_counts_each_tensor_once():
    class Pipe:
        def __init__(self):
            shared = torch.nn.Linear(4, 4)  # 16 + 4 float32
            self.components = {"a": shared, "b": torch.nn.Sequential(shared, torch.nn.Linear(4, 2)), "name": "x"}

    assert model_bytes(Pipe()) == (20 + 10) * 4
    assert model_bytes(torch.nn.BatchNorm1d(3)) == (3 + 3 + 3 + 3) * 4 + 8  # weights, bias, stats, counter


# --------------------------------------------------------------------------- one serving process
def test_second_request_does_not_reload(server, tiny, tmp_path):
    job = single_job(tmp_path / "job", tiny)
    server.send(id="first", job=str(job.root), stages=["single"])
    first = server.final("first")
    server.until(lambda m: m["type"] == "ready")
    server.send(id="second", job=str(job.root), stages=["single"], force=True)
    second = server.final("second")
    assert first["type"] == "done" and second["type"] == "done", (first, second)
    assert second["stages"] == {"single": "ran"}
    assert second["models"]["loads"] == 0 and second["models"]["hits"] >= 2  # SD + ControlNet, SAM
    assert {"single", "sam"} <= set(second["models"]["resident"])
    pids = {m["pid"] for m in server.of("first") + server.of("second") if m["type"] == "started"}
    assert len(pids) == 1
    assert all(m.get("id") == "second" for m in server.of("second"))  # every line of a request is tagged


def test_cancel_during_denoising_stops_within_one_step(server, tiny, tmp_path):
    job = single_job(tmp_path / "job", tiny, steps=30)
    server.send(id=7, job=str(job.root), stages=["single"])
    at = server.until(lambda m: m.get("id") == 7 and m["type"] == "progress" and m["message"] == "denoising")
    server.send(type="cancel", id=7)
    t0 = time.monotonic()
    end = server.final(7)
    seconds = time.monotonic() - t0
    steps = [m["step"] for m in server.of(7) if m["type"] == "progress" and m["message"] == "denoising"]
    assert end["type"] == "cancelled" and end["stage"] == "single"
    assert max(steps) <= at["step"] + 1, steps  # the step under way when the cancel came, no more
    assert seconds < 10, seconds  # a step takes about 0.3 s here (slow_unet); generous for a shared machine
    assert JobDir.open(job.root).data["stages"]["single"]["status"] == "cancelled"
    server.until(lambda m: m["type"] == "ready")
    server.send(id=8, job=str(job.root), stages=["single"], set={"single.steps": 2})
    after = server.final(8)
    assert after["type"] == "done" and after["models"]["loads"] == 0  # still loaded after the cancel


def test_cancel_of_a_queued_request_drops_it(server, tmp_path):
    job = toy_job(tmp_path / "job")
    server.send(id="long", job=str(job.root), stages=["sleepy"])
    server.until(lambda m: m.get("id") == "long" and m["type"] == "progress")
    server.send(id="queued", job=str(job.root), stages=["toy_a"])
    server.send(type="cancel", id="queued")
    dropped = server.final("queued")
    assert dropped["type"] == "cancelled" and dropped["stage"] is None
    server.send(type="cancel", id="long")
    assert server.final("long")["type"] == "cancelled"
    assert not any(m["type"] == "started" for m in server.of("queued"))
    assert not job.path("a/out.txt").exists()


def test_errors_leave_the_worker_ready(server, tmp_path):
    job = toy_job(tmp_path / "job")
    server.send(id="crash", job=str(job.root), stages=["crash"])
    crash = server.final("crash")
    assert crash["type"] == "error" and "ZeroDivisionError" in crash["message"] and crash["traceback"]
    server.send(id="nojob", stages=["toy_a"])
    assert "no 'job'" in server.final("nojob")["message"]
    server.send(id="typo", job=str(job.root), stages=["toy_a"], set={"toy_a.suffix": "!", "refine.iterz": 3})
    assert server.final("typo")["type"] == "error"
    server.proc.stdin.write("not json at all\n")
    server.send(id="ok", job=str(job.root), stages="toy_a,toy_b")
    ok = server.final("ok")
    assert ok["type"] == "done" and ok["stages"] == {"toy_a": "ran", "toy_b": "ran"}
    assert (job.root / "b/out.txt").read_text() == "CBA"


def test_tiny_budget_evicts(server, tiny, tmp_path):
    """``models.keep_gb`` (here near 0) releases the least recently used models, and what is over the
    budget after the request: the next request loads again."""
    job = single_job(tmp_path / "job", tiny)
    server.send(id="tight", job=str(job.root), stages=["single"], set={"models": {"keep_gb": 1e-9}})
    tight = server.final("tight")
    assert tight["type"] == "done", tight
    assert tight["models"]["keep_gb"] == 1e-9 and tight["models"]["resident"] == {}
    assert tight["models"]["evictions"] >= 2  # SD + ControlNet when SAM came, then SAM after the request
    ready = server.until(lambda m: m["type"] == "ready")
    assert ready["models"] == {}
    server.send(id="again", job=str(job.root), stages=["single"], force=True)
    again = server.final("again")
    assert again["type"] == "done" and again["models"]["loads"] >= 1


# --------------------------------------------------------------------------- lifecycle
def test_stdin_eof_cancels_and_exits_cleanly(tmp_path):
    job = toy_job(tmp_path / "job")
    s = Served()
    s.send(id=1, job=str(job.root), stages=["sleepy"])
    s.until(lambda m: m.get("id") == 1 and m["type"] == "progress")
    s.send(id=2, job=str(job.root), stages=["toy_a"])
    assert s.close() == 0
    assert s.final(1)["type"] == "cancelled" and s.final(2)["type"] == "cancelled"
    assert s.until(lambda m: m["type"] == "exit")["reason"] == "stdin closed"
    assert JobDir.open(job.root).data["stages"]["sleepy"]["status"] == "cancelled"


def test_idle_timeout_releases_models_then_exits(tiny, tmp_path):
    job = single_job(tmp_path / "job", tiny)
    s = Served("--idle-timeout", "1", "--idle-exit", "4")
    s.send(id=1, job=str(job.root), stages=["single"])
    assert s.final(1)["models"]["resident"]
    t0 = time.monotonic()
    released = s.until(lambda m: m["type"] == "log" and "released" in m["message"], timeout=30)
    assert "single" in released["message"] and "sam" in released["message"]
    assert s.until(lambda m: m["type"] == "exit", timeout=30)["reason"] == "idle"
    assert 3 <= time.monotonic() - t0 < 30
    assert s.proc.wait(timeout=30) == 0


# --------------------------------------------------------------------------- the add-on's client (no bpy)
def _drain(run, timeout=120.0) -> list[dict]:
    msgs, t0 = [], time.monotonic()
    while not run.finished():
        msgs += run.messages()
        assert time.monotonic() - t0 < timeout, "the request did not finish"
        time.sleep(0.02)
    return msgs + run.messages()


def test_client_reuses_the_process_and_restarts_it_after_a_crash(tmp_path, monkeypatch):
    import os
    import signal
    import sys
    from pathlib import Path

    from addon.worker_client import ResidentWorker, WorkerConfig

    tests = Path(__file__).resolve().parent
    monkeypatch.setenv("PYTHONPATH", str(tests))
    cfg = WorkerConfig(python=sys.executable, core_parent=str(tests.parent), plugins=["stage_plugins"], device="cpu")
    job = toy_job(tmp_path / "job")
    server = ResidentWorker(cfg)
    try:
        first = server.request(job.root, ["toy_a"])
        first.start()
        _drain(first)
        second = server.request(job.root, ["toy_a", "toy_b"], force=True)
        second.start()
        msgs = _drain(second)
        assert first.outcome() == second.outcome() == ("done", "", "")
        assert first.pid == second.pid and server.starts == 1
        assert [m["type"] for m in msgs][0] == "started" and msgs[-1]["stages"] == {"toy_a": "ran", "toy_b": "ran"}

        doomed = server.request(job.root, ["sleepy"])
        doomed.start()
        while not any(m["type"] == "progress" for m in doomed.messages()):
            time.sleep(0.02)
        os.kill(doomed.pid, signal.SIGKILL)  # a segfault or an out-of-memory kill
        _drain(doomed, timeout=30)
        status, message, hint = doomed.outcome()
        assert status == "error" and "stopped unexpectedly" in message and "SIGKILL" in message
        assert str(job.root / "worker.log") in hint

        after = server.request(job.root, ["toy_a"], force=True)
        after.start()
        _drain(after)
        assert after.outcome()[0] == "done" and after.pid != first.pid and server.starts == 2
        assert "request" in (job.root / "worker.log").read_text()
    finally:
        server.stop()
    assert not server.alive()


def test_client_starts_a_new_worker_after_the_idle_exit(tmp_path, monkeypatch):
    import sys
    from pathlib import Path

    from addon.worker_client import ResidentWorker, WorkerConfig

    tests = Path(__file__).resolve().parent
    monkeypatch.setenv("PYTHONPATH", str(tests))
    cfg = WorkerConfig(python=sys.executable, core_parent=str(tests.parent), plugins=["stage_plugins"], device="cpu")
    cfg.idle_exit_s = 1.0
    job = toy_job(tmp_path / "job")
    server = ResidentWorker(cfg)
    try:
        first = server.request(job.root, ["toy_a"])
        first.start()
        _drain(first)
        t0 = time.monotonic()
        while server.alive():
            assert time.monotonic() - t0 < 30, "no idle exit"
            time.sleep(0.05)
        assert server.exiting and server.proc.returncode == 0
        second = server.request(job.root, ["toy_a"], force=True)
        second.start()
        _drain(second)
        assert second.outcome()[0] == "done" and server.starts == 2
    finally:
        server.stop()
