"""MeshRefine: text-guided detail for coarse meshes (Chen et al., SIGGRAPH Asia 2024), as a Blender extension.

This package is the Blender side (UI, Blender-engine renders, results, the worker client). It never
imports torch: every heavy stage runs in ``python -m meshrefine_core.worker`` in a separate process.
The bpy-free helpers (``job``, ``worker_client``, ``deps``) import without Blender, so the Blender
modules are imported on ``register()``; PLY and PNG I/O, cleaning and normalisation are the bundled
core's own torch-free modules (addon/_core.py).
"""


def _modules():
    from . import operators, panel, prefs, props

    return (props, prefs, operators, panel)


def _on_load_pre(*_args):
    from . import session

    session.shutdown(keep_resident=True)  # the loaded models do not depend on the file


def register() -> None:
    import bpy

    for m in _modules():
        m.register()
    bpy.app.handlers.persistent(_on_load_pre)  # marks the function; keeps it across file loads
    bpy.app.handlers.load_pre.append(_on_load_pre)


def unregister() -> None:
    import bpy

    from . import session

    session.shutdown()
    if _on_load_pre in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_on_load_pre)
    if bpy.app.timers.is_registered(session.tick):
        bpy.app.timers.unregister(session.tick)
    for m in reversed(_modules()):
        m.unregister()
