"""Image-guided stage 1: the picture fitted onto the start view's silhouette (pipelines/image_fit.py,
stages/guide_image.py), its cut-out, the low-IoU warning, the stage hash and bad pictures."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from meshrefine_core.job.errors import InputError
from meshrefine_core.job.folder import JobDir
from meshrefine_core.job.images import depth_to_control, read_mask_png, read_rgb_png, write_depth_png
from meshrefine_core.job.runner import STAGES, run_stages, stage_hash
from meshrefine_core.pipelines.image_fit import FitOptions, Similarity, corner_error, fit_similarity, moments_start
from meshrefine_core.stages.guide_image import read_picture

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest: per-pixel ops, a shared 2-core machine
RES = 256  # the tests' target (the stage's is 512²: `meshrefine bench imagefit` measures that)


def blob(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """An asymmetric object in target pixels: a body (ellipse), a head (box) and one ear (disc)."""
    x, y = x * 512 / RES, y * 512 / RES  # drawn for 512², scaled to RES
    body = ((x - 250) / 105) ** 2 + ((y - 300) / 140) ** 2 <= 1
    head = (x >= 200) & (x <= 320) & (y >= 110) & (y <= 185)
    ear = (x - 345) ** 2 + (y - 120) ** 2 <= 32**2
    return body | head | ear


def bar(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Another object: a wide, flat bar."""
    x, y = x * 512 / RES, y * 512 / RES
    return (np.abs(x - 256) <= 230) & (np.abs(y - 256) <= 28)


def draw(shape, to_target: Similarity, size: tuple[int, int], ss: int = 3) -> np.ndarray:
    """(H, W) coverage of ``shape`` (given in target pixels) seen through ``to_target`` (picture → target)."""
    h, w = size
    off = (np.arange(ss) + 0.5) / ss
    ys = (np.arange(h)[:, None] + off[None, :]).ravel()
    xs = (np.arange(w)[:, None] + off[None, :]).ravel()
    xx, yy = np.meshgrid(xs, ys)
    pts = to_target.apply(np.stack([xx.ravel(), yy.ravel()], axis=1))
    inside = shape(pts[:, 0], pts[:, 1]).reshape(h * ss, w * ss).astype(np.float32)
    return inside.reshape(h, ss, w, ss).mean(axis=(1, 3))


def case(k: float, theta: float, size: tuple[int, int], centre: tuple[float, float]) -> Similarity:
    """Picture → target for a picture k times the target's size, turned by theta, with the target's
    centre at ``centre`` in the picture."""
    rot = Similarity(1 / k, theta).matrix()[:, :2]
    t = np.array([RES / 2, RES / 2]) - rot @ np.asarray(centre, float)
    return Similarity(1 / k, theta, float(t[0]), float(t[1]))


TARGET = draw(blob, Similarity(), (RES, RES)) > 0.5  # hard, as the stage reads control depth > 0
CASES = [
    (0.72, 0.0, (260, 305), (150.0, 125.0)),
    (1.28, 0.0, (450, 380), (190.0, 235.0)),
    (1.0, 0.0, (350, 350), (165.5, 186.25)),
    (0.9, 6.0, (320, 300), (155.0, 165.0)),
]


@pytest.mark.parametrize("k, theta, size, centre", CASES)
def test_search_puts_the_picture_back_within_a_pixel(k, theta, size, centre):
    truth = case(k, theta, size, centre)
    picture = draw(blob, truth, size)
    fit = fit_similarity(picture, TARGET, FitOptions(method="search"))
    err = corner_error(fit.transform, truth, picture)
    assert err < 1.0, (err, fit.transform, truth)
    assert fit.iou > 0.98 and fit.iou >= fit.iou_moments - 1e-3
    assert abs(fit.transform.rotation_deg - theta) < 0.5


def test_moments_start_and_gradient_refinement():
    truth = case(1.2, 0.0, (400, 350), (175.0, 200.0))
    picture = draw(blob, truth, (400, 350))
    start = moments_start(picture, TARGET, 0.0)
    assert corner_error(start, truth, picture) < 2.0  # the same shape: its moments are nearly right
    fit = fit_similarity(picture, TARGET, FitOptions(method="gradient", max_rotation_deg=0.0, gradient_iters=60))
    assert fit.transform.rotation_deg == 0.0 and corner_error(fit.transform, truth, picture) < 1.0


def test_search_beats_moments_when_the_picture_has_an_extra_part():
    """A shadow under the object (not in the coarse shape) drags the moments, not the IoU's optimum."""
    truth = case(1.0, 0.0, (350, 350), (175.0, 175.0))

    def with_shadow(x, y):  # about 6 % of the object's area, below it
        return blob(x, y) | (((x - 125) / 45) ** 2 + ((y - 222) / 6) ** 2 <= 1)

    picture = draw(with_shadow, truth, (350, 350))
    moments = fit_similarity(picture, TARGET, FitOptions(method="moments"))
    search = fit_similarity(picture, TARGET, FitOptions(method="search"))
    on_object = draw(blob, truth, (350, 350))
    assert corner_error(search.transform, truth, on_object) < 0.5 * corner_error(moments.transform, truth, on_object)
    assert search.iou > moments.iou


# --------------------------------------------------------------------------- the stage
def make_job(tmp_path, picture_path, **single) -> JobDir:
    """A job with only render/depth_start.png (the blob's silhouette), single.image = the picture."""
    job = JobDir.create(
        tmp_path / "job", {"single": {"image": str(picture_path), "resolution": RES, **single}, "device": "cpu"}
    )
    write_depth_png(job.path("render/depth_start.png"), depth_to_control(TARGET.astype(float), TARGET))
    return job


def save_picture(path, shape=blob, rgba=True, k=1.1, size=(320, 300), centre=(150.0, 160.0)):
    truth = case(k, 0.0, size, centre)
    cover = draw(shape, truth, size)
    rgb = np.stack([0.2 + 0.5 * cover, 0.3 + 0.2 * cover, 0.6 * np.ones_like(cover)], axis=-1)  # never white
    if rgba:
        a = np.dstack([rgb, cover])
        Image.fromarray((a * 255 + 0.5).astype(np.uint8), "RGBA").save(path)
    else:
        white = rgb * cover[..., None] + (1 - cover[..., None])
        Image.fromarray((white * 255 + 0.5).astype(np.uint8), "RGB").save(path)
    return truth, cover


def no_sam(monkeypatch, tmp_path):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("MESHREFINE_MODELS_DIR", raising=False)
    return {"dir": str(tmp_path / "no-models")}


def stage_info(job: JobDir) -> dict:
    return json.loads(job.path("job.json").read_text())["stages"]["single"]["info"]


def test_rgba_picture_replaces_stage_one(tmp_path):
    truth, cover = save_picture(tmp_path / "pic.png")
    job = make_job(tmp_path, tmp_path / "pic.png")
    logs = []
    assert run_stages(job, ["single"], log=logs.append) == {"single": "ran"}
    info = stage_info(job)
    assert info["source"] == "image" and info["cutout"] == "alpha" and info["warnings"] == []
    fit = info["fit"]
    got = Similarity(fit["scale"], fit["rotation_deg"], *fit["translation"])
    assert corner_error(got, truth, cover) < 1.0 and fit["iou"] > 0.98
    mask = read_mask_png(job.path("single/mask.png")) > 0.5
    rgb, _ = read_rgb_png(job.path("single/image.png"))
    assert mask.shape == rgb.shape[:2] == (RES, RES)
    assert (mask & TARGET).sum() / (mask | TARGET).sum() > 0.98
    assert np.allclose(rgb[~mask].mean(axis=0), 1.0, atol=0.03)  # composited on white
    assert abs(rgb[mask & TARGET].mean(axis=0)[2] - 0.6) < 0.03  # the picture's colour
    assert not any("WARNING" in m for m in logs)
    # nothing changed: skipped; the picture's bytes changed: rerun
    assert run_stages(job, ["single"]) == {"single": "skipped"}
    save_picture(tmp_path / "pic.png", k=1.2)
    assert run_stages(job, ["single"]) == {"single": "ran"}


def test_rgb_picture_is_cut_out_by_the_masks_segmentation(tmp_path, monkeypatch):
    truth, cover = save_picture(tmp_path / "pic.png", rgba=False)
    job = make_job(tmp_path, tmp_path / "pic.png")
    job.params["models"] = no_sam(monkeypatch, tmp_path)
    job.save()
    logs = []
    run_stages(job, ["single"], log=logs.append)
    info = stage_info(job)
    assert info["cutout"] == "threshold" and info["cutout_fallback"] is True  # offline: no SAM weights
    assert any("FALLBACK" in m for m in logs)
    fit = info["fit"]
    assert corner_error(Similarity(fit["scale"], fit["rotation_deg"], *fit["translation"]), truth, cover) < 1.0


def test_rgb_picture_with_tiny_sam(tmp_path):
    """The SAM path runs (tiny random SAM: its mask means nothing, so only the plumbing is checked)."""
    from meshrefine_core.testing import tiny_sd

    models = tmp_path / "models"
    tiny_sd.build_tiny_models(models, ["sam"])
    save_picture(tmp_path / "pic.png", rgba=False)
    job = make_job(tmp_path, tmp_path / "pic.png", image_mask="sam")
    job.params["models"] = {"dir": str(models)}
    job.save()
    try:
        run_stages(job, ["single"])
    except InputError as e:  # a random SAM may well find no object: the clear error, not a crash
        assert "no object found" in e.message
        return
    assert stage_info(job)["cutout"] == "sam"


def test_picture_of_another_object_warns(tmp_path):
    save_picture(tmp_path / "bar.png", shape=bar)
    job = make_job(tmp_path, tmp_path / "bar.png")
    logs = []
    run_stages(job, ["single"], log=logs.append)
    info = stage_info(job)
    assert info["fit"]["iou"] < 0.7
    assert len(info["warnings"]) == 1 and "does not show this shape" in info["warnings"][0]
    assert any("WARNING" in m and "single.image_min_iou" in m for m in logs)


def test_the_picture_is_part_of_the_stage_hash(tmp_path):
    save_picture(tmp_path / "pic.png")
    job = make_job(tmp_path, tmp_path / "pic.png")
    single = STAGES["single"]
    h = stage_hash(job, single)
    (tmp_path / "pic.png").write_bytes((tmp_path / "pic.png").read_bytes() + b"\0")  # same path, other bytes
    assert stage_hash(job, single) != h
    job.params["single"] = {"image": "pic_in_job.png"}  # relative: in the job folder
    missing = stage_hash(job, single)
    save_picture(job.path("pic_in_job.png"))
    assert stage_hash(job, single) != missing


def test_bad_pictures_are_clear_errors(tmp_path, monkeypatch):
    from meshrefine_core.stages.single import SingleViewParams

    with pytest.raises(InputError, match="does not exist"):
        SingleViewParams.from_params({"image": str(tmp_path / "nope.png")})
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(InputError, match="cannot read the picture"):
        read_picture(tmp_path / "junk.png", 2048)
    # an empty picture (white, no object) and a fully transparent one: no object found
    Image.fromarray(np.full((300, 400, 3), 255, np.uint8)).save(tmp_path / "white.png")
    Image.fromarray(np.zeros((300, 400, 4), np.uint8), "RGBA").save(tmp_path / "clear.png")
    for name in ("white.png", "clear.png"):
        job = make_job(tmp_path / name.split(".")[0], tmp_path / name)
        job.params["models"] = no_sam(monkeypatch, tmp_path)
        job.save()
        with pytest.raises(InputError, match="no object found") as e:
            run_stages(job, ["single"])
        assert "transparent background" in e.value.hint
        assert json.loads(job.path("job.json").read_text())["stages"]["single"]["status"] == "failed"


def test_large_pictures_are_reduced_and_the_fit_is_in_their_pixels(tmp_path):
    truth, cover = save_picture(tmp_path / "big.png", k=4.4, size=(1300, 1150), centre=(575.0, 650.0))
    rgb, alpha, factor = read_picture(tmp_path / "big.png", 4 * RES)
    assert factor == 2 and rgb.shape == (650, 575, 3) and alpha is not None
    job = make_job(tmp_path, tmp_path / "big.png")
    run_stages(job, ["single"])
    fit = stage_info(job)["fit"]
    got = Similarity(fit["scale"], fit["rotation_deg"], *fit["translation"])
    # the reduction's box filter moves pixel centres by (factor − 1) / 2 picture pixels: within a pixel here
    assert corner_error(got, truth, cover) < 1.5


def test_cli_image_needs_no_prompt_and_refuses_a_missing_picture(tmp_path, monkeypatch, capsys):
    import trimesh

    from meshrefine_core.cli import main
    from meshrefine_core.job import runner

    monkeypatch.setattr(runner, "run_stages", lambda job, names, **kw: {})
    asked = []
    monkeypatch.setattr("meshrefine_core.models.registry.resolve_all", lambda names, *a, **k: asked.append(names))
    mesh = tmp_path / "box.obj"
    trimesh.creation.box().export(mesh)
    base = ["run", str(mesh), "--job", str(tmp_path / "job"), "--quiet", "--device", "cpu"]
    assert main(base) == 1 and "no prompt" in capsys.readouterr().err
    assert main(base + ["--image", str(tmp_path / "nope.png")]) == 1
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "job" / "job.json").exists()
    save_picture(tmp_path / "pic.png")
    assert main(base + ["--image", str(tmp_path / "pic.png")]) == 0
    job = JobDir.open(tmp_path / "job")
    assert job.params["single"]["image"] == str((tmp_path / "pic.png").resolve())
    assert asked and all("sd15" not in names for names in asked)  # stage 1 loads no diffusion model
