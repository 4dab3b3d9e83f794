"""Add-on preferences: the worker's interpreter and dependencies, models, cache, device, setup check."""

import os
import shutil
import sys
from types import SimpleNamespace

import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty, StringProperty

from . import compat, deps
from ._core import CORE_PARENT
from .props import DEVICE_ITEMS
from .selection import DEFAULT_MAX_FACES
from .worker_client import WorkerConfig

ADDON_ID = __package__

DEFAULTS = dict(
    python_mode="BLENDER",
    python_path="",
    deps_path="",
    flavour="CPU",
    models_dir="",
    cache_dir="",
    device="auto",
    render_engine="CYCLES",
    max_faces=DEFAULT_MAX_FACES,
    worker_plugins="",
    cancel_grace=5.0,
    worker_mode="RESIDENT",
    keep_gb=8.0,
    idle_minutes=10.0,
)

#: What "Check setup" and "Install" found, shown in the preferences (runtime only).
SETUP_REPORT: list[tuple[bool, str]] = []
#: The install or kernel warm-up running in the background (one at a time) and its last report.
INSTALL = {"job": None, "report": ""}


class MeshRefinePreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    python_mode: EnumProperty(
        name="Python",
        default=DEFAULTS["python_mode"],
        items=[
            (
                "BLENDER",
                "Blender's Python + add-on folder",
                "Run the worker with Blender's own Python and the dependencies installed below",
            ),
            (
                "EXTERNAL",
                "Another interpreter",
                "A Python 3.11-3.13 that already has torch and the other dependencies",
            ),
        ],
    )
    deps_path: StringProperty(
        name="Dependency folder",
        subtype="DIR_PATH",
        default="",
        description="Where Install dependencies puts torch & co (a 'pyXY' folder per Python version is made "
        "inside); empty: Blender's user data folder of this Blender version, which updating or removing "
        "the extension leaves alone",
    )
    python_path: StringProperty(
        name="Interpreter",
        subtype="FILE_PATH",
        default="",
        description="Path of the python executable that runs the worker",
    )
    flavour: EnumProperty(
        name="PyTorch",
        default=DEFAULTS["flavour"],
        items=[
            ("CPU", "CPU", "CPU-only PyTorch (small download, slow generation)"),
            ("CUDA", "CUDA", "PyTorch for NVIDIA GPUs (large download)"),
        ],
    )
    models_dir: StringProperty(
        name="Model folder",
        subtype="DIR_PATH",
        default="",
        description="Folder with local model folders (overrides the Hugging Face hub)",
    )
    cache_dir: StringProperty(
        name="Cache",
        subtype="DIR_PATH",
        default="",
        description="Hugging Face cache folder (HF_HOME); empty: the usual one",
    )
    device: EnumProperty(
        name="Device", default=DEFAULTS["device"], items=[item for item in DEVICE_ITEMS if item[0] != "PREFS"]
    )
    render_engine: EnumProperty(
        name="Renders",
        default=DEFAULTS["render_engine"],
        items=[
            ("CYCLES", "Cycles (CPU)", "Works everywhere, also headless (the tested default)"),
            ("AUTO", "Auto", "EEVEE when a GPU context exists, else Cycles on CPU"),
            ("EEVEE", "EEVEE", "Needs a GPU context"),
        ],
    )
    max_faces: IntProperty(
        name="Triangle limit",
        default=DEFAULTS["max_faces"],
        min=1000,
        description="Selections above this size are refused with an offer to decimate a copy",
    )
    worker_plugins: StringProperty(
        name="Stage plug-ins",
        default="",
        description="Comma-separated modules the worker imports to register extra stages",
    )
    cancel_grace: FloatProperty(
        name="Cancel grace (s)",
        default=DEFAULTS["cancel_grace"],
        min=0.5,
        max=120.0,
        description="Seconds to wait after Cancel before the worker is terminated",
    )

    worker_mode: EnumProperty(
        name="Worker",
        default=DEFAULTS["worker_mode"],
        items=[
            ("RESIDENT", "Keep models loaded", "One worker process for every run: later runs start without reloading"),
            ("ONE_SHOT", "New process per run", "Start the worker for each run and end it after (frees all memory)"),
        ],
    )
    keep_gb: FloatProperty(
        name="Keep models (GB)",
        default=DEFAULTS["keep_gb"],
        min=0.0,
        max=1024.0,
        description="Memory the resident worker may keep for loaded models; beyond it the least recently used go",
    )
    idle_minutes: FloatProperty(
        name="Unload after (min)",
        default=DEFAULTS["idle_minutes"],
        min=0.0,
        max=1440.0,
        description="Idle minutes after which the resident worker releases its models (it exits after 3x as long; 0 = never)",
    )

    def draw(self, context):
        layout = self.layout
        col = layout.column()
        col.prop(self, "python_mode")
        if self.python_mode == "EXTERNAL":
            col.prop(self, "python_path")
        else:
            row = col.row(align=True)
            row.prop(self, "flavour", expand=True)
            row.operator("meshrefine.install_deps", icon="IMPORT")
            col.prop(self, "deps_path")
            row = col.row()
            row.label(text=f"Folder: {deps_dir(self)}")
            row.operator("meshrefine.remove_deps", text="", icon="TRASH")
            if not compat.online_access_allowed():
                col.label(text="Online access is off (Preferences > System): installing is disabled", icon="ERROR")
        job = INSTALL["job"]
        if job is not None and not job.done():
            col.label(text=f"Working… {job.last_line()[:100]}", icon="SORTTIME")
        elif INSTALL["report"]:
            col.label(text=INSTALL["report"][:160], icon="INFO")
        col.separator()
        col.prop(self, "models_dir")
        col.prop(self, "cache_dir")
        col.prop(self, "device")
        col.prop(self, "render_engine")
        col.prop(self, "max_faces")
        col.prop(self, "cancel_grace")
        col.prop(self, "worker_mode")
        if self.worker_mode == "RESIDENT":
            row = col.row(align=True)
            row.prop(self, "keep_gb")
            row.prop(self, "idle_minutes")
        col.prop(self, "worker_plugins")
        col.operator("meshrefine.check_setup", icon="CHECKMARK")
        for ok, text in SETUP_REPORT:
            col.label(text=text, icon="CHECKMARK" if ok else "ERROR")


def get_prefs(context=None):
    """The add-on's preferences, or the defaults when it is not enabled through Blender's add-on system."""
    ctx = context or bpy.context
    addon = ctx.preferences.addons.get(ADDON_ID)
    if addon is not None and addon.preferences is not None:
        return addon.preferences
    return SimpleNamespace(**DEFAULTS)


def deps_dir(prefs=None) -> str:
    """The folder Install dependencies fills: ``<base>/py<major><minor>`` for Blender's Python, with
    <base> the preference or ``<Blender user data of this version>/meshrefine/deps``. It is outside
    the extension's own folders, so updating or uninstalling the extension keeps it (Blender removes
    ``extensions/.user/<repo>/<id>`` with the extension); a Python version of its own, because
    compiled wheels are per Python."""
    prefs = prefs or get_prefs()
    base = getattr(prefs, "deps_path", "")
    if base:
        base = bpy.path.abspath(base)
    else:
        base = bpy.utils.user_resource("DATAFILES", path=os.path.join("meshrefine", "deps"))
    return os.path.join(base, deps.python_tag(sys.version_info))


def interpreter(prefs) -> str:
    if prefs.python_mode == "EXTERNAL" and prefs.python_path:
        return bpy.path.abspath(prefs.python_path)
    return deps.blender_python()


def worker_config(prefs, device: str | None = None) -> WorkerConfig:
    env = {}
    if prefs.cache_dir:
        env["HF_HOME"] = bpy.path.abspath(prefs.cache_dir)
    if prefs.models_dir:
        env["MESHREFINE_MODELS_DIR"] = bpy.path.abspath(prefs.models_dir)
    return WorkerConfig(
        python=interpreter(prefs),
        core_parent=CORE_PARENT,
        deps_dir=deps_dir(prefs) if prefs.python_mode == "BLENDER" else "",
        device=device or prefs.device,
        env=env,
        plugins=[p.strip() for p in prefs.worker_plugins.split(",") if p.strip()],
        cancel_grace_s=float(prefs.cancel_grace),
        resident=prefs.worker_mode == "RESIDENT",
        keep_gb=float(prefs.keep_gb),
        idle_unload_s=60.0 * float(prefs.idle_minutes),
        idle_exit_s=3 * 60.0 * float(prefs.idle_minutes),
    )


# --------------------------------------------------------------------------- operators
class MESHREFINE_OT_install_deps(bpy.types.Operator):
    """Install PyTorch and the other dependencies into the add-on's folder with pip (needs online access)"""

    bl_idname = "meshrefine.install_deps"
    bl_label = "Install dependencies"

    def execute(self, context):
        if not compat.online_access_allowed():
            msg = (
                "online access is not allowed: enable Preferences > System > Allow Online Access, "
                "or choose an interpreter that has the dependencies"
            )
            INSTALL["report"] = msg
            self.report({"ERROR"}, msg)
            return {"CANCELLED"}
        if busy(self.report):
            return {"CANCELLED"}
        prefs = get_prefs(context)
        target, python = deps_dir(prefs), deps.blender_python()
        try:
            reqs = deps.requirements()
            cmd = deps.pip_command(python, target, reqs, flavour=prefs.flavour)
        except (ValueError, OSError) as e:
            INSTALL["report"] = str(e)
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        version, flavour = ".".join(map(str, sys.version_info[:3])), prefs.flavour  # the thread never reads bpy
        steps = [
            deps.pip_step(cmd, then=lambda: deps.write_stamp(target, reqs, flavour, version)),
            warmup_step(worker_config(prefs)),
        ]
        return start_task(deps.Task(steps), "installing dependencies", self.report)


def warmup_step(cfg):
    """``meshrefine warmup`` with the worker's interpreter and environment ``cfg`` (compiles the CPU kernels)."""
    from .worker_client import build_env

    return deps.Step(deps.warmup_command(cfg.python), deps.parse_warmup_output, env=build_env(cfg))


def start_task(job, what: str, report, on_done=None) -> set:
    """Run ``job`` (a deps.Task); synchronously in background mode, else on a thread polled by a
    timer that shows its progress in the preferences and the status bar."""
    INSTALL["job"], INSTALL["report"] = job, ""

    def finish(res):
        INSTALL["report"] = res.report()
        if on_done is not None:
            on_done(res)

    if not compat.timers_work():
        res = job.run()
        finish(res)
        report({"INFO"} if res.ok else {"ERROR"}, INSTALL["report"])
        return {"FINISHED"} if res.ok else {"CANCELLED"}
    job.start()

    def poll():
        compat.tag_redraw_all()
        if not job.done():
            compat.set_status_text(f"MeshRefine: {what}… {job.last_line()[:90]}")
            return 0.5
        finish(job.result)
        compat.set_status_text(None)
        return None

    bpy.app.timers.register(poll, first_interval=0.5)
    report({"INFO"}, f"MeshRefine: {what} (progress in the add-on preferences and the status bar)")
    return {"FINISHED"}


def task_running() -> bool:
    job = INSTALL["job"]
    return job is not None and not job.done()


def busy(report) -> bool:
    """True (and a warning reported) while an installation or kernel compilation runs: one at a time."""
    if task_running():
        report({"WARNING"}, "an installation or kernel compilation is already running")
        return True
    return False


class MESHREFINE_OT_check_setup(bpy.types.Operator):
    """Check that the worker's interpreter finds every dependency, and report what is missing"""

    bl_idname = "meshrefine.check_setup"
    bl_label = "Check setup"

    def execute(self, context):
        from .worker_client import build_env

        if busy(self.report):
            return {"CANCELLED"}
        prefs = get_prefs(context)
        cfg = worker_config(prefs)
        found = deps.probe(cfg.python, build_env(cfg))
        SETUP_REPORT[:] = deps.summarise_probe(found, bpy.path.abspath(prefs.models_dir) if prefs.models_dir else "")
        if prefs.python_mode == "BLENDER":
            try:
                problem = deps.stamp_problem(cfg.deps_dir, deps.requirements(), found.get("python", ""))
            except (OSError, ValueError) as e:
                problem = str(e)
            if problem:
                SETUP_REPORT.append((False, problem + ": press Install dependencies again"))
        missing = [t for ok, t in SETUP_REPORT if not ok]
        if missing:
            self.report({"WARNING"}, f"setup incomplete: {'; '.join(missing[:4])}")
            return {"FINISHED"}

        def kernels_done(res):
            SETUP_REPORT.append((res.ok, res.report()))

        # every module is there: compile the CPU kernels now (seconds when they are already cached)
        return start_task(deps.Task([warmup_step(cfg)]), "compiling the CPU kernels", self.report, kernels_done)


class MESHREFINE_OT_remove_deps(bpy.types.Operator):
    """Delete the dependency folder of this Blender's Python (Install dependencies fills it again)"""

    bl_idname = "meshrefine.remove_deps"
    bl_label = "Remove dependencies"

    def invoke(self, context, event):
        return context.window_manager.invoke_confirm(self, event)

    def execute(self, context):
        if task_running():
            self.report({"WARNING"}, "an installation or kernel compilation is running")
            return {"CANCELLED"}
        target = deps_dir(get_prefs(context))
        if not os.path.isdir(target):
            self.report({"INFO"}, f"MeshRefine: {target} does not exist")
            return {"CANCELLED"}
        if not os.path.isfile(os.path.join(target, deps.STAMP_FILE)) and os.listdir(target):
            msg = f"{target} was not made by Install dependencies (no {deps.STAMP_FILE}): delete it yourself"
            self.report({"ERROR"}, f"MeshRefine: {msg}")
            return {"CANCELLED"}
        shutil.rmtree(target)
        INSTALL["report"] = f"removed {target}"
        self.report({"INFO"}, f"MeshRefine: removed {target}")
        return {"FINISHED"}


CLASSES = (MeshRefinePreferences, MESHREFINE_OT_install_deps, MESHREFINE_OT_check_setup, MESHREFINE_OT_remove_deps)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
