"""Running real Blender (the bpy wheel) in fresh subprocesses with isolated user folders.

``run_blender(code, tmp_path)`` starts ``python -c`` with BLENDER_USER_* pointing into ``tmp_path``
(set before ``import bpy``, so nothing of the developer's Blender set-up is read or written), runs
``code`` and returns what it passed to ``emit(...)`` (the last call wins). Each test gets a fresh
Blender, so state never leaks between tests and bpy is never re-imported in one process.

Inside the subprocess, ``import blender_helpers as bh`` gives the Blender-side helpers below
(bpy is imported lazily, so this module also imports in the plain pytest process).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
MARK = "@@MESHREFINE_RESULT "

PRELUDE = """
import json, os, sys
sys.path[:0] = [{root!r}, {tests!r}]
def emit(obj):
    print({mark!r} + json.dumps(obj, default=str), flush=True)
import bpy
import blender_helpers as bh
"""


#: What Blender's bundled Python lacks: the add-on and the core modules it imports never need these.
ADDON_BLOCKED = frozenset({"torch", "trimesh", "PIL", "scipy", "diffusers", "transformers", "numba"})


def _addon_trees():
    import ast

    for path in sorted((ROOT / "addon").glob("*.py")):
        yield path.name, ast.parse(path.read_text(), str(path))


def addon_imports() -> list[tuple[str, str]]:
    """(file, top-level module) for every absolute import in addon/*.py, lazy ones inside functions too."""
    import ast

    out = []
    for name, tree in _addon_trees():
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                out += [(name, a.name.split(".")[0]) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                out.append((name, node.module.split(".")[0]))
    return out


def addon_core_modules() -> list[str]:
    """The core modules the add-on imports: the ``module("job.folder")`` calls of addon/_core.py.

    Raises AssertionError if another add-on file calls ``module(...)`` itself (addon/_core.py names them all).
    """
    import ast

    found = []
    for name, tree in _addon_trees():
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Call)
                and getattr(node.func, "id", getattr(node.func, "attr", "")) == "module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
            ):
                assert name == "_core.py", f"addon/{name} imports core module {node.args[0].value!r} itself"
                if node.args[0].value:
                    found.append(node.args[0].value)
    return found


def blender_env(tmp_path: Path, extra: dict | None = None) -> dict:
    user = Path(tmp_path) / "blender_user"
    env = dict(os.environ)
    for key, sub in [
        ("BLENDER_USER_RESOURCES", "resources"),
        ("BLENDER_USER_CONFIG", "config"),
        ("BLENDER_USER_SCRIPTS", "scripts"),
        ("BLENDER_USER_DATAFILES", "datafiles"),
        ("BLENDER_USER_EXTENSIONS", "extensions"),
    ]:
        (user / sub).mkdir(parents=True, exist_ok=True)
        env[key] = str(user / sub)
    # the worker (started by the add-on from this process) finds the tests' stage plug-ins
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("TRANSFORMERS_OFFLINE", "1")
    env["OMP_NUM_THREADS"] = env.get("OMP_NUM_THREADS", "2")
    env.update(extra or {})
    return env


def run_blender(code: str, tmp_path: Path, timeout: float = 600, extra_env: dict | None = None, output: bool = False):
    """Run ``code`` in a fresh Blender; returns the value of its last ``emit(...)`` (with ``output``:
    that and the subprocess's stdout + stderr, e.g. Blender's printed operator reports)."""
    script = PRELUDE.format(root=str(ROOT), tests=str(TESTS), mark=MARK) + textwrap.dedent(code)
    cp = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=blender_env(tmp_path, extra_env),
        cwd=str(tmp_path),
    )
    results = [ln[len(MARK) :] for ln in cp.stdout.splitlines() if ln.startswith(MARK)]
    if cp.returncode != 0 or not results:
        tail = "\n".join((cp.stdout + "\n" + cp.stderr).splitlines()[-60:])
        raise AssertionError(f"Blender subprocess failed (exit {cp.returncode}):\n{tail}")
    value = json.loads(results[-1])
    return (value, cp.stdout + "\n" + cp.stderr) if output else value


def tiny_models_fixture(*names: str):
    """A module-scoped pytest fixture: a models folder holding the tiny ``names`` (testing/tiny_sd.py),
    e.g. ``tiny_models = tiny_models_fixture("wonder3d")`` in a test module."""
    import pytest

    @pytest.fixture(scope="module")
    def tiny_models(tmp_path_factory):
        from meshrefine_core.testing import tiny_sd

        root = tmp_path_factory.mktemp("models")
        tiny_sd.build_tiny_models(root, list(names))
        return root

    return tiny_models


# --------------------------------------------------------------------------- inside Blender
def enable_repo_addon():
    """Enable ``addon/`` of this checkout through Blender's add-on system (preferences work)."""
    import addon_utils
    import bpy

    def fail(e):
        raise e

    addon_utils.enable("addon", default_set=True, handle_error=fail)
    assert "addon" in bpy.context.preferences.addons
    return bpy.context.preferences.addons["addon"].preferences


def start_addon(models_dir, job_dir, prompt: str = "", job_params: dict | None = None):
    """The tiny-model tests' set-up: enable the add-on with ``models_dir`` on the CPU, jobs in ``job_dir``,
    the prompt, and the primitive assembly selected; with ``job_params`` (e.g. few denoising steps,
    parameters the panel does not show) the selection's job is prepared with them first.
    Returns (preferences, scene settings, object names)."""
    import bpy

    prefs = enable_repo_addon()
    prefs.models_dir = str(models_dir)
    prefs.device = "cpu"
    settings = bpy.context.scene.meshrefine
    settings.job_dir = str(job_dir)
    settings.prompt = prompt
    names = add_primitive_assembly()
    if job_params:
        from addon import job, selection, session

        c = selection.collect(bpy.context)
        root = session.job_root_for(settings, c.base_name)
        job.prepare_job_from_arrays(root, c.vertices, c.faces, job_params, 0.0)
    return prefs, settings, names


def press(step: str = "ALL", **kw) -> dict:
    """Press a panel button (``meshrefine.run``, blocking unless ``mode`` is given): the operator's
    result (or the error it raised) and the panel state after it."""
    import bpy

    state = bpy.context.window_manager.meshrefine_state
    try:
        result = sorted(bpy.ops.meshrefine.run(step=step, **{"mode": "SYNC", **kw}))
    except RuntimeError as e:
        result = str(e)
    return {
        "result": result,
        "status": state.status,
        "error": state.error,
        "message": state.message,
        "job": state.job_path,
    }


def draw_panel(panel_cls) -> "RecordingLayout":
    """Draw ``panel_cls`` (e.g. addon.panel.VIEW3D_PT_meshrefine) into a :class:`RecordingLayout`."""
    import bpy

    me = type("Panel", (), {})()
    me.layout = RecordingLayout()
    panel_cls.draw(me, bpy.context)
    return me.layout


def install_extension(zip_path: str, repo_dir: str, module: str = "mrtest"):
    """Install a built extension zip into a new local repository and enable it; returns its package name."""
    import bpy

    prefs = bpy.context.preferences
    repo = prefs.extensions.repos.new(name=module, module=module, custom_directory=repo_dir, source="USER")
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo=repo.module, enable_on_install=True)
    return f"bl_ext.{module}.meshrefine"


def clear_scene():
    import bpy

    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    bpy.context.view_layer.update()  # the bpy module syncs view layers lazily


def add_primitive_assembly():
    """A snowman-ish assembly: a cube body, a UV-sphere head with a Subdivision modifier, a cylinder nose."""
    import bpy

    clear_scene()
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.0, 0.0, 0.5))
    body = bpy.context.active_object
    body.name = "Body"
    body.scale = (1.0, 0.8, 1.0)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.35, segments=16, ring_count=8, location=(0.0, 0.0, 1.3))
    head = bpy.context.active_object
    head.name = "Head"
    head.modifiers.new("Subdiv", "SUBSURF").levels = 1
    bpy.ops.mesh.primitive_cylinder_add(
        radius=0.08, depth=0.4, vertices=12, location=(0.0, -0.4, 1.3), rotation=(1.5708, 0.0, 0.0)
    )
    nose = bpy.context.active_object
    nose.name = "Nose"
    for o in (body, head, nose):
        o.select_set(True)
    bpy.context.view_layer.objects.active = body
    return [body.name, head.name, nose.name]


def select_only(names):
    import bpy

    bpy.context.view_layer.update()  # objects linked from Python appear in the view layer after a sync
    for o in bpy.context.view_layer.objects:
        o.select_set(o.name in names)
    if names:
        bpy.context.view_layer.objects.active = bpy.data.objects[names[0]]


def snapshot(names=None) -> dict:
    """Everything that must stay byte-for-byte unchanged about the user's objects."""
    import hashlib

    import bpy
    import numpy as np

    out = {}
    for o in bpy.data.objects:
        if names is not None and o.name not in names:
            continue
        rec = {
            "type": o.type,
            "matrix": np.array(o.matrix_world, np.float64).tobytes().hex(),
            "matrix_basis": np.array(o.matrix_basis, np.float64).tobytes().hex(),
            "parent": o.parent.name if o.parent else None,
            "data": o.data.name if o.data else None,
            "modifiers": [
                (
                    m.name,
                    m.type,
                    m.show_viewport,
                    m.show_render,
                    {
                        p.identifier: str(getattr(m, p.identifier))
                        for p in m.bl_rna.properties
                        if not p.is_readonly and p.type in {"INT", "FLOAT", "BOOLEAN", "ENUM", "STRING"}
                    },
                )
                for m in o.modifiers
            ],
            "hide_viewport": o.hide_viewport,
            "hide_render": o.hide_render,
        }
        if o.type == "MESH":
            me = o.data
            co = np.empty(len(me.vertices) * 3, np.float32)
            me.vertices.foreach_get("co", co)
            loops = np.empty(len(me.loops), np.int32)
            me.loops.foreach_get("vertex_index", loops)
            rec["mesh"] = hashlib.sha256(co.tobytes() + loops.tobytes()).hexdigest()
            rec["counts"] = [len(me.vertices), len(me.edges), len(me.polygons)]
        out[o.name] = rec
    return out


def mesh_world(name: str):
    """World-space vertices and triangles of an object's own mesh (no modifiers)."""
    import bpy
    import numpy as np

    o = bpy.data.objects[name]
    me = o.data
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    v = co.reshape(-1, 3).astype(np.float64)
    m = np.array(o.matrix_world)
    me.calc_loop_triangles()
    tri = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", tri)
    return v @ m[:3, :3].T + m[:3, 3], tri.reshape(-1, 3)


class RecordingLayout:
    """A stand-in for ``bpy.types.UILayout`` to pass a panel's ``draw`` (a real layout needs a window).

    Every call and attribute set is recorded in one log shared with the sub-layouts that ``row()``,
    ``column()``, ``box()`` ... return; each entry knows the attributes (``enabled``, ``alert`` ...) of
    the layouts it sits in. Calls are checked against Blender's own RNA description of UILayout —
    function and parameter names, icon names, ``prop`` property names, operator ids and their
    properties — so a draw call Blender would reject fails here too (TypeError).
    """

    def __init__(self, log: list | None = None, within: tuple = ()):
        object.__setattr__(self, "log", [] if log is None else log)
        object.__setattr__(self, "attrs", {})
        object.__setattr__(self, "within", within + (self.attrs,))

    def __setattr__(self, name, value):
        import bpy

        if name not in bpy.types.UILayout.bl_rna.properties:
            raise TypeError(f"UILayout has no attribute {name!r}")
        self.attrs[name] = value

    def __getattr__(self, name):
        import bpy

        fn = bpy.types.UILayout.bl_rna.functions.get(name)
        if fn is None:
            raise AttributeError(name)  # hasattr() answers as for the real layout
        inputs = {p.identifier: p for p in fn.parameters if not p.is_output}
        output = next((p for p in fn.parameters if p.is_output), None)

        def call(*args, **kw):
            if len(args) > len(inputs) or set(kw) - set(inputs) or set(kw) & set(list(inputs)[: len(args)]):
                raise TypeError(f"UILayout.{name}{args}{kw} does not match its parameters {list(inputs)}")
            bound = {**dict(zip(inputs, args)), **kw}
            if "icon" in bound and bound["icon"] not in inputs["icon"].enum_items:
                raise TypeError(f"UILayout.{name}: unknown icon {bound['icon']!r}")
            if name == "prop" and bound["property"] not in bound["data"].bl_rna.properties:
                raise TypeError(f"UILayout.prop: {bound['data']!r} has no property {bound['property']!r}")
            entry = {
                "call": name,
                "args": {k: v if isinstance(v, (str, int, float, bool)) else repr(v) for k, v in bound.items()},
                "within": [dict(a) for a in self.within],
            }
            self.log.append(entry)
            if name == "operator":
                return _RecordingOperator(bound["operator"], entry)
            if output is not None and output.fixed_type.identifier == "UILayout":
                return RecordingLayout(self.log, self.within)
            return None

        return call

    def calls(self, name: str) -> list[dict]:
        return [e for e in self.log if e["call"] == name]


class _RecordingOperator:
    """What ``layout.operator(...)`` returns: records the properties set on the button's operator."""

    def __init__(self, idname: str, entry: dict):
        import bpy

        mod, _, op = idname.partition(".")
        try:
            rna = getattr(getattr(bpy.ops, mod), op).get_rna_type()
        except (AttributeError, KeyError) as e:
            raise TypeError(f"UILayout.operator: no operator {idname!r}") from e
        object.__setattr__(self, "rna", rna)
        object.__setattr__(self, "entry", entry)
        entry["props"] = {}

    def __setattr__(self, name, value):
        if name not in self.rna.properties:
            raise TypeError(f"operator {self.entry['args']['operator']!r} has no property {name!r}")
        self.entry["props"][name] = value
