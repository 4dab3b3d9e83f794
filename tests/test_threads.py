"""The CPU thread policy (job/threads.py), applying it (mesh/backend.py), the competitor processes of
``bench refine --competitors`` (cli/bench/competitors.py) and the benchmark's slowdown record."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from meshrefine_core.cli.bench.competitors import competing
from meshrefine_core.job import threads
from meshrefine_core.mesh import backend

ROOT = Path(__file__).resolve().parent.parent


def test_configure_env_sets_what_is_unset_and_keeps_the_users():
    env = {"OMP_WAIT_POLICY": "ACTIVE"}
    got = threads.configure_env(env)
    assert env["OMP_WAIT_POLICY"] == "ACTIVE" and got["OMP_WAIT_POLICY"] == "ACTIVE"
    assert env["KMP_BLOCKTIME"] == "0"
    assert set(got) == {*threads.WAIT_ENV, *threads.COUNT_ENV}
    assert got["OMP_NUM_THREADS"] == got["NUMBA_NUM_THREADS"] == str(threads.cores_available())
    assert threads.configure_env({threads.ENV_THREADS: "1"})["NUMBA_NUM_THREADS"] == "1"


@pytest.mark.parametrize("cores,fixed,expected", [(2, None, 2), (8, None, 8), (2, "3", 3), (2, "0", 1)])
def test_thread_count(cores, fixed, expected):
    assert threads.thread_count(cores, fixed) == expected


def test_threads_now_is_the_affinity_unless_fixed():
    assert threads.threads_now({}) == threads.cores_available() >= 1
    assert threads.threads_now({threads.ENV_THREADS: "1"}) == 1


def test_the_entries_set_the_wait_policy_before_torch_loads():
    """The CLI sets the policy's environment first; torch (and so its OpenMP runtime) is not loaded yet."""
    code = (
        "import os, sys\n"
        "from meshrefine_core.cli import main\n"
        "main(['models', 'list'])\n"
        "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH', os.environ.get('OMP_WAIT_POLICY'))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in (*threads.WAIT_ENV, *threads.COUNT_ENV)}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.stdout.strip().splitlines()[-1] == "NO-TORCH PASSIVE", out.stderr[-2000:]


def test_set_threads_applies_to_torch_and_numba():
    import torch

    before = torch.get_num_threads()
    try:
        got = backend.set_threads(1)
        assert got["torch"] == 1 and (got["numba"] in (1, None))
    finally:
        backend.set_threads(before)


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_competitors_compute_and_are_stopped():
    with competing(2, settle_s=0.0) as procs:
        assert len(procs) == 2
        time.sleep(1.0)
        used = [_cpu_seconds(p.pid) for p in procs]
        assert all(u > 0.2 for u in used), used  # busy, not waiting
    assert all(p.poll() is not None for p in procs)


def test_bench_row_records_the_slowdown():
    from meshrefine_core.cli.bench.refine import bench_one

    spot = ROOT / "meshrefine_core" / "data" / "meshes" / "spot.obj"
    row = bench_one(spot, iters=10, samples=2000, competitors=1)
    comp = row["competitors"]
    assert comp["n"] == 1 and comp["seconds_alone"] == row["seconds"] and comp["seconds_shared"] > 0
    assert comp["slowdown"] == pytest.approx(comp["seconds_shared"] / comp["seconds_alone"], rel=0.02)
    assert comp["threads"]["torch"] >= 1 and comp["threads_alone"]["torch"] >= 1
