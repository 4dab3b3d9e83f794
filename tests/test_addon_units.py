"""The add-on's bpy-free parts: the core's numpy-only PNG/PLY I/O it uses, job preparation, the worker client,
the dependency tools, and that everything the add-on imports from the core is free of torch, trimesh and Pillow.

These import ``addon.<module>`` without Blender (addon/__init__ imports bpy only on register()).
"""

from __future__ import annotations

import math
import os
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import trimesh
from blender_helpers import ADDON_BLOCKED, addon_core_modules, addon_imports

from addon import deps
from addon import job as addon_job
from addon.worker_client import WorkerConfig, WorkerProcess, build_env, describe_exit
from meshrefine_core.job import images, png
from meshrefine_core.job.cameras import CameraRig
from meshrefine_core.job.folder import JobDir
from meshrefine_core.mesh import ply
from meshrefine_core.mesh.io import Normalisation
from meshrefine_core.stages.prepare import load_coarse, prepare_job

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"


# --------------------------------------------------------------------------- PNG
def test_png_writer_matches_core_decoders(tmp_path):
    rng = np.random.default_rng(0)
    n = rng.normal(size=(16, 20, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    mask = (rng.random((16, 20)) > 0.5).astype(np.float32)
    rgba = images.encode_normals(n, mask)
    png.write_png(tmp_path / "n.png", rgba)
    n2, m2 = images.read_normal_png(tmp_path / "n.png")
    ref_n, ref_m = images.decode_normals(rgba)
    assert np.array_equal(n2, ref_n) and np.array_equal(m2, ref_m)

    png.write_png(tmp_path / "m.png", rgba[..., 3])
    assert np.array_equal(images.read_mask_png(tmp_path / "m.png"), mask)

    control = images.depth_to_control(rng.random((9, 7)) + 1.0, np.ones((9, 7)))
    png.write_png(tmp_path / "d.png", images.encode_depth(control))  # what addon/render.py writes
    got = images.read_depth_png(tmp_path / "d.png")
    assert np.abs(got - control).max() < 1e-4
    images.write_depth_png(tmp_path / "d_pil.png", control)  # what the core's render stage writes
    assert np.array_equal(got, images.read_depth_png(tmp_path / "d_pil.png"))
    assert got.max() == pytest.approx(1.0) and got.min() == pytest.approx(images.DEPTH_FAR_LEVEL, abs=1e-4)

    with pytest.raises(ValueError):
        png.encode_png(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ValueError):
        png.encode_png(np.zeros((4, 4), np.float32))


# --------------------------------------------------------------------------- PLY
def test_ply_reads_trimesh_and_trimesh_reads_ours(tmp_path):
    m = trimesh.creation.icosphere(2)
    for enc in ("binary", "ascii"):
        p = tmp_path / f"{enc}.ply"
        m.export(p, encoding=enc)
        v, f = ply.read_ply(p)
        assert np.abs(v - m.vertices).max() < 1e-6 and np.array_equal(f, m.faces)
    p = tmp_path / "ours.ply"
    ply.write_ply(p, m.vertices, m.faces)
    back = trimesh.load(p, process=False)
    assert np.array_equal(back.vertices, m.vertices) and np.array_equal(back.faces, m.faces)
    (tmp_path / "quad.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"
    )
    assert ply.read_ply(tmp_path / "quad.ply")[1].tolist() == [[0, 1, 2], [0, 2, 3]]
    (tmp_path / "bad.ply").write_bytes(b"not a ply")
    with pytest.raises(Exception, match="not a readable PLY"):
        ply.read_ply(tmp_path / "bad.ply")


def test_ply_header_is_the_add_ons():
    """The same mesh gives the same bytes as the add-on's writer always gave (coarse.ply is hashed)."""
    data = ply.encode_ply(np.eye(3), [[0, 1, 2]])
    assert data.startswith(
        b"ply\nformat binary_little_endian 1.0\ncomment MeshRefine (Blender add-on)\n"
        b"element vertex 3\nproperty double x\n"
    )
    assert len(data) == data.index(b"end_header\n") + 11 + 3 * 24 + 13


# --------------------------------------------------------------------------- the add-on imports no torch
def test_addon_imports_only_torch_free_core_modules():
    """Blender's Python has no torch, trimesh or Pillow: every add-on module imports only the standard
    library, numpy, Blender's modules and the add-on itself; the core modules it uses (all named in
    addon/_core.py) import with torch, trimesh, Pillow, scipy and numba unavailable."""
    allowed = set(sys.stdlib_module_names) | {"numpy", "bpy", "mathutils", "gpu", "bmesh", "addon_utils"}
    outside = {(f, name) for f, name in addon_imports() if name not in allowed}
    assert not outside, f"add-on modules import outside Blender's Python: {sorted(outside)}"
    core = addon_core_modules()
    assert {"mesh.ply", "job.png", "mesh.clean", "job.folder"} <= set(core)
    code = f"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {sorted(ADDON_BLOCKED)!r}:
            raise ImportError(f"{{name}} is not available in Blender")
sys.meta_path.insert(0, Block())
sys.path[:0] = [{str(ROOT)!r}]
import addon._core, addon.job, addon.worker_client, addon.deps
missing = [m for m in {core!r} if "meshrefine_core." + m not in sys.modules]
assert not missing, f"addon/_core.py does not import {{missing}}"
"""
    import subprocess

    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert cp.returncode == 0, cp.stderr[-3000:]


def test_addon_keeps_no_twins_of_core_definitions():
    """The add-on defines none of the core's numpy-only definitions itself (it imports them through addon/_core.py)."""
    import ast

    core_names = {
        "N_VIEWS",
        "VIEW_NAMES",
        "MAX_FACES",
        "encode_png",
        "write_png",
        "encode_ply",
        "read_ply",
        "write_ply",
    }
    defined = set()
    for path in sorted((ROOT / "addon").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                defined.add((path.name, node.name))
            elif isinstance(node, ast.Assign):
                defined |= {(path.name, t.id) for t in node.targets if isinstance(t, ast.Name)}
    assert not {d for d in defined if d[1] in core_names}


# --------------------------------------------------------------------------- job preparation
def test_job_from_arrays_matches_core_prepare(tmp_path):
    box = trimesh.creation.box((2.0, 1.0, 0.5))
    box.apply_translation((3.0, -1.0, 2.0))
    ball = trimesh.creation.icosphere(1, radius=0.4)
    ball.apply_translation((3.0, -1.0, 3.0))
    v = np.concatenate([box.vertices, ball.vertices])
    f = np.concatenate([box.faces, ball.faces + len(box.vertices)])
    v_in, f_in = v.copy(), f.copy()
    ours, _ = addon_job.prepare_job_from_arrays(tmp_path / "a", v, f, {"prompt": "x"}, start_azimuth_deg=30.0)
    ref, _ = prepare_job(tmp_path / "b", trimesh.Trimesh(v, f, process=False), {"prompt": "x"}, start_azimuth_deg=30.0)
    assert np.array_equal(v, v_in) and np.array_equal(f, f_in)  # inputs untouched
    n_ours, n_ref = (
        Normalisation.from_dict(ours.data["normalisation"]),
        Normalisation.from_dict(ref.data["normalisation"]),
    )
    assert np.allclose(n_ours.center, n_ref.center) and n_ours.scale == pytest.approx(n_ref.scale)
    r_ours, r_ref = CameraRig.load(ours.path("cameras.json")), CameraRig.load(ref.path("cameras.json"))
    assert r_ours.ortho_scale == pytest.approx(r_ref.ortho_scale) and r_ours.start_azimuth == pytest.approx(
        math.radians(30)
    )
    (va, fa), (vb, fb) = load_coarse(ours), load_coarse(ref)
    assert len(fa) == len(fb) == len(f)
    # same triangles as sets of corner positions (vertex order may differ)
    key = lambda vv, ff: np.sort(np.round(vv[ff].reshape(len(ff), -1), 5), axis=0)  # noqa: E731
    assert np.allclose(key(va, fa), key(vb, fb), atol=1e-5)
    assert JobDir.open(tmp_path / "a").params["start_azimuth_deg"] == 30.0
    # identical input → identical bytes → stage hashes stay valid
    before = ours.path("coarse.ply").read_bytes()
    addon_job.prepare_job_from_arrays(tmp_path / "a", v, f, {"prompt": "x"}, start_azimuth_deg=30.0)
    assert ours.path("coarse.ply").read_bytes() == before


def test_clean_arrays_repairs_and_refuses():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [5, 5, 5]], float)  # a duplicate and an unused vertex
    f = np.array([[0, 1, 2], [3, 1, 2], [0, 0, 1], [2, 1, 0]])  # duplicate, collapsed, duplicate (reversed)
    cv, cf, rep = addon_job.clean_arrays(v, f)
    assert len(cv) == 3 and len(cf) == 1 and rep.repairs
    with pytest.raises(Exception, match="no faces"):
        addon_job.clean_arrays(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(Exception, match="degenerate"):
        addon_job.clean_arrays(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2]], float), np.array([[0, 1, 2]]))
    with pytest.raises(Exception, match="NaN"):
        addon_job.clean_arrays(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(Exception, match="zero size"):
        addon_job.normalisation_of(np.ones((4, 3)))


# --------------------------------------------------------------------------- worker client
def _cfg(**kw):
    return WorkerConfig(
        python=sys.executable,
        core_parent=str(ROOT),
        plugins=["stage_plugins"],
        device="cpu",
        cancel_grace_s=kw.pop("grace", 3.0),
        **kw,
    )


@pytest.fixture
def toy_job(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(TESTS))
    j = JobDir.create(tmp_path / "job")
    (j.root / "input.txt").write_text("abc")
    return j


def _drain(w, timeout=60):
    msgs, t0 = [], time.monotonic()
    while not w.finished():
        msgs += w.messages()
        assert time.monotonic() - t0 < timeout, "worker did not finish"
        time.sleep(0.02)
    return msgs + w.messages()


def test_worker_client_runs_toy_stages(toy_job):
    w = WorkerProcess(_cfg(), toy_job.root, ["toy_a", "toy_b"])
    w.start()
    msgs = _drain(w)
    types = [m["type"] for m in msgs]
    assert types[0] == "started" and types[-1] == "done" and "preview" in types
    assert w.outcome() == ("done", "", "")
    assert (toy_job.root / "b/out.txt").read_text() == "CBA"
    assert (toy_job.root / "worker.log").exists()


def test_worker_client_crash_cancel_kill(toy_job):
    w = WorkerProcess(_cfg(), toy_job.root, ["crash"])
    w.start()
    _drain(w)
    status, message, _ = w.outcome()
    assert status == "error" and "division by zero" in message

    w = WorkerProcess(_cfg(), toy_job.root, ["sleepy"])
    w.start()
    t0 = time.monotonic()
    while not any(m["type"] == "progress" for m in w.messages()):
        assert time.monotonic() - t0 < 60
        time.sleep(0.02)
    w.cancel()
    _drain(w, timeout=30)
    assert w.outcome()[0] == "cancelled" and w.returncode() == 3
    assert time.monotonic() - t0 < 30
    assert JobDir.open(toy_job.root).data["stages"]["sleepy"]["status"] == "cancelled"

    w = WorkerProcess(_cfg(), toy_job.root, ["sleepy"])
    w.start()
    while not any(m["type"] == "progress" for m in w.messages()):
        time.sleep(0.02)
    w.kill()
    _drain(w, timeout=30)
    status, message, hint = w.outcome()
    assert status == "error" and "stopped unexpectedly" in message and "SIGKILL" in message
    assert "worker.log" in hint


def test_worker_client_escalates_when_cancel_is_ignored(tmp_path):
    """A worker that ignores ``cancel`` and SIGTERM is killed after twice the grace period."""
    stubborn = tmp_path / "stubborn.py"
    stubborn.write_text(
        "import signal, time, json, sys\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "print(json.dumps({'type': 'started'}), flush=True)\ntime.sleep(120)\n"
    )
    cfg = WorkerConfig(python=sys.executable, cancel_grace_s=0.5)
    w = WorkerProcess(cfg, tmp_path, ["x"])
    w.command = [sys.executable, str(stubborn)]
    w.start()
    while not w.messages():
        time.sleep(0.02)
    t0 = time.monotonic()
    w.cancel()
    assert w.wait(timeout=20) is not None and time.monotonic() - t0 < 5
    assert w.outcome()[0] == "cancelled"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux-only")
def test_worker_stops_when_blender_dies(toy_job):
    """Blender crashing must not leave the worker running (it gets SIGTERM = a clean cancel)."""
    import subprocess

    parent = subprocess.run(
        [
            sys.executable,
            "-c",
            f"""
import os, sys, time
sys.path[:0] = [{str(ROOT)!r}, {str(TESTS)!r}]
from addon.worker_client import WorkerConfig, WorkerProcess
w = WorkerProcess(WorkerConfig(python=sys.executable, core_parent={str(ROOT)!r}, plugins=["stage_plugins"], device="cpu"),
                  {str(toy_job.root)!r}, ["sleepy"])
w.start()
while not any(m["type"] == "progress" for m in w.messages()):
    time.sleep(0.02)
print(w.pid, flush=True)
os._exit(0)  # as if Blender crashed
""",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(TESTS)),
    )
    pid = int(parent.stdout.split()[-1])
    t0 = time.monotonic()
    while time.monotonic() - t0 < 20:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(pid, 9)
        pytest.fail("the worker outlived its parent")
    rec = JobDir.open(toy_job.root).data["stages"]["sleepy"]
    # cancelled, or failed on the broken stdout pipe; either way never mistaken for done
    assert rec["status"] in ("cancelled", "failed") and rec["hash"] is None


def test_worker_client_missing_dependencies(toy_job, tmp_path):
    """An interpreter without torch & co: the error names the missing module and says what to do."""
    bare = tmp_path / "bare-python"
    bare.write_text(f'#!/bin/sh\nexec {sys.executable} -S "$@"\n')  # -S: no site-packages
    bare.chmod(0o755)
    w = WorkerProcess(WorkerConfig(python=str(bare), core_parent=str(ROOT), device="cpu"), toy_job.root, ["render"])
    w.start()
    _drain(w)
    status, message, hint = w.outcome()
    assert status == "error" and "No module named" in message
    assert "Install dependencies" in hint and str(bare) in hint


def test_worker_client_bad_interpreter_and_env(tmp_path):
    cfg = WorkerConfig(
        python=str(tmp_path / "no-such-python"),
        core_parent="/core",
        deps_dir="/deps",
        env={"HF_HOME": "/cache", "EMPTY": ""},
    )
    with pytest.raises(OSError):
        WorkerProcess(cfg, tmp_path, ["refine"]).start()
    env = build_env(cfg, base={"PYTHONPATH": "/mine"})
    assert env["PYTHONPATH"].split(os.pathsep) == ["/core", "/deps", "/mine"]
    assert env["HF_HOME"] == "/cache" and "EMPTY" not in env and env["PYTHONNOUSERSITE"] == "1"
    assert "SIGSEGV" in describe_exit(-11, "") and "code 2" in describe_exit(2, "boom\n")


# --------------------------------------------------------------------------- dependencies
def test_requirements_have_one_source(tmp_path):
    """pyproject.toml's list is the installer's, in a checkout and in the built extension; no copy in addon/."""
    import build

    want = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert deps.requirements() == want  # the checkout: read from pyproject.toml
    staged = build.stage(tmp_path / "ext")
    assert deps.requirements(str(staged)) == want  # the extension: build.py's requirements.txt
    import re

    for path in (ROOT / "addon").glob("*.py"):  # no hand-kept copy: no quoted requirement with a version
        assert not re.search(r"[\"'](numpy|torch|scipy|trimesh)\s*[<>=~]=?\s*\d", path.read_text()), path
    with pytest.raises(FileNotFoundError, match="build.py"):
        deps.requirements(str(tmp_path / "nowhere" / "addon"))
    # numpy follows what Blender bundles: 1.26 with Python 3.11 (4.2-5.0), 2.x with 3.13 (5.1+)
    from packaging.markers import Marker
    from packaging.requirements import Requirement

    def numpy_for(py):
        reqs = [Requirement(r) for r in want if r.startswith("numpy")]
        return [str(r.specifier) for r in reqs if r.marker is None or r.marker.evaluate({"python_version": py})]

    assert numpy_for("3.11") == ["<2,>=1.26"] and numpy_for("3.13") == ["<3,>=2.1"]
    assert Marker("python_version < '3.13'")  # packaging is importable here (pip vendors its own)


@pytest.mark.parametrize(
    "flavour, platform, requirement, index",
    [
        ("CPU", "linux", "torch==2.13.0+cpu", deps.TORCH_INDEX + "cpu"),
        ("CUDA", "linux", "torch==2.13.0", ""),  # PyPI's Linux wheels are the CUDA build
        ("CPU", "win32", "torch==2.13.0+cpu", deps.TORCH_INDEX + "cpu"),
        ("CUDA", "win32", "torch==2.13.0+cu130", deps.TORCH_INDEX + "cu130"),
        ("CPU", "darwin", "torch==2.13.0", ""),
    ],
)
def test_torch_build_is_chosen_on_purpose(flavour, platform, requirement, index):
    choice = deps.torch_choice("torch==2.13.0", flavour, platform)
    assert (choice.requirement, choice.index) == (requirement, index)
    cmd = deps.pip_command("py", "/t", ["numpy>=1.26", "torch==2.13.0"], flavour=flavour, platform=platform)
    assert cmd[:4] == ["py", "-m", "pip", "install"] and cmd[cmd.index("--target") + 1] == "/t"
    assert "--only-binary=:all:" in cmd and cmd[-2:] == ["numpy>=1.26", requirement]
    if index:
        assert cmd[cmd.index("--index-url") + 1] == index and cmd[cmd.index("--extra-index-url") + 1] == deps.PYPI
    else:
        assert "--index-url" not in cmd


def test_torch_choice_refusals():
    with pytest.raises(ValueError, match="no CUDA PyTorch for macOS"):
        deps.torch_choice("torch==2.13.0", "CUDA", "darwin")
    with pytest.raises(ValueError, match="must pin one version"):
        deps.torch_choice("torch>=2.1", "CPU", "linux")
    with pytest.raises(ValueError, match="unknown PyTorch flavour"):
        deps.torch_choice("torch==2.13.0", "ROCm", "linux")
    assert "--index-url" not in deps.pip_command("py", "/t", ["tqdm"])  # no torch, no index
    assert deps.python_tag((3, 13, 1)) == "py313"


def test_install_stamp(tmp_path):
    reqs = ["numpy>=1.26", "torch==2.13.0"]
    assert deps.stamp_problem(str(tmp_path), reqs, "3.11.9") == ""  # nothing installed by MeshRefine: the probe decides
    deps.write_stamp(str(tmp_path), reqs, "CPU", "3.11.9")
    assert deps.stamp_problem(str(tmp_path), list(reversed(reqs)), "3.11.2") == ""
    assert "Python 3.11.9" in deps.stamp_problem(str(tmp_path), reqs, "3.13.0")
    assert "another version" in deps.stamp_problem(str(tmp_path), reqs + ["xatlas"], "3.11.9")
    (tmp_path / deps.STAMP_FILE).write_text("{broken")
    assert "unreadable" in deps.stamp_problem(str(tmp_path), reqs, "3.11.9")


def test_probe(tmp_path, monkeypatch):
    # the real probe, on a few modules (importing all of diffusers & co takes ~15 s on 2 busy cores)
    monkeypatch.setattr(deps, "PROBE_MODULES", ["numpy", "meshrefine_core", "mr_no_such_module"])
    found = deps.probe(sys.executable, build_env(WorkerConfig(core_parent=str(ROOT))))
    lines = deps.summarise_probe(found, str(tmp_path / "missing-models"))
    status = {t.split()[0]: ok for ok, t in lines}
    assert status["numpy"] and status["meshrefine_core"] and not status["mr_no_such_module"]
    assert not lines[-1][0] and "does not exist" in lines[-1][1]
    assert "does not exist" in deps.probe(str(tmp_path / "nope"), {})["error"]


def test_pip_install_from_a_local_wheel_then_warmup(tmp_path):
    import re

    """The installer's real path, offline: pip puts a tiny local package into a --target folder, the
    stamp is written, then the kernel warm-up (``meshrefine warmup --json``) runs and is reported;
    a failing pip stops the task before the warm-up."""
    src = tmp_path / "src"
    (src / "mr_tiny_pkg").mkdir(parents=True)
    (src / "mr_tiny_pkg" / "__init__.py").write_text("__version__ = '1.2.3'\n")
    (src / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools>=68"]\nbuild-backend = '
        '"setuptools.build_meta"\n[project]\nname = "mr-tiny-pkg"\nversion = "1.2.3"\n'
    )
    wheels = tmp_path / "wheels"
    import subprocess

    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels), str(src)],
        check=True,
        capture_output=True,
    )
    target = tmp_path / "deps"
    local = ["--no-index", "--find-links", str(wheels)]
    cmd = deps.pip_command(sys.executable, str(target), ["mr-tiny-pkg"], extra_args=local)
    env = build_env(WorkerConfig(core_parent=str(ROOT), deps_dir=str(target)))
    task = deps.Task(
        [
            deps.pip_step(cmd, then=lambda: deps.write_stamp(str(target), ["mr-tiny-pkg"], "CPU", "3.11")),
            deps.Step(deps.warmup_command(sys.executable), deps.parse_warmup_output, env=env),
        ]
    )
    res = task.run()
    assert res.ok, res.lines
    assert any("mr-tiny-pkg" in s or "mr_tiny_pkg" in s for s in res.installed), res.lines
    assert (target / "mr_tiny_pkg" / "__init__.py").exists()
    assert deps.stamp_problem(str(target), ["mr-tiny-pkg"], "3.11.4") == ""
    assert [s.label for s in res.steps] == ["installation", "compiling the CPU kernels"]
    assert re.search(r"CPU kernels ready \(\d+ compiled now, (\d+) of \1 cached", res.report()), res.report()
    assert any(deps.warmup_event(ln).get("type") == "progress" for ln in res.lines)

    bad = deps.Task(
        [
            deps.pip_step(deps.pip_command(sys.executable, str(target), ["mr-no-such-pkg"], extra_args=local)),
            deps.Step(deps.warmup_command(sys.executable), deps.parse_warmup_output, env=env),
        ]
    ).run()
    assert not bad.ok and "mr-no-such-pkg" in bad.report() and len(bad.steps) == 1


def test_warmup_output_parsing():
    ok = deps.parse_warmup_output(
        [
            '{"type": "progress", "step": 0, "total": 3, "message": "compiling x"}',
            "numba noise",
            '{"type": "done", "seconds": 61.5, "kernels": 22, "cached": 22, "compiled_now": 25}',
        ],
        0,
    )
    assert ok.ok and ok.summary == "CPU kernels ready (25 compiled now, 22 of 22 cached, 62 s)"
    err = deps.parse_warmup_output(['{"type": "error", "message": "numba cannot compile here"}'], 1)
    assert not err.ok and err.errors == ["numba cannot compile here"]
    crash = deps.parse_warmup_output(["Traceback ...", "ImportError: no numba"], 1)
    assert not crash.ok and crash.errors == ["ImportError: no numba"]


# --------------------------------------------------------------------------- the tests' stage plug-in
def test_addon_stage_plugin_keeps_the_core_refine(monkeypatch):
    """``tests/addon_stages.py`` (the add-on tests' worker plug-in) adds ``test_refine`` and leaves ``refine``
    the core's stage, which imports: a broken refine package fails here, not silently swapped for a stand-in."""
    from meshrefine_core.job import runner as stages
    from meshrefine_core.stages.refine import run as run_refine_stage

    monkeypatch.syspath_prepend(str(TESTS))
    monkeypatch.setattr(stages, "STAGES", dict(stages.STAGES))  # the plug-in registers into this copy
    sys.modules.pop("addon_stages", None)
    try:
        import addon_stages

        assert addon_stages.STAGES is stages.STAGES and "test_refine" in stages.STAGES
    finally:
        sys.modules.pop("addon_stages", None)
    assert stages.STAGES["refine"].func == "meshrefine_core.stages.refine:run"
    assert stages.STAGES["refine"].load() is run_refine_stage


def test_no_property_has_a_python_callback():
    """The bpy 4.2 module crashes at exit (exit code -11) once any registered property has a Python
    callback, even after it is unregistered (addon/compat.py; scripts/test_blender_versions.sh found it):
    no ``update=``, ``poll=``, ``get=`` or ``set=`` on any ``*Property(...)`` of the add-on."""
    import ast

    found = []
    for path in sorted((ROOT / "addon").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            name = getattr(node, "func", None)
            name = getattr(name, "id", getattr(name, "attr", "")) if name is not None else ""
            if isinstance(node, ast.Call) and name.endswith("Property"):
                found += [
                    f"{path.name}:{node.lineno} {name}({k.arg}=)"
                    for k in node.keywords
                    if k.arg in ("update", "poll", "get", "set")
                ]
    assert not found, found
