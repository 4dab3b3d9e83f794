"""build.py → a zip that Blender's extension system installs, enables, registers and disables cleanly."""

from __future__ import annotations

import re
import zipfile

import pytest
from blender_helpers import addon_core_modules, run_blender

import build

pytestmark = pytest.mark.blender


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    zips = build.build(out)
    assert len(zips) == 1
    return zips[0]


def test_zip_layout(extension_zip):
    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and "render.py" in names
    assert "meshrefine_core/__init__.py" in names and "meshrefine_core/worker.py" in names
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)
    # every core module the add-on imports inside Blender (addon/_core.py) is bundled
    wanted = {"meshrefine_core/" + m.replace(".", "/") + ".py" for m in addon_core_modules()}
    assert wanted and not wanted - set(names), sorted(wanted - set(names))
    manifest = zipfile.ZipFile(extension_zip).read("blender_manifest.toml").decode()
    assert 'id = "meshrefine"' in manifest and 'blender_version_min = "4.2.0"' in manifest


def test_wheels_are_listed_in_the_manifest(tmp_path):
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    # a real (tiny, pure-Python) wheel file name; blender_ext checks names, the zip only has to exist
    import zipfile as zf

    with zf.ZipFile(wheels / "mr_tiny-1.0-py3-none-any.whl", "w") as z:
        z.writestr("mr_tiny/__init__.py", "")
    (z_path,) = build.build(tmp_path / "out", wheels_dir=str(wheels))
    with zipfile.ZipFile(z_path) as z:
        assert "wheels/mr_tiny-1.0-py3-none-any.whl" in z.namelist()
        assert '"./wheels/mr_tiny-1.0-py3-none-any.whl"' in z.read("blender_manifest.toml").decode()
    with pytest.raises(build.BuildError, match="no .whl"):
        build.build(tmp_path / "out2", wheels_dir=str(tmp_path))


def test_install_enable_register_disable(extension_zip, tmp_path):
    res = run_blender(
        f"""
        import addon_utils, sys
        def op_exists(name):
            try:
                getattr(bpy.ops.meshrefine, name).poll()
                return True
            except AttributeError:
                return False
        pkg = bh.install_extension({str(extension_zip)!r}, {str(tmp_path / "repo")!r})
        prefs = bpy.context.preferences
        out = {{"pkg": pkg, "enabled": pkg in prefs.addons}}
        out["ops"] = {{name: op_exists(name) for name in ["run", "cancel", "new_seed", "decimate_copy", "install_deps", "check_setup"]}}
        out["panels"] = [n for n in ("VIEW3D_PT_meshrefine", "VIEW3D_PT_meshrefine_controls", "VIEW3D_PT_meshrefine_images")
                         if hasattr(bpy.types, n)]
        out["scene_props"] = hasattr(bpy.context.scene, "meshrefine") and bpy.context.scene.meshrefine.iterations
        ap = prefs.addons[pkg].preferences
        out["prefs"] = [ap.python_mode, ap.device, ap.render_engine]
        core = sys.modules[pkg + "._core"]
        out["core_pkg"] = core.CORE_PACKAGE
        out["core_parent_has_core"] = __import__("os").path.isdir(__import__("os").path.join(core.CORE_PARENT, "meshrefine_core"))
        out["torch_imported"] = "torch" in sys.modules
        out["deps_dir"] = sys.modules[pkg + ".prefs"].deps_dir()
        out["py_tag"] = "py%d%d" % sys.version_info[:2]
        kc = bpy.context.window_manager.keyconfigs.addon
        out["esc"] = [k.idname for km in kc.keymaps for k in km.keymap_items if k.type == "ESC"]
        try:  # online access is off in a fresh Blender: the installer refuses, with the reason
            bpy.ops.meshrefine.install_deps()
            out["install"] = "ran"
        except RuntimeError as e:
            out["install"] = str(e)
        bpy.ops.meshrefine.check_setup()  # the installed extension's worker environment
        out["setup"] = sys.modules[pkg + ".prefs"].SETUP_REPORT
        addon_utils.disable(pkg, default_set=True)
        out["after_disable"] = {{"enabled": pkg in prefs.addons,
                                "panel": hasattr(bpy.types, "VIEW3D_PT_meshrefine"),
                                "scene_props": hasattr(bpy.types.Scene, "meshrefine"),
                                "op": op_exists("run"),
                                "esc": [k.idname for km in kc.keymaps for k in km.keymap_items if k.type == "ESC"]}}
        emit(out)
    """,
        tmp_path,
    )
    assert res["enabled"], res
    assert all(res["ops"].values()), res["ops"]
    assert len(res["panels"]) == 3
    assert res["scene_props"] == 2000
    assert res["prefs"] == ["BLENDER", "auto", "CYCLES"]
    assert res["core_pkg"] == res["pkg"] + ".meshrefine_core" and res["core_parent_has_core"]
    assert not res["torch_imported"]
    # the dependency folder is Blender's user data of this version, per Python version, not the extension's
    assert res["deps_dir"] == str(tmp_path / "blender_user" / "datafiles" / "meshrefine" / "deps" / res["py_tag"])
    assert res["esc"] == ["meshrefine.cancel"]
    assert "online access is not allowed" in res["install"]
    setup = {text.split()[0]: ok for ok, text in res["setup"]}
    # the bundled core is found by the worker's interpreter (here the venv's Python, which has the deps)
    assert setup["meshrefine_core"] and setup["torch"] and setup["numpy"], res["setup"]
    # every module found, so Check setup compiled the CPU kernels (loaded from numba's cache when done before)
    kernels = [t for ok, t in res["setup"] if ok and t.startswith("CPU kernels ready")]
    assert kernels and re.search(r"(\d+) of \1 cached", kernels[0]), res["setup"]
    core_line = next(t for ok, t in res["setup"] if t.startswith("meshrefine_core"))
    assert str(tmp_path / "repo") in core_line  # the copy inside the installed extension, not the checkout
    assert res["after_disable"] == {"enabled": False, "panel": False, "scene_props": False, "op": False, "esc": []}


def _zip_with_version(tmp_path, version: str):
    """The extension as build.py makes it, but with another version in its manifest (an update)."""
    src = build.stage(tmp_path / f"staged-{version}")
    manifest = src / "blender_manifest.toml"
    manifest.write_text(re.sub(r'^version = "[^"]+"', f'version = "{version}"', manifest.read_text(), flags=re.M))
    out = tmp_path / f"zip-{version}"
    out.mkdir()
    build.run_tool(build.find_blender_ext(), ["build", "--source-dir", str(src), "--output-dir", str(out)])
    (z,) = out.glob("*.zip")
    return z


def test_update_and_uninstall_keep_dependencies_and_exit_clean(extension_zip, tmp_path):
    """The dependency folder (GBs of torch) is outside the extension: installing a newer version over
    it and then uninstalling leave it as it is, and Blender exits cleanly afterwards (exit code 0:
    run_blender checks it; Blender 4.2 crashed here while a property had an update= callback)."""
    newer = _zip_with_version(tmp_path, "0.1.1")
    res = run_blender(
        f"""
        import addon_utils, os, sys
        pkg = bh.install_extension({str(extension_zip)!r}, {str(tmp_path / "repo")!r})
        prefs_mod = sys.modules[pkg + ".prefs"]
        deps_dir = prefs_mod.deps_dir()
        os.makedirs(deps_dir, exist_ok=True)
        with open(os.path.join(deps_dir, "torch_stand_in.txt"), "w") as f:
            f.write("1.7 GB of wheels")
        ext_user = bpy.utils.extension_path_user(pkg, create=True)
        with open(os.path.join(ext_user, "old_style_deps.txt"), "w") as f:
            f.write("x")
        out = {{"deps_dir": deps_dir, "ext_user": ext_user}}
        bpy.ops.extensions.package_install_files(filepath={str(newer)!r}, repo="mrtest", enable_on_install=True)
        import addon_utils
        out["version_after_update"] = ".".join(map(str, addon_utils.module_bl_info(sys.modules[pkg]).get("version", ())))
        out["enabled_after_update"] = pkg in bpy.context.preferences.addons
        out["deps_dir_after_update"] = sys.modules[pkg + ".prefs"].deps_dir()
        out["kept_after_update"] = os.path.isfile(os.path.join(deps_dir, "torch_stand_in.txt"))
        out["ext_user_after_update"] = os.path.isfile(os.path.join(ext_user, "old_style_deps.txt"))
        bpy.ops.extensions.package_uninstall(repo_directory={str(tmp_path / "repo")!r}, pkg_id="meshrefine")
        out["enabled_after_uninstall"] = pkg in bpy.context.preferences.addons
        out["files_after_uninstall"] = os.path.isdir({str(tmp_path / "repo" / "meshrefine")!r})
        out["kept_after_uninstall"] = os.path.isfile(os.path.join(deps_dir, "torch_stand_in.txt"))
        out["ext_user_after_uninstall"] = os.path.isdir(ext_user)
        emit(out)
    """,
        tmp_path,
    )
    assert res["enabled_after_update"] and res["version_after_update"] == "0.1.1", res
    assert res["deps_dir_after_update"] == res["deps_dir"] and res["kept_after_update"]
    assert not res["enabled_after_uninstall"] and not res["files_after_uninstall"]
    assert res["kept_after_uninstall"], res
    # what the old location (the extension's own user folder) did: Blender removed it with the extension
    assert not res["ext_user_after_uninstall"], res
