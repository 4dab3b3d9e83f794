"""The one parameter idiom: dataclasses whose fields say their type and allowed range.

Every stage's parameters (``job.json["params"][stage]``) and the job's top-level parameters are
a :class:`Params` dataclass, built from its job.json section with ``Cls.from_params(section,
globals)`` (nested sections, e.g. ``texture.uv``, are Params fields built the same way). Building
one checks every field before any work starts:

- unknown keys are an error (a typo must never pass silently);
- each value has its annotated type (an integer is not a float, a string or a bool; a float is
  finite), and lists become the annotated tuples;
- numbers lie in the field's :func:`bounded` range, names in its :func:`choice` list;
- then the class's own :meth:`Params.validate` checks what depends on several fields.

Every failure is an :class:`~meshrefine_core.job.errors.InputError` that names the key, the value and
what is allowed, so ``--set refine.iters=abc`` says how to write it instead of raising a traceback
deep in a stage.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Iterable

from .errors import InputError


def field_names(cls) -> set[str]:
    return {f.name for f in fields(cls)}


def reject_unknown(keys: Iterable[str], known: set[str], what: str) -> None:
    """Raise :class:`InputError` naming the keys of ``keys`` not in ``known`` (``what``: e.g. "refine")."""
    unknown = sorted(set(keys) - known)
    if unknown:
        raise InputError(f"unknown {what} parameter(s): {', '.join(unknown)}", f"known: {', '.join(sorted(known))}")


def nest_flat(params: dict, name: str, cls) -> dict:
    """``params`` with the keys that are fields of the nested Params ``cls`` moved into ``params[name]``
    (given flat, ``refine.lr``, they win over the same key given nested, ``refine.optimizer.lr``)."""
    params = dict(params)
    flat = {k: params.pop(k) for k in list(params) if k in field_names(cls)}
    nested = params.get(name) or {}
    params[name] = {**nested, **flat} if isinstance(nested, dict) else nested
    return params


# --------------------------------------------------------------------------- field declarations
@dataclass(frozen=True)
class Range:
    """A closed or half-open interval; ``None`` ends are unbounded."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, x: float) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def __str__(self) -> str:
        if self.hi is None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}" if self.lo is not None else "any"
        if self.lo is None:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}"
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"


def bounded(
    default: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    help: str = "",
) -> Any:
    """A numeric field (or a tuple of numbers, each checked) allowed only in [lo, hi] (ends open on request)."""
    return field(default=default, metadata={"range": Range(lo, hi, lo_open, hi_open), "help": help})


def choice(default: str, options: Iterable[str], help: str = "") -> Any:
    """A string field allowed only to be one of ``options``."""
    return field(default=default, metadata={"choices": tuple(options), "help": help})


# --------------------------------------------------------------------------- checking
def _kind(tp: Any) -> str:
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if tp is dict or typing.get_origin(tp) is dict or (isinstance(tp, type) and issubclass(tp, Params)):
        return "an object ({...})"
    if typing.get_origin(tp) is tuple:
        return "a list"
    return getattr(tp, "__name__", str(tp))


def _allowed(tp: Any, meta: typing.Mapping) -> str:
    """What a value of this field may be, in words (for error messages)."""
    args = typing.get_args(tp)
    optional = _is_optional(tp)
    if optional:
        tp = next(a for a in args if a is not type(None))
    words = _kind(tp)
    if typing.get_origin(tp) is tuple:
        targs = typing.get_args(tp)
        n = "" if len(targs) == 2 and targs[1] is Ellipsis else f"{len(targs)} "
        words = f"a list of {n}{_kind(targs[0]).removeprefix('a ').removeprefix('an ')}s"
    if "range" in meta:
        words += f" in {meta['range']}"
    if "choices" in meta:
        words = "one of " + ", ".join(meta["choices"])
    return words + (" or null" if optional else "")


def _is_optional(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp)


def _scalar(value: Any, tp: Any) -> Any:
    """``value`` as type ``tp``, or raise ValueError (the caller words the message)."""
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if math.isfinite(value):
                return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is dict or typing.get_origin(tp) is dict:
        if isinstance(value, dict):
            return value
    else:
        return value  # a type this idiom does not check
    raise ValueError


def _coerce(value: Any, tp: Any, meta: typing.Mapping, key: str) -> Any:
    """Check one field's value against its annotation and metadata; return it normalised."""

    def bad(why: str = "") -> InputError:
        note = f" ({meta['help']})" if meta.get("help") else ""
        return InputError(
            f"{key} = {value!r} is {why or 'not ' + _allowed(tp, meta)}", f"{key} must be {_allowed(tp, meta)}{note}"
        )

    inner = tp
    if _is_optional(tp):
        if value is None:
            return None
        inner = next(a for a in typing.get_args(tp) if a is not type(None))
    if isinstance(inner, type) and issubclass(inner, Params):
        if isinstance(value, inner):
            return value
        if not isinstance(value, dict):
            raise bad()
        return inner.from_params(value)
    rng = meta.get("range")
    if typing.get_origin(inner) is tuple:
        targs = typing.get_args(inner)
        if not isinstance(value, (list, tuple)):
            raise bad()
        n = None if len(targs) == 2 and targs[1] is Ellipsis else len(targs)
        if n is not None and len(value) != n:
            raise bad(f"a list of {len(value)} values, not {n}")
        elem = [targs[0] if n is None else targs[i] for i in range(len(value))]
        try:
            out = tuple(_scalar(v, t) for v, t in zip(value, elem))
        except ValueError:
            raise bad() from None
        if rng is not None and not all(v in rng for v in out):
            raise bad(f"outside {rng} (each value)")
        return out
    try:
        out = _scalar(value, inner)
    except ValueError:
        if inner is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            raise bad("not a finite number") from None
        raise bad() from None
    if rng is not None and out not in rng:
        raise bad(f"outside {rng}")
    if "choices" in meta and out not in meta["choices"]:
        raise bad("unknown")
    return out


class Params:
    """Base of every parameter dataclass (subclasses are ``@dataclass``; see the module docstring).

    ``SECTION`` is where the parameters live in job.json (for messages: ``refine.iters``);
    ``GLOBALS`` names top-level job parameters (prompt, seed, ...) that fill fields of the same
    name unless the section sets them itself.
    """

    SECTION: ClassVar[str] = ""
    GLOBALS: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        prefix = f"{self.SECTION}." if self.SECTION else ""
        for f in fields(self):
            value = _coerce(getattr(self, f.name), hints[f.name], f.metadata, prefix + f.name)
            object.__setattr__(self, f.name, value)  # frozen subclasses too
        self.validate()

    def validate(self) -> None:
        """Checks that involve several fields; raise :class:`InputError`. Single fields are checked already."""

    @classmethod
    def from_params(cls, params: dict | None = None, globals_: dict | None = None):
        """Build from a job.json section (unknown keys are an error), filling :attr:`GLOBALS` from ``globals_``."""
        section = cls.SECTION
        if params is not None and not isinstance(params, dict):
            raise InputError(
                f"parameters {section or '(top level)'} = {params!r} are not an object",
                f'write them as {{"key": value, ...}}; known keys: {", ".join(sorted(field_names(cls)))}',
            )
        g = globals_ or {}
        p = {k: g[k] for k in cls.GLOBALS if g.get(k) is not None}
        p.update(params or {})
        reject_unknown(p, field_names(cls), section or "job")
        return cls(**p)

    def to_dict(self) -> dict:
        """JSON-ready (tuples as lists)."""
        return _jsonable(dataclasses.asdict(self))


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


# --------------------------------------------------------------------------- the job's top level
@dataclass
class JobGlobals(Params):
    """Top-level job parameters (``job.json["params"]`` beside the per-stage sections)."""

    prompt: str = ""
    negative_prompt: str = ""
    seed: int = bounded(0, 0, 2**63 - 1)
    device: str = "auto"
    start_azimuth_deg: float = bounded(0.0, -360, 360, help="the start view's azimuth; 0 = front, camera on -Y")
    #: where models come from: {"dir": FOLDER} and/or per-model {"NAME": hub id or folder}; how they are
    #: loaded (models/loading.py) and kept (``keep_gb``: :class:`ModelCacheParams`)
    models: dict = field(default_factory=dict)

    def validate(self) -> None:
        ModelCacheParams.of(self.models)


@dataclass
class ModelCacheParams(Params):
    """The ``models`` keys of the resident cache (job/cache.py); the block's other keys belong to
    models/registry.py and models/loading.py."""

    SECTION: ClassVar[str] = "models"

    keep_gb: float | None = bounded(
        None, 0, 4096, help="GB of loaded models kept between stages and requests; 0 = none; null = the worker's"
    )

    @classmethod
    def of(cls, models: dict | None) -> "ModelCacheParams":
        """This class's keys of a ``models`` block (the others are left to their owners)."""
        return cls.from_params({k: v for k, v in (models or {}).items() if k in field_names(cls)})


# --------------------------------------------------------------------------- --set
def parse_overrides(items: list[str]) -> dict:
    """``["refine.iters=200", "prompt=\"a mouse\""]`` → nested dict (values parsed as JSON when possible)."""
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise InputError(f"bad --set {item!r}", "write it as STAGE.KEY=VALUE, e.g. refine.iters=200")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        parts = key.split(".")
        if not all(parts):
            raise InputError(
                f"bad --set {item!r}: empty name in {key!r}", "write it as STAGE.KEY=VALUE, e.g. refine.iters=200"
            )
        d = out
        for part in parts[:-1]:
            d = d.setdefault(part, {})
            if not isinstance(d, dict):
                raise InputError(f"--set {item!r} conflicts with an earlier --set of {part!r}", "set each key once")
        d[parts[-1]] = value
    return out
