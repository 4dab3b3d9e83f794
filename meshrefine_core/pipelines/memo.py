"""Encoder results kept with a loaded pipeline, so a retry (a new seed, other settings) skips them.

A request's conditioning is often the same as the last one's: the same prompt and negative prompt
(single_view.py: two CLIP text-encoder passes, seconds on a CPU), the same single-view image and
coarse renders (multiview.py: the CLIP image embedding and the VAE latents of the condition and of
the guidance references). :class:`Memo` is a small LRU of such results; :func:`memo_of` finds a
pipeline's memo, stored as an attribute of the pipeline, so it is released with the pipeline when
the resident cache (job/cache.py) drops it. A key names the encoder's input (text, or a digest of
the input's bytes: :func:`digest`) and the module that encodes it (:func:`module_identity`: the
object, dtype and device), so a reloaded or moved model never reads another's results.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, TypeVar

import numpy as np
import torch

T = TypeVar("T")
ATTRIBUTE = "_meshrefine_memos"  # where a pipeline holds its memos (name → Memo)


@dataclass
class Memo:
    """Up to ``size`` results, least recently used dropped first; ``hits`` and ``misses`` count look-ups."""

    size: int = 8
    hits: int = 0
    misses: int = 0
    _items: "OrderedDict[tuple, Any]" = field(default_factory=OrderedDict)

    def get(self, key: tuple, compute: Callable[[], T]) -> T:
        """The result stored under ``key``, else ``compute()``'s (stored)."""
        if key in self._items:
            self._items.move_to_end(key)
            self.hits += 1
            return self._items[key]
        self.misses += 1
        value = compute()
        self._items[key] = value
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        self._items.clear()

    def __len__(self) -> int:
        return len(self._items)


def memo_of(pipe: Any, name: str, size: int = 8) -> Memo:
    """``pipe``'s memo ``name``, made on first use; it lives and dies with ``pipe``."""
    memos = getattr(pipe, ATTRIBUTE, None)
    if memos is None:
        memos = {}
        setattr(pipe, ATTRIBUTE, memos)
    if name not in memos:
        memos[name] = Memo(size)
    return memos[name]


def module_identity(module: torch.nn.Module) -> tuple:
    """Which model computes a result: the object, its dtype and its device (of its first parameter)."""
    p = next(module.parameters(), None)
    return (id(module), str(p.dtype) if p is not None else None, str(p.device) if p is not None else None)


def digest(*parts: Any) -> str:
    """A digest of arrays, tensors and PIL images (bytes, shape and dtype) and of plain values."""
    h = hashlib.blake2b(digest_size=16)
    for part in parts:
        if torch.is_tensor(part):
            t = part.detach().cpu().contiguous()
            h.update(f"tensor {tuple(t.shape)} {t.dtype}".encode())
            part = t.reshape(-1).view(torch.uint8).numpy().tobytes()
        elif hasattr(part, "tobytes") and hasattr(part, "mode") and hasattr(part, "size"):  # a PIL image
            h.update(f"pil {part.mode} {part.size}".encode())
            part = part.tobytes()
        if isinstance(part, np.ndarray):
            a = np.ascontiguousarray(part)
            h.update(f"array {a.shape} {a.dtype}".encode())
            h.update(a.tobytes())
        elif isinstance(part, bytes):
            h.update(part)
        else:
            h.update(repr(part).encode())
        h.update(b"|")
    return h.hexdigest()
