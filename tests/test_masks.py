"""Masks stage: SAM box prompts (coordinates checked through an oracle decoder), the threshold fallback, reporting."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from sam_oracle import OracleDecoder

from meshrefine_core.job.errors import ModelError
from meshrefine_core.job.folder import JobDir, view_file
from meshrefine_core.job.images import read_mask_png, write_mask_png, write_rgb_png
from meshrefine_core.job.runner import run_stages
from meshrefine_core.pipelines import masks as seg
from meshrefine_core.stages.masks import MaskParams
from meshrefine_core.testing.tiny_sd import shared_tiny_models

RES = 256


@pytest.fixture(scope="module")
def tiny():
    return shared_tiny_models()


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest


def disk(cx, cy, r, res=RES):
    yy, xx = np.mgrid[:res, :res] + 0.5
    return (xx - cx) ** 2 + (yy - cy) ** 2 < r**2


def scene(cx=140.0, cy=110.0, r=50.0, res=RES):
    """A red disk (the object, with a darker hole-free pattern) on white, plus a grey speck far away."""
    obj = disk(cx, cy, r, res)
    rgb = np.ones((res, res, 3), np.float32)
    rgb[obj] = [0.8, 0.2, 0.1]
    rgb[obj & disk(cx, cy, r / 3, res)] = [0.95, 0.9, 0.9]  # a pale patch inside: must not become a hole
    speck = disk(20, 230, 4, res)
    rgb[speck] = 0.3
    noise = np.random.default_rng(0).normal(0, 0.01, rgb.shape).astype(np.float32)
    return np.clip(rgb + noise, 0, 1), obj


def test_box_helpers():
    m = np.zeros((100, 100), bool)
    m[10:20, 30:60] = True
    assert seg.mask_box(m) == (30.0, 10.0, 60.0, 20.0)
    assert seg.mask_box(m, 0.1) == (20.0, 0.0, 70.0, 30.0)
    assert seg.mask_box(np.zeros((8, 8))) == (0.0, 0.0, 8.0, 8.0)
    assert np.array_equal(seg.box_mask((30.0, 10.0, 60.0, 20.0), (100, 100)), m)


def test_threshold_fallback_finds_the_object():
    rgb, obj = scene()
    sil = disk(135, 115, 45)  # the coarse silhouette: near, not equal
    region = seg.box_mask(seg.mask_box(sil, 0.05), sil.shape)
    m = seg.threshold_mask(rgb, region)
    assert seg.iou(m, obj) > 0.97
    assert not m[disk(20, 230, 6)].any()  # the speck is outside the box: dropped


def test_clean_mask_drops_specks_and_fills_holes():
    m = disk(50, 50, 20, 100) & ~disk(50, 50, 5, 100)
    m |= disk(90, 10, 1.5, 100)
    out = seg.clean_mask(m, min_area=0.01)
    assert out[50, 50] and not out[10, 90]
    assert seg.iou(out, disk(50, 50, 20, 100)) > 0.99


def test_sam_box_prompt_coordinates(tiny):
    sam = seg.load_sam("sam", {"dir": str(tiny)}, "cpu")
    rgb, obj = scene()
    rgb[disk(240, 100, 10)] = [0.1, 0.1, 0.8]  # another object, outside the box
    oracle = OracleDecoder(sam.model, sam.processor)
    try:
        m, score = seg.sam_object_mask(sam, rgb, disk(135, 115, 45), MaskParams().box_margin, MaskParams().min_area)
    finally:
        oracle.remove()
    # the box reached SAM in its resized frame (longest side = the processor's size)
    scale = sam.processor.image_processor.size["longest_edge"] / RES
    want = np.array(seg.mask_box(disk(135, 115, 45), 0.05)) * scale
    np.testing.assert_allclose(oracle.seen["box"][0, 0].numpy(), want, atol=1e-3)
    assert m.shape == (RES, RES) and score == 1.0
    assert seg.iou(m, obj) > 0.9  # the right object, in place
    assert not m[disk(240, 100, 10)].any() and not m[disk(20, 230, 4)].any()


def make_views_job(root, models_dir, method="auto"):
    job = JobDir.create(root, {"prompt": "a red disk", "models": {"dir": str(models_dir)}, "masks": {"method": method}})
    objs = []
    for i in range(6):
        rgb, obj = scene(cx=100 + 10 * i, cy=120, r=40 + 3 * i)
        write_rgb_png(job.path(f"multiview/{view_file('rgb', i)}"), rgb)
        write_mask_png(
            job.path(f"render/{view_file('mask', i)}"), disk(100 + 10 * i, 122, 36 + 3 * i).astype(np.float32)
        )
        objs.append(obj)
    return job, objs


def test_stage_fallback_is_reported(tiny, tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("MESHREFINE_MODELS_DIR", raising=False)
    job, objs = make_views_job(tmp_path / "job", tmp_path / "no-models")
    logs, events = [], []
    assert run_stages(job, ["masks"], log=logs.append, progress=events.append) == {"masks": "ran"}
    info = json.loads(job.path("job.json").read_text())["stages"]["masks"]["info"]
    assert info["method"] == "threshold" and info["fallback"] is True and "'sam'" in info["fallback_reason"]
    assert any("FALLBACK" in m for m in logs)
    assert any(e.data.get("fallback") for e in events)
    for i, obj in enumerate(objs):
        m = read_mask_png(job.path(f"multiview/{view_file('mask', i)}")) > 0.5
        assert seg.iou(m, obj) > 0.95
    assert len(info["views"]) == 6 and all(v["iou_with_coarse"] > 0.6 for v in info["views"])


def test_stage_with_sam_weights(tiny, tmp_path):
    job, _ = make_views_job(tmp_path / "job", tiny)
    run_stages(job, ["masks"])
    info = json.loads(job.path("job.json").read_text())["stages"]["masks"]["info"]
    assert info["method"] == "sam" and info["fallback"] is False and info["sam_model"] == "sam"
    for i in range(6):
        m = read_mask_png(job.path(f"multiview/{view_file('mask', i)}"))
        assert m.shape == (RES, RES) and set(np.unique(m)) <= {0.0, 1.0}
    assert all("sam_score" in v for v in info["views"])


def test_sam_required_but_missing(tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("MESHREFINE_MODELS_DIR", raising=False)
    job, _ = make_views_job(tmp_path / "job", tmp_path / "none", method="sam")
    with pytest.raises(ModelError, match="'sam'"):
        run_stages(job, ["masks"])


def test_larger_sam_option(tiny, tmp_path):
    models = tmp_path / "models"
    shutil.copytree(tiny / "sam", models / "sam-large")
    sam = seg.load_sam("sam-large", {"dir": str(models)}, "cpu")
    assert sam.name == "sam-large"
    with pytest.raises(Exception, match="masks.method"):
        MaskParams.from_params({"method": "guess"})


# --------------------------------------------------------------------------- cross-view consistency
def consistent_job(root, blob_view=0, drop_view=2):
    """A job whose six RGB views show one ellipsoid (red on white) as the rig sees it, except a red
    blob of background beside it in ``blob_view`` and a part cut off in ``drop_view``."""
    import trimesh

    from meshrefine_core.job.cameras import CameraRig
    from meshrefine_core.refine import render_targets

    m = trimesh.creation.icosphere(4)
    v, f = np.asarray(m.vertices) * [0.45, 0.3, 0.25], np.asarray(m.faces)
    rig = CameraRig.fit(v)
    masks = render_targets(v, f, rig, RES)[1].numpy() > 0.5
    job = JobDir.create(root, {"prompt": "an egg", "masks": {"method": "threshold"}})
    rig.save(job.path("cameras.json"))
    yy, xx = np.mgrid[:RES, :RES]
    cols = np.nonzero(masks[blob_view].any(0))[0]
    for i in range(6):
        write_mask_png(job.path(f"render/{view_file('mask', i)}"), masks[i].astype(np.float32))
        obj = masks[i].copy()
        if i == blob_view:  # a disk of background touching the right end of the object
            obj |= (xx - (cols[-1] + 10)) ** 2 + (yy - RES / 2) ** 2 < 18**2
        if i == drop_view:
            obj &= xx < np.nonzero(obj.any(0))[0][-1] - 25  # the right end cut off
        rgb = np.ones((RES, RES, 3), np.float32)
        rgb[obj] = [0.8, 0.2, 0.1]
        write_rgb_png(job.path(f"multiview/{view_file('rgb', i)}"), rgb)
    return job


def test_stage_records_which_views_are_distrusted(tmp_path):
    job = consistent_job(tmp_path / "job")
    logs = []
    run_stages(job, ["masks"], log=logs.append)
    info = json.loads(job.path("job.json").read_text())["stages"]["masks"]["info"]
    assert info["consistency"] == "checked" and info["distrusted"] == ["front", "right"]
    views = info["views"]
    assert views[0]["unexplained"] > 0.02 and views[2]["missing"] > 0.02  # over MaskParams.distrust_share
    assert [v["distrusted"] for v in views] == [True, False, True, False, False, False]
    assert all(v["unexplained"] < 0.005 and v["missing"] < 0.005 for i, v in enumerate(views) if i not in (0, 2))
    assert any("distrusted views" in m and "front, right" in m for m in logs)
    from meshrefine_core.job.images import read_rgb_png

    for i in range(6):
        rgb, _ = read_rgb_png(job.path(f"multiview/{view_file('consistency', i)}"))
        assert rgb.shape == (RES, RES, 3)
        frame_red = rgb[0, :, 0].mean() > 0.9 and rgb[0, :, 1].mean() < 0.3
        assert frame_red == (i in (0, 2))
    red = read_rgb_png(job.path(f"multiview/{view_file('consistency', 0)}"))[0][4:-4, 4:-4]
    blue = read_rgb_png(job.path(f"multiview/{view_file('consistency', 2)}"))[0][4:-4, 4:-4]
    assert ((red[..., 0] > 0.9) & (red[..., 1] < 0.3)).sum() > 300  # the blob's pixels, in red
    assert ((blue[..., 2] > 0.9) & (blue[..., 0] < 0.3)).sum() > 300  # the cut-off part, in blue


def test_stage_without_cameras_skips_the_check(tmp_path, monkeypatch):
    job, _ = make_views_job(tmp_path / "job", tmp_path / "no-models", method="threshold")
    run_stages(job, ["masks"])
    info = json.loads(job.path("job.json").read_text())["stages"]["masks"]["info"]
    assert info["consistency"].startswith("skipped") and info["distrusted"] == []
    assert "unexplained" not in info["views"][0]


def test_addon_names_the_distrusted_views(tmp_path):
    """The add-on's reading of job.json (bpy-free, run in the bpy wheel's Python as the add-on is)
    and its preview kind for the consistency images."""
    from blender_helpers import run_blender

    job = consistent_job(tmp_path / "job")
    run_stages(job, ["masks"])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "job.json").write_text("{not json")
    got = run_blender(
        f"""
        from addon import props, results
        emit({{
            "show": [item[0] for item in props.PREVIEW_ITEMS],
            "images": sorted(results.IMAGE_FILES),
            "job": results.distrusted_views({str(job.root)!r}),
            "bad": results.distrusted_views({str(tmp_path / "bad")!r}),
            "none": results.distrusted_views({str(tmp_path / "nowhere")!r}),
            "kinds": results.STAGE_IMAGES["masks"],
            "files": results.IMAGE_FILES["consistency"][0],
        }})
        """,
        tmp_path,
    )
    assert got["job"] == ["front", "right"] and got["bad"] == [] and got["none"] == []
    assert got["kinds"] == ["masks", "consistency"]
    assert sorted(got["show"]) == got["images"]  # every image sheet has its Show item, the checks too
    assert got["files"] == [f"multiview/consistency_{i:02d}.png" for i in range(6)]
    assert all(job.path(f).exists() for f in got["files"])


def test_the_consistency_record_uses_stage_3s_lengths():
    # the masks stage reports which view stage 3 will distrust: the same check with the same lengths
    # (MaskParams keeps its own copy so that importing the stage does not import torch)
    from meshrefine_core.refine import RefineParams

    m, r = MaskParams(), RefineParams()
    for name in ("consistency_tolerance_px", "consistency_inset_px", "consistency_grow_px"):
        assert getattr(m, name) == getattr(r, name), name
