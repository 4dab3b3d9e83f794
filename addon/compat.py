"""Blender 4.2 – 5.2 API differences, in one place.

Everything version-dependent the add-on touches goes through these helpers, so the rest of the
add-on is written once. Facts, checked against the bpy wheels 4.2.23, 4.5.18, 5.0.1 and 5.2.3
(``scripts/test_blender_versions.sh`` runs the add-on tests on each):

- EEVEE's engine id is ``BLENDER_EEVEE_NEXT`` in 4.2–4.5 and ``BLENDER_EEVEE`` again from 5.0.
- Image output: 5.0 adds ``ImageFormatSettings.media_type`` ('IMAGE' / 'MULTI_LAYER_IMAGE');
  before, a multilayer EXR was a ``file_format``.
- ``Material.use_nodes`` is deprecated in 5.0 (a DeprecationWarning: removal expected in 6.0):
  from 5.0 ``materials.new`` gives a node tree; in 4.2–4.5 ``node_tree`` is None until
  ``use_nodes = True``.
- ``Mesh.shade_smooth()`` exists from 4.1; before, ``polygons.use_smooth``.
- ``wm.obj_import``, ``wm.ply_import``, ``wm.stl_import``, ``import_scene.gltf``,
  ``bpy.utils.extension_path_user`` and ``bpy.app.online_access`` (False in a fresh, headless
  Blender) exist in all four.
- Python: 3.11 in 4.2–5.0, 3.13 from 5.1 (with numpy 2.x instead of 1.26).
- No Python callbacks on properties (``update=``, ``poll=``): with the bpy 4.2 module, a Python
  callback on any registered RNA property (even one unregistered again) makes the process crash
  at exit (SIGSEGV in C static destructors: ``SpaceType::~SpaceType`` → ``bpy_class_free`` →
  ``PyGILState_Ensure`` after the interpreter is gone), so every test that exits with the add-on
  enabled fails there; bpy 4.5 hung at exit in one case (a lambda ``poll`` on a bare PropertyGroup).
  So the add-on's properties carry none: the UI redraws on a change anyway, and what a ``poll``
  would filter is checked when the operator runs.
- Timers and the GPU module do not work in background mode / the bpy module.
"""

from __future__ import annotations

import bpy

VERSION = bpy.app.version


def eevee_engine_id() -> str:
    return "BLENDER_EEVEE" if VERSION >= (5, 0, 0) else "BLENDER_EEVEE_NEXT"


def is_background() -> bool:
    """True in ``blender -b`` and in the bpy module: no timers, no GPU, no event loop."""
    return bool(bpy.app.background)


def gpu_context_available() -> bool:
    """Whether an OpenGL/Vulkan/Metal context exists (EEVEE needs one)."""
    if is_background():
        return False
    try:
        import gpu  # noqa: F401  (fails in the bpy module)

        return gpu.platform.backend_type_get() not in ("NONE", "")
    except Exception:
        return False


def timers_work() -> bool:
    return not is_background()


def online_access_allowed() -> bool:
    """Blender's "Allow Online Access" (4.2+); extensions must not use the network without it."""
    return bool(getattr(bpy.app, "online_access", True))


def set_exr_output(settings, depth: str = "32") -> None:
    """Single-layer RGBA float EXR (pixels stay linear, no view transform is baked in)."""
    if hasattr(settings, "media_type"):
        settings.media_type = "IMAGE"
    settings.file_format = "OPEN_EXR"
    settings.color_mode = "RGBA"
    settings.color_depth = depth
    if hasattr(settings, "exr_codec"):
        settings.exr_codec = "ZIP"


def new_node_material(name: str):
    """A material with an empty node tree."""
    mat = bpy.data.materials.new(name)
    if VERSION < (5, 0, 0):
        mat.use_nodes = True
    nt = mat.node_tree
    for node in list(nt.nodes):
        nt.nodes.remove(node)
    return mat


def shade_smooth(mesh) -> None:
    if hasattr(mesh, "shade_smooth"):
        mesh.shade_smooth()
    else:  # pragma: no cover - Blender < 4.1 is not supported by the manifest
        mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))


def window_context():
    """A context with a window (for operators called from a timer, whose context has none)."""
    import contextlib

    ctx = bpy.context
    wm = getattr(ctx, "window_manager", None)
    if getattr(ctx, "window", None) is None and wm is not None and wm.windows:
        window = wm.windows[0]
        return ctx.temp_override(window=window, screen=window.screen)
    return contextlib.nullcontext()


def set_status_text(text: str | None) -> None:
    """Text in every window's status bar (None clears it)."""
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return
    for window in wm.windows:
        ws = getattr(window, "workspace", None)
        if ws is not None:
            try:
                ws.status_text_set(text)
            except (TypeError, RuntimeError):
                pass


def tag_redraw_all() -> None:
    """Redraw the 3D viewports and image editors (panel progress, previews)."""
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return
    for window in wm.windows:
        screen = window.screen
        if screen is None:
            continue
        for area in screen.areas:
            if area.type in {"VIEW_3D", "IMAGE_EDITOR", "PROPERTIES"}:
                area.tag_redraw()


def configure_cycles(scene, samples: int = 1) -> None:
    """Cycles on CPU with one sample at each pixel centre: a point-sampled, noise-free raster.

    A 0.01 px box filter puts every sample at the pixel centre, so coverage is 0 or 1 as in the
    core's rasteriser; emission-only materials with no bounces make the colour exact.
    """
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = samples
    cy.use_denoising = False
    cy.use_adaptive_sampling = False
    cy.max_bounces = 0
    cy.pixel_filter_type = "BOX"
    cy.filter_width = 0.01
    cy.seed = 0
    cy.use_animated_seed = False


def configure_eevee(scene) -> None:
    scene.render.engine = eevee_engine_id()
    ee = scene.eevee
    if hasattr(ee, "taa_render_samples"):
        ee.taa_render_samples = 1
    scene.render.filter_size = 0.01
