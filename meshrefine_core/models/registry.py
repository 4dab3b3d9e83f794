"""The models the pipeline uses, where their weights are found, and how to get them.

Every model has a short name (``sd15``, ``controlnet-depth``, ``wonder3d``, ``sam``, ``clip``,
``mv-controlnet`` ...), a hub id and revision, licence, approximate download size and role.
A model's folder is looked up, first match wins:

1. ``models.paths.<name>`` in the job parameters (the add-on's per-model preference): that folder
   and nothing else;
2. ``<dir>/<name>`` (or ``<dir>/<hub org>/<hub repo>``, or ``<dir>/<hub repo>``) for ``dir`` =
   ``models.dir`` in the job parameters (``--models-dir``, the add-on's models folder), then the
   ``MESHREFINE_MODELS_DIR`` environment variable;
3. the Hugging Face hub cache (``HF_HOME`` / ``HF_HUB_CACHE``), as ``from_pretrained`` uses it;
4. a download into that cache, unless offline (``HF_HUB_OFFLINE=1``) or ``models.download`` is false.

A folder that is found is checked before use (required files present, configs readable and of the
expected class, safetensors headers intact); a bad one is rejected with a :class:`ModelError`
naming the file. Missing weights give one :class:`ModelError` naming every missing model of the
request (:func:`resolve_all`: a stage's models at once), their sizes and total, and the two ways to
get them (``meshrefine models download NAME ...``, or local folders).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from ..job.errors import ModelError

ENV_MODELS_DIR = "MESHREFINE_MODELS_DIR"

#: Weight file names in order of preference (safetensors first; no fp16 "variant" files).
WEIGHT_NAMES = (
    "model.safetensors",
    "diffusion_pytorch_model.safetensors",
    "pytorch_model.bin",
    "diffusion_pytorch_model.bin",
)

#: The file name of a LoRA in diffusers' format (``save_lora_weights`` / ``load_lora_weights``).
LORA_WEIGHTS = "pytorch_lora_weights.safetensors"


@dataclass(frozen=True)
class Component:
    """One loadable part of a model folder: a subfolder with a config and (usually) weights."""

    folder: str  # "" = the model folder itself
    config: str = "config.json"
    #: accepted values of the config's ``_class_name`` (diffusers) or ``model_type`` (transformers); empty = any
    classes: tuple[str, ...] = ()
    weights: bool = True


@dataclass(frozen=True)
class ModelSpec:
    """A model of the registry."""

    name: str
    role: str
    stage: str
    hub_id: Optional[str]
    licence: str
    size_gb: float  # approximate download size
    revision: str = "main"
    components: tuple[Component, ...] = ()
    extra_files: tuple[str, ...] = ()  # other required files, "a|b" = either
    download_patterns: tuple[str, ...] = ()  # non-weight files to download (weights are chosen per component)
    optional: bool = False  # the pipeline works without it (it says so)
    note: str = ""

    @property
    def size_text(self) -> str:
        return size_text(self.size_gb)

    def describe(self) -> str:
        src = f"{self.hub_id}@{self.revision}" if self.hub_id else "no public weights"
        return f"'{self.name}' ({self.role}; {src}, {self.size_text}, licence {self.licence})"


def size_text(size_gb: float) -> str:
    """An approximate download size for people: ~4.3 GB, ~375 MB."""
    return f"~{size_gb:.2g} GB" if size_gb >= 1 else f"~{size_gb * 1000:.0f} MB"


def _sam(name: str, hub_id: str, size: float) -> ModelSpec:
    return ModelSpec(
        name,
        "Segment Anything: foreground masks of the generated views",
        "masks, single",
        hub_id,
        "Apache-2.0",
        size,
        components=(Component("", classes=("sam",)),),
        extra_files=("preprocessor_config.json|processor_config.json",),
        download_patterns=("config.json", "preprocessor_config.json"),
    )


MODELS: dict[str, ModelSpec] = {
    s.name: s
    for s in [
        ModelSpec(
            "sd15",
            "Stable Diffusion 1.5: text-to-image base of the single view",
            "single",
            "stable-diffusion-v1-5/stable-diffusion-v1-5",
            "CreativeML OpenRAIL-M",
            4.3,
            components=(
                Component("unet", classes=("UNet2DConditionModel",)),
                Component("vae", classes=("AutoencoderKL",)),
                Component("text_encoder", classes=("clip_text_model",)),
                Component("tokenizer", config="tokenizer_config.json", weights=False),
                Component("scheduler", config="scheduler_config.json", weights=False),
            ),
            extra_files=("model_index.json",),
            download_patterns=(
                "model_index.json",
                "scheduler/*",
                "tokenizer/*",
                "feature_extractor/*",
                "unet/config.json",
                "vae/config.json",
                "text_encoder/config.json",
            ),
            note="fp32 safetensors of unet, vae and text encoder; the safety checker is not used",
        ),
        ModelSpec(
            "controlnet-depth",
            "depth ControlNet for SD 1.5: the start-view depth steers the single view",
            "single",
            "lllyasviel/control_v11f1p_sd15_depth",
            "CreativeML OpenRAIL-M",
            1.45,
            components=(Component("", classes=("ControlNetModel",)),),
            download_patterns=("config.json",),
        ),
        ModelSpec(
            "lcm-lora-sd15",
            "LCM-LoRA for SD 1.5: the fast single-view preview in 4 steps (single.preset = fast)",
            "single",
            "latent-consistency/lcm-lora-sdv1-5",
            "openrail++",
            0.135,
            extra_files=(LORA_WEIGHTS,),
            download_patterns=(LORA_WEIGHTS,),
            note="a LoRA in diffusers' format, loaded onto sd15 with load_lora_weights (needs peft)",
        ),
        ModelSpec(
            "wonder3d",
            "Wonder3D v1.0: six normal and colour views from the single view",
            "multiview",
            "flamehaze1115/wonder3d-v1.0",
            "AGPL-3.0",
            3.4,
            components=(
                Component("unet"),
                Component("vae", classes=("AutoencoderKL",)),
                Component("image_encoder", classes=("clip_vision_model",)),
                Component("feature_extractor", config="preprocessor_config.json", weights=False),
                Component("scheduler", config="scheduler_config.json", weights=False),
            ),
            download_patterns=(
                "model_index.json",
                "scheduler/*",
                "feature_extractor/*",
                "unet/config.json",
                "vae/config.json",
                "image_encoder/config.json",
            ),
        ),
        _sam("sam", "facebook/sam-vit-base", 0.375),
        _sam("sam-large", "facebook/sam-vit-large", 1.25),
        _sam("sam-huge", "facebook/sam-vit-huge", 2.56),
        ModelSpec(
            "clip",
            "CLIP ViT-B/32: evaluation (CLIPScore of the refined mesh's renders)",
            "eval",
            "openai/clip-vit-base-patch32",
            "MIT",
            0.6,
            components=(Component("", classes=("clip",)),),
            extra_files=("preprocessor_config.json|processor_config.json", "tokenizer.json|vocab.json"),
            download_patterns=(
                "config.json",
                "preprocessor_config.json",
                "tokenizer.json",
                "tokenizer_config.json",
                "vocab.json",
                "merges.txt",
                "special_tokens_map.json",
            ),
        ),
        ModelSpec(
            "mv-controlnet",
            "multi-view ControlNet (the paper's architecture): coarse normals steer Wonder3D",
            "multiview",
            None,
            "yours (trained locally)",
            1.6,
            components=(Component(""),),
            optional=True,
            note="the paper's weights are not public: train with `meshrefine train mv-controlnet`; "
            "without it the multiview stage uses the training-free structural guidance",
        ),
    ]
}


@dataclass
class Located:
    """A model folder that was found, and where it came from (for logs and ``models path``)."""

    spec: ModelSpec
    path: Path
    origin: str


@dataclass
class ModelSettings:
    """The ``models`` block of the job parameters (all optional)."""

    dir: Optional[str] = None
    paths: dict[str, str] = field(default_factory=dict)
    download: bool = True

    @classmethod
    def from_params(cls, params: dict | None) -> "ModelSettings":
        p = dict(params or {})
        return cls(dir=p.get("dir") or None, paths=dict(p.get("paths") or {}), download=bool(p.get("download", True)))


def get_spec(name: str) -> ModelSpec:
    try:
        return MODELS[name]
    except KeyError:
        raise ModelError(f"unknown model {name!r}", f"models are: {', '.join(MODELS)}") from None


# --------------------------------------------------------------------------- checking a folder
def _first_existing(folder: Path, alternatives: str) -> Optional[Path]:
    for rel in alternatives.split("|"):
        if (folder / rel).is_file():
            return folder / rel
    return None


def _read_json(path: Path, spec: ModelSpec) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(
            f"model {spec.describe()}: {path} is corrupt (not readable JSON: {e})",
            f"delete the folder {path.parent} and get the model again (`meshrefine models download {spec.name}`)",
        ) from e
    if not isinstance(data, dict):
        raise ModelError(f"model '{spec.name}': {path} is not a JSON object", "get the model again")
    return data


def weight_file(folder: Path) -> Optional[Path]:
    """The weights file a component folder holds (or the index of sharded weights), or None."""
    for n in WEIGHT_NAMES:
        for cand in (folder / n, folder / f"{n}.index.json"):
            if cand.is_file():
                return cand
    return None


def _check_safetensors(path: Path, spec: ModelSpec) -> None:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            keys = list(f.keys())
    except Exception as e:  # safetensors raises its own error types
        raise ModelError(
            f"model {spec.describe()}: weights file {path} is corrupt or truncated ({e})",
            f"delete {path} and get the model again (`meshrefine models download {spec.name}`)",
        ) from e
    if not keys:
        raise ModelError(f"model '{spec.name}': weights file {path} holds no tensors", "get the model again")


def check_folder(spec: ModelSpec, folder: str | Path) -> Path:
    """Check that ``folder`` holds ``spec``'s files, of the right kind; raise :class:`ModelError` naming the bad file."""
    folder = Path(folder)
    how = (
        f"get it with `meshrefine models download {spec.name}`"
        if spec.hub_id
        else "point to the folder its save_pretrained wrote"
    )
    if not folder.is_dir():
        raise ModelError(f"model {spec.describe()}: {folder} is not a folder", how)
    for alt in spec.extra_files:
        found_file = _first_existing(folder, alt)
        if found_file is None:
            raise ModelError(
                f"model {spec.describe()}: {folder} is incomplete, {alt.replace('|', ' or ')} is missing",
                f"{how}, or fix the folder",
            )
        if found_file.suffix == ".safetensors":  # a weights file of its own (a LoRA)
            _check_safetensors(found_file, spec)
    for comp in spec.components:
        sub = folder / comp.folder if comp.folder else folder
        cfg = sub / comp.config
        if not cfg.is_file():
            raise ModelError(
                f"model {spec.describe()}: {folder} is incomplete, {cfg.relative_to(folder)} is missing",
                f"{how}, or fix the folder",
            )
        data = _read_json(cfg, spec)
        found = data.get("_class_name") or data.get("model_type")
        if comp.classes and found not in comp.classes:
            raise ModelError(
                f"model {spec.describe()}: {cfg} describes a {found or 'model of unknown type'}, "
                f"expected {' or '.join(comp.classes)}",
                f"this is not a '{spec.name}' checkpoint; point --models-dir / models.paths.{spec.name} to the right folder",
            )
        if comp.weights:
            w = weight_file(sub)
            if w is None:
                raise ModelError(
                    f"model {spec.describe()}: no weights in {sub} (expected one of {', '.join(WEIGHT_NAMES)})",
                    f"{how}, or fix the folder",
                )
            shards = (
                [sub / s for s in sorted(set(_read_json(w, spec).get("weight_map", {}).values()))]
                if w.name.endswith(".index.json")
                else [w]
            )
            for f in shards:
                if not f.is_file() or f.stat().st_size == 0:
                    raise ModelError(f"model {spec.describe()}: weights file {f} is missing or empty", how)
                if f.suffix == ".safetensors":
                    _check_safetensors(f, spec)
    return folder


# --------------------------------------------------------------------------- finding a folder
def _hub_offline() -> bool:
    from huggingface_hub import constants

    env = os.environ.get("HF_HUB_OFFLINE") or os.environ.get("TRANSFORMERS_OFFLINE") or ""
    return env.strip().lower() in ("1", "true", "yes", "on") or bool(constants.HF_HUB_OFFLINE)


def _dir_candidates(spec: ModelSpec, root: Path) -> list[Path]:
    cands = [root / spec.name]
    if spec.hub_id:
        cands += [root / spec.hub_id, root / spec.hub_id.split("/")[-1]]
    return cands


def _hub_cached(spec: ModelSpec) -> Optional[Path]:
    if not spec.hub_id:
        return None
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(spec.hub_id, revision=spec.revision, local_files_only=True))
    except Exception:  # LocalEntryNotFoundError and friends: not cached
        return None


def search_order(settings: ModelSettings, env: dict | None = None) -> list[tuple[str, Path]]:
    """The models folders searched, in order, with where each came from."""
    env = os.environ if env is None else env
    out = []
    if settings.dir:
        out.append(("models.dir / --models-dir", Path(settings.dir).expanduser()))
    if env.get(ENV_MODELS_DIR):
        out.append((ENV_MODELS_DIR, Path(env[ENV_MODELS_DIR]).expanduser()))
    return out


def locate(name: str, params: dict | ModelSettings | None = None) -> Optional[Located]:
    """The checked folder of model ``name`` on this machine, without any network access, or None."""
    spec = get_spec(name)
    settings = params if isinstance(params, ModelSettings) else ModelSettings.from_params(params)
    if name in settings.paths:
        p = Path(settings.paths[name]).expanduser()
        return Located(spec, check_folder(spec, p), f"models.paths.{name}")
    for origin, root in search_order(settings):
        for cand in _dir_candidates(spec, root):
            if cand.is_dir():
                return Located(spec, check_folder(spec, cand), f"{origin} ({root})")
    cached = _hub_cached(spec)
    if cached is not None:
        try:
            return Located(spec, check_folder(spec, cached), "Hugging Face cache")
        except ModelError:
            return None  # partly cached (an interrupted download): fetch again
    return None


def missing_error(specs: ModelSpec | list[ModelSpec], settings: ModelSettings, reason: str) -> ModelError:
    """One ModelError for one or several missing models: each named with its size, the total, and the one
    ``meshrefine models download`` command (or, for a model without public weights, where to put its folder)."""
    specs = [specs] if isinstance(specs, ModelSpec) else list(specs)
    looked = [f"{o}: {r}" for o, r in search_order(settings)] + ["the Hugging Face cache"]
    spec = specs[0]
    if not spec.hub_id:
        return ModelError(
            f"model {spec.describe()} is not available: {reason}",
            f"{spec.note}. Put its folder at DIR/{spec.name} and pass --models-dir DIR (or set "
            f"{ENV_MODELS_DIR}=DIR or models.paths.{spec.name}); looked in: {'; '.join(looked)}",
        )
    names = " ".join(s.name for s in specs)
    total = size_text(sum(s.size_gb for s in specs))
    if len(specs) == 1:
        what = f"model {spec.describe()} is not available: {reason}"
        where = f"DIR/{spec.name}"
        copy = f"the {spec.hub_id} folder"
    else:
        what = (
            f"{len(specs)} models are not available ({reason}): "
            f"{'; '.join(s.describe() for s in specs)}; {total} in all"
        )
        where = "DIR/NAME for each"
        copy = f"the folders of {', '.join(s.hub_id for s in specs)}"
    return ModelError(
        what,
        f"where there is network, run `meshrefine models download {names}` ({total}; add "
        f"--models-dir DIR to put it in {where}); or copy {copy} to {where} and "
        f"pass --models-dir DIR or set {ENV_MODELS_DIR}=DIR. Looked in: {'; '.join(looked)}",
    )


def _cannot_download(spec: ModelSpec, settings: ModelSettings) -> str:
    """Why a model that is not found locally cannot be downloaded now ("" = it can)."""
    if not spec.hub_id:
        return "no folder configured and none is public"
    if _hub_offline():
        return "not found locally and the hub is offline (HF_HUB_OFFLINE is set)"
    if not settings.download:
        return "not found locally and downloads are off (models.download = false)"
    return ""


def resolve_all(
    names: list[str], params: dict | ModelSettings | None = None, log=lambda msg: None
) -> dict[str, Located]:
    """The folders of the models ``names`` (e.g. what one stage needs): found locally, else downloaded when
    allowed; when some can be neither, one ModelError naming every missing one (not just the first)."""
    settings = params if isinstance(params, ModelSettings) else ModelSettings.from_params(params)
    found = {n: locate(n, settings) for n in names}
    missing = [get_spec(n) for n, loc in found.items() if loc is None]
    blocked = [(s, why) for s in missing if (why := _cannot_download(s, settings))]
    private = [(s, why) for s, why in blocked if not s.hub_id]
    if private:
        raise missing_error(private[0][0], settings, private[0][1])
    if blocked:
        raise missing_error([s for s, _ in blocked], settings, blocked[0][1])
    for spec in missing:
        log(f"downloading {spec.describe()} into the Hugging Face cache")
        found[spec.name] = Located(spec, download(spec.name, settings=settings), "downloaded to the Hugging Face cache")
    return found


def resolve(name: str, params: dict | ModelSettings | None = None, log=lambda msg: None) -> Located:
    """The folder of model ``name``: found locally, else downloaded (when allowed), else a clear ModelError."""
    return resolve_all([name], params, log)[name]


# --------------------------------------------------------------------------- downloading
def download_patterns(spec: ModelSpec, repo_files: list[str]) -> list[str]:
    """The files of ``repo_files`` to fetch: the spec's small files plus one weights file per component."""
    import fnmatch

    chosen = [f for f in repo_files if any(fnmatch.fnmatch(f, p) for p in spec.download_patterns)]
    for comp in spec.components:
        if not comp.weights:
            continue
        prefix = f"{comp.folder}/" if comp.folder else ""
        for n in WEIGHT_NAMES:
            if prefix + n in repo_files:
                chosen.append(prefix + n)
                break
            if prefix + n + ".index.json" in repo_files:  # sharded: the index and its shards
                stem, ext = n.rsplit(".", 1)
                shard = re.compile(re.escape(prefix + stem) + r"-\d+-of-\d+\." + ext + "$")
                chosen += [prefix + n + ".index.json", *[f for f in repo_files if shard.match(f)]]
                break
    return sorted(set(chosen))


def download(name: str, models_dir: str | Path | None = None, settings: ModelSettings | None = None) -> Path:
    """Fetch model ``name`` from the hub into ``models_dir/<name>`` (or the hub cache); returns the checked folder."""
    spec = get_spec(name)
    settings = settings or ModelSettings(dir=str(models_dir) if models_dir else None)
    if not spec.hub_id:
        raise missing_error(spec, settings, "it has no public weights to download")
    from huggingface_hub import HfApi, snapshot_download

    try:
        files = HfApi().list_repo_files(spec.hub_id, revision=spec.revision)
        patterns = download_patterns(spec, files)
        local_dir = str(Path(models_dir) / spec.name) if models_dir else None
        path = Path(
            snapshot_download(spec.hub_id, revision=spec.revision, allow_patterns=patterns, local_dir=local_dir)
        )
    except Exception as e:  # network, auth, disk: all end the same way for the user
        raise missing_error(
            spec, settings, f"the download failed ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
        ) from e
    return check_folder(spec, path)


# --------------------------------------------------------------------------- CLI
