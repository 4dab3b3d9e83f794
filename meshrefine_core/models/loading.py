"""Loading models onto a device: dtype, memory options, checked ``from_pretrained``.

Device and dtype are automatic (CUDA → float16, MPS → float16, CPU → float32) and overridable
through the job's ``models`` parameters; the memory options for small GPUs (attention slicing,
model CPU offload, VAE tiling/slicing) are parameters too, off by default:

    models: {dtype: "auto"|"float16"|"bfloat16"|"float32",
             attention_slicing: false, cpu_offload: false, vae_tiling: false, vae_slicing: false}

:func:`load_pretrained` wraps ``from_pretrained`` so that a checkpoint that does not fit its
config (a wrong or truncated file), or a pickled ``.bin`` that is not plain tensors, becomes a
:class:`ModelError` naming the file. :func:`cached` keeps loaded models in the process's resident cache (job/cache.py).
"""

from __future__ import annotations

import gc
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, TypeVar

import torch

from ..job.cache import RESIDENT
from ..job.errors import ModelError
from .registry import weight_file

T = TypeVar("T")

DTYPES = {
    "float16": torch.float16,
    "fp16": torch.float16,
    "half": torch.float16,
    "bfloat16": torch.bfloat16,
    "bf16": torch.bfloat16,
    "float32": torch.float32,
    "fp32": torch.float32,
}


@dataclass
class LoadOptions:
    """How models are placed: dtype and the memory options (docs/models.md)."""

    dtype: str = "auto"
    attention_slicing: bool | str = False  # True / "auto" / "max" → pipe.enable_attention_slicing(...)
    cpu_offload: bool = False  # accelerate's model CPU offload (CUDA): one sub-model on the GPU at a time
    vae_tiling: bool = False  # decode large images tile by tile
    vae_slicing: bool = False  # decode a batch one image at a time

    @classmethod
    def from_params(cls, models_params: dict | None) -> "LoadOptions":
        p = dict(models_params or {})
        return cls(
            dtype=str(p.get("dtype", "auto")),
            attention_slicing=p.get("attention_slicing", False),
            cpu_offload=bool(p.get("cpu_offload", False)),
            vae_tiling=bool(p.get("vae_tiling", False)),
            vae_slicing=bool(p.get("vae_slicing", False)),
        )

    def to_dict(self) -> dict:
        return dict(
            dtype=self.dtype,
            attention_slicing=self.attention_slicing,
            cpu_offload=self.cpu_offload,
            vae_tiling=self.vae_tiling,
            vae_slicing=self.vae_slicing,
        )


# --------------------------------------------------------------------------- the process cache
def cached(slot: str, key: tuple, build: Callable[[], T]) -> T:
    """What ``build()`` made for ``slot`` (e.g. "single", "multiview", "sam") when it was last
    asked with the same ``key`` (paths, device, dtype, options), else ``build()``'s new result.

    The process's resident cache (job/cache.py: one entry per slot, a new key drops the slot's old
    models before building; least recently used models are released beyond ``models.keep_gb``),
    each entry sized by :func:`model_bytes` and released with :func:`free_device_memory`.
    """
    return RESIDENT.get(slot, key, build, measure=model_bytes, release=free_device_memory)


def clear_cache() -> None:
    """Forget every loaded model (the next request loads from disk again)."""
    RESIDENT.clear()


def model_bytes(obj: Any) -> int:
    """Bytes of the parameters and buffers of every torch module ``obj`` holds: itself, a diffusers
    pipeline's components, or the attributes of a wrapper (pipelines/masks.py's segmenter);
    a tensor shared by two modules counts once."""
    seen: set[int] = set()
    total = 0
    for module in _modules_of(obj):
        for t in (*module.parameters(), *module.buffers()):
            if id(t) not in seen:
                seen.add(id(t))
                total += t.numel() * t.element_size()
    return total


def _modules_of(obj: Any) -> list[torch.nn.Module]:
    if isinstance(obj, torch.nn.Module):
        return [obj]
    parts = getattr(obj, "components", None)  # a diffusers pipeline
    if not isinstance(parts, dict):
        parts = vars(obj) if hasattr(obj, "__dict__") else {}
    return [m for m in parts.values() if isinstance(m, torch.nn.Module)]


def free_device_memory() -> None:
    """After models are released: collect them now and return CUDA's cached blocks to the driver."""
    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def auto_dtype(device: str | torch.device) -> torch.dtype:
    """float16 on CUDA and MPS, float32 on CPU (half precision is slow or unsupported there)."""
    kind = torch.device(device).type
    return torch.float16 if kind in ("cuda", "mps") else torch.float32


def resolve_dtype(opts: LoadOptions, device: str | torch.device) -> torch.dtype:
    """The dtype to load in: ``opts.dtype`` or the device's automatic one; a bad name is a ModelError."""
    name = (opts.dtype or "auto").lower()
    if name == "auto":
        return auto_dtype(device)
    if name not in DTYPES:
        raise ModelError(f"unknown dtype {opts.dtype!r}", "use models.dtype = auto, float16, bfloat16 or float32")
    return DTYPES[name]


def make_generator(seed: int) -> torch.Generator:
    """A CPU generator: the same seed gives the same initial noise on every device."""
    return torch.Generator(device="cpu").manual_seed(int(seed))


def place_pipeline(pipe, opts: LoadOptions, device: str) -> Any:
    """Move a diffusers pipeline to ``device`` and apply the memory options; returns ``pipe``."""
    if opts.cpu_offload and torch.device(device).type == "cuda":
        pipe.enable_model_cpu_offload(device=device)
    else:
        pipe.to(device)
    if opts.attention_slicing:
        pipe.enable_attention_slicing("max" if opts.attention_slicing == "max" else "auto")
    vae = getattr(pipe, "vae", None)
    if vae is not None:
        if opts.vae_tiling:
            vae.enable_tiling()
        if opts.vae_slicing:
            vae.enable_slicing()
    return pipe


def refused_pickle_error(model: str, path, error: BaseException) -> ModelError:
    """The :class:`ModelError` for a pickled ``.bin`` that ``torch.load(weights_only=True)`` refused:
    it asks to build objects other than tensors (loading it would run code) or it is damaged."""
    first = str(error).strip().splitlines()[0][:200] if str(error).strip() else type(error).__name__
    return ModelError(
        f"model '{model}': {path} is a pickled weights file that does not hold plain tensors "
        f"(it would run code when loaded, or it is damaged), so it was not loaded: {first}",
        f"get the model again from its official source (`meshrefine models download {model}`), "
        "or convert the weights to safetensors where you trust them; never load such a file "
        "with weights_only=False",
    )


def pickle_refusal(error: BaseException) -> pickle.UnpicklingError | None:
    """The ``pickle.UnpicklingError`` behind ``error`` (itself, or in its cause/context chain), or None.

    diffusers re-raises torch.load's refusal as a plain OSError; the chain still holds it.
    """
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, pickle.UnpicklingError):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def _transformers_dtype_kwargs(cls, kwargs: dict) -> dict:
    """``kwargs`` for ``cls.from_pretrained``: transformers 5 names ``torch_dtype`` ``dtype`` (the old name
    is deprecated there)."""
    import transformers

    if (
        isinstance(cls, type)
        and issubclass(cls, transformers.PreTrainedModel)
        and "torch_dtype" in kwargs
        and int(transformers.__version__.split(".")[0]) >= 5
    ):
        kwargs = dict(kwargs)
        kwargs["dtype"] = kwargs.pop("torch_dtype")
    return kwargs


def _is_weighted(cls) -> bool:
    """Whether ``cls`` is a model class whose ``from_pretrained`` can report its loading (weights)."""
    from diffusers import ModelMixin
    from transformers import PreTrainedModel

    return isinstance(cls, type) and issubclass(cls, (ModelMixin, PreTrainedModel))


def load_pretrained(cls, folder: str | Path, model: str, subfolder: str | None = None, **kwargs) -> Any:
    """``cls.from_pretrained(folder, subfolder=...)``, refusing a checkpoint that does not fit.

    diffusers and transformers only *warn* when weights are missing (and fill them with random
    values); here missing, mis-shaped or unexpected weights, and load failures, are a
    :class:`ModelError` naming the file, as :func:`.wonder3d_checkpoint.load_checked` does. An
    unexpected weight means the file was made for another model than its config describes (the
    Wonder3D UNet of tests/test_wonder3d_unet.py with ``cd_attention_last`` weights but not in its
    config would silently run without them); the extras both libraries know to be harmless
    (``_keys_to_ignore_on_load_unexpected``, old ``position_ids`` buffers, renamed legacy attention
    keys) are removed from their loading report before it gets here.
    """
    folder = Path(folder)
    sub = folder / subfolder if subfolder else folder
    if subfolder:
        kwargs["subfolder"] = subfolder
    weighted = _is_weighted(cls)
    kwargs = _transformers_dtype_kwargs(cls, kwargs)
    bad = (weight_file(sub) if weighted else None) or sub / "config.json"
    hint = (
        f"the checkpoint does not match its config or is damaged; delete {sub} and get the model again "
        f"(`meshrefine models download {model}`), or point to the right folder"
    )
    try:
        out = cls.from_pretrained(str(folder), **({"output_loading_info": True} if weighted else {}), **kwargs)
    except (pickle.UnpicklingError, OSError, ValueError, RuntimeError, KeyError, TypeError, AttributeError) as e:
        if pickle_refusal(e) is not None:  # torch.load(weights_only=True) refused a .bin
            raise refused_pickle_error(model, bad, pickle_refusal(e)) from e
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise ModelError(f"model '{model}': cannot load {cls.__name__} from {bad}: {first}", hint) from e
    if not weighted:
        return out
    obj, info = out
    missing, mismatched = sorted(info.get("missing_keys") or []), list(info.get("mismatched_keys") or [])
    unexpected = sorted(info.get("unexpected_keys") or [])
    if missing or mismatched or unexpected or info.get("error_msgs"):
        what = (
            _some(missing, "missing weight(s)")
            if missing
            else f"mis-shaped weights {mismatched[:3]}"
            if mismatched
            else _some(unexpected, "unexpected weight(s) the model has no place for")
            if unexpected
            else "; ".join(info["error_msgs"])[:300]
        )
        raise ModelError(f"model '{model}': {bad} does not fit {sub / 'config.json'}: {what}", hint)
    return obj


def _some(keys: list[str], what: str) -> str:
    return f"{len(keys)} {what} ({', '.join(keys[:3])}{' ...' if len(keys) > 3 else ''})"
