"""The core's Python dependencies: which, where, installing them, compiling the kernels, checking.

No bpy here. **Which**: pyproject.toml's ``[project] dependencies`` is the one list; build.py writes
it into the extension as ``requirements.txt`` and :func:`requirements` reads that file (or, in a
repository checkout, pyproject.toml itself). **Where**: ``pip install --target <deps>`` with
Blender's own Python, into a folder per Blender version and Python version that updating or
removing the extension leaves alone (addon/prefs.py: ``deps_dir``); the worker gets it on its
PYTHONPATH (Blender's own process never imports them). **How**: wheels only
(``--only-binary=:all:``: nothing is ever compiled from source), and a torch build chosen on
purpose (:func:`torch_choice`: exact version plus its CPU or CUDA local tag and index, never
whatever pip finds first). Then ``meshrefine warmup`` compiles the CPU kernels once
(meshrefine_core/cli/warmup.py), so the first Refine does not.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

_HERE = os.path.dirname(os.path.abspath(__file__))
#: The list build.py writes into the extension (one requirement per line).
REQUIREMENTS_FILE = "requirements.txt"
#: What a finished install records in its folder (what was installed, for which Python and flavour).
STAMP_FILE = "meshrefine-deps.json"

PYPI = "https://pypi.org/simple"
TORCH_INDEX = "https://download.pytorch.org/whl/"
#: The CUDA of PyPI's Linux torch 2.13 wheels (they pull cuda-toolkit 13.0: seen in a pip dry run),
#: and so the local tag of the matching Windows build on PyTorch's index.
CUDA_TAG = "cu130"

#: Modules the worker imports (import name → what to tell the user).
PROBE_MODULES = [
    "numpy",
    "torch",
    "trimesh",
    "scipy",
    "kornia",
    "numba",
    "xatlas",
    "PIL",
    "tqdm",
    "safetensors",
    "diffusers",
    "transformers",
    "accelerate",
    "peft",
    "huggingface_hub",
    "meshrefine_core",
]


# --------------------------------------------------------------------------- which
def parse_requirements(text: str) -> list[str]:
    """Requirement lines (comments and blank lines dropped)."""
    out = []
    for line in text.splitlines():
        line = line.split(" #", 1)[0].strip()
        if line and not line.startswith("#"):
            out.append(line)
    return out


def pyproject_requirements(path: str) -> list[str]:
    """``[project] dependencies`` of a pyproject.toml (the one source of the list)."""
    import tomllib

    with open(path, "rb") as f:
        return list(tomllib.load(f)["project"]["dependencies"])


def requirements(addon_dir: str = _HERE) -> list[str]:
    """The core's dependencies: the built extension's ``requirements.txt``, else the checkout's pyproject.toml."""
    bundled = os.path.join(addon_dir, REQUIREMENTS_FILE)
    if os.path.isfile(bundled):
        with open(bundled, encoding="utf-8") as f:
            return parse_requirements(f.read())
    checkout = os.path.join(os.path.dirname(addon_dir), "pyproject.toml")
    if os.path.isfile(checkout):
        return pyproject_requirements(checkout)
    raise FileNotFoundError(
        f"neither {bundled} nor {checkout} exists: the extension was not built with build.py; rebuild it"
    )


@dataclass(frozen=True)
class TorchChoice:
    """The torch requirement pip gets, and the index that has exactly that build ('' = PyPI)."""

    requirement: str
    index: str = ""
    what: str = ""


def torch_choice(requirement: str, flavour: str, platform: str = sys.platform) -> TorchChoice:
    """The exact torch build for ``flavour`` ("CPU" / "CUDA") on ``platform``.

    pyproject pins ``torch==X``; an index with several builds of X would otherwise give whichever
    pip ranks first (on Linux, PyPI's X is a CUDA build of several GB). So: Linux and Windows CPU →
    ``X+cpu`` from PyTorch's CPU index; Linux CUDA → PyPI's X (its CUDA build); Windows CUDA →
    ``X+cu130`` from PyTorch's index (PyPI's Windows X is CPU-only); macOS → PyPI's X (CPU and
    Metal; there is no CUDA build).
    """
    m = re.fullmatch(r"torch\s*==\s*([0-9][0-9a-z.]*)", requirement.strip())
    if not m:
        raise ValueError(f"the torch requirement {requirement!r} must pin one version (torch==X) in pyproject.toml")
    version = m.group(1)
    if flavour not in ("CPU", "CUDA"):
        raise ValueError(f"unknown PyTorch flavour {flavour!r}: CPU or CUDA")
    if platform == "darwin":
        if flavour == "CUDA":
            raise ValueError("there is no CUDA PyTorch for macOS: choose CPU (Apple GPUs are used through Metal)")
        return TorchChoice(f"torch=={version}", "", "PyPI's macOS build (CPU and Metal)")
    if flavour == "CPU":
        return TorchChoice(f"torch=={version}+cpu", TORCH_INDEX + "cpu", "the CPU build")
    if platform.startswith("linux"):
        return TorchChoice(f"torch=={version}", "", f"PyPI's Linux build (CUDA, {CUDA_TAG})")
    return TorchChoice(f"torch=={version}+{CUDA_TAG}", TORCH_INDEX + CUDA_TAG, f"the CUDA build ({CUDA_TAG})")


def pip_command(
    python: str,
    target: str,
    reqs: list[str] | None = None,
    flavour: str = "CPU",
    platform: str = sys.platform,
    extra_args: list[str] = (),
) -> list[str]:
    """``python -m pip install --target TARGET --only-binary=:all: ...`` with the torch build of ``flavour``."""
    wanted = list(requirements() if reqs is None else reqs)
    index = ""
    for i, r in enumerate(wanted):
        if re.match(r"torch\s*(==|$)", r.strip()):
            choice = torch_choice(r, flavour, platform)
            wanted[i], index = choice.requirement, choice.index
    cmd = [
        python,
        "-m",
        "pip",
        "install",
        "--upgrade",
        "--target",
        target,
        "--only-binary=:all:",  # never compile from source (no compiler, or 15 minutes of numpy)
        "--disable-pip-version-check",
        "--no-input",
        "--progress-bar",
        "off",
    ]
    if index:
        cmd += ["--index-url", index, "--extra-index-url", PYPI]
    return cmd + list(extra_args) + wanted


def warmup_command(python: str) -> list[str]:
    """Compile the CPU kernels once (meshrefine_core/cli/warmup.py), JSON lines on stdout."""
    return [python, "-u", "-m", "meshrefine_core.cli", "warmup", "--json"]


def write_stamp(target: str, reqs: list[str], flavour: str, python_version: str) -> None:
    """Record in ``target`` what was installed there (read by :func:`stamp_problem`)."""
    data = {
        "requirements": reqs,
        "flavour": flavour,
        "python": python_version,
        "installed": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    with open(os.path.join(target, STAMP_FILE), "w", encoding="utf-8") as f:
        json.dump(data, f, indent=1)


def stamp_problem(target: str, reqs: list[str], python_version: str) -> str:
    """What is stale about the install in ``target``: '' when it matches ``reqs`` and this Python, or
    when MeshRefine installed nothing there (the modules may come from elsewhere; the probe says)."""
    path = os.path.join(target, STAMP_FILE)
    if not os.path.isfile(path):
        return ""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return f"{path} is unreadable"
    if str(data.get("python", "")).split(".")[:2] != python_version.split(".")[:2]:
        return f"the dependencies in {target} were installed for Python {data.get('python')}"
    if sorted(data.get("requirements", [])) != sorted(reqs):
        return f"the dependencies in {target} were installed for another version of MeshRefine"
    return ""


# --------------------------------------------------------------------------- running
@dataclass
class StepResult:
    label: str
    ok: bool = False
    returncode: int | None = None
    installed: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    summary: str = ""


@dataclass
class InstallResult:
    """The outcome of a :class:`Task`: one :class:`StepResult` per step that ran."""

    steps: list[StepResult] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.steps) and all(s.ok for s in self.steps)

    @property
    def installed(self) -> list[str]:
        return [p for s in self.steps for p in s.installed]

    def report(self) -> str:
        parts = []
        for s in self.steps:
            if s.ok:
                parts.append(s.summary)
            else:
                why = "; ".join(s.errors[-3:]) or f"exit code {s.returncode}"
                parts.append(f"{s.label} failed: {why}")
        return "; ".join(p for p in parts if p)


def parse_pip_output(lines: list[str], returncode: int) -> StepResult:
    res = StepResult("installation", ok=returncode == 0, returncode=returncode)
    for ln in lines:
        m = re.match(r"\s*Successfully installed (.+)", ln)
        if m:
            res.installed += m.group(1).split()
        if ln.startswith("ERROR:") or "No matching distribution" in ln or "Could not find a version" in ln:
            res.errors.append(ln.replace("ERROR: ", "").strip())
    if res.ok:
        res.summary = "installed: " + (", ".join(res.installed) if res.installed else "everything was up to date")
    return res


def parse_warmup_output(lines: list[str], returncode: int) -> StepResult:
    """The last JSON line of ``meshrefine warmup --json``."""
    res = StepResult("compiling the CPU kernels", ok=returncode == 0, returncode=returncode)
    events = [warmup_event(ln) for ln in lines]
    events = [e for e in events if e]
    last = events[-1] if events else {}
    if last.get("type") == "done":
        cached = last.get("cached")
        res.summary = (
            f"CPU kernels ready ({last.get('compiled_now', 0)} compiled now, "
            f"{'?' if cached is None else cached} of {last.get('kernels')} cached, {last.get('seconds', 0):.0f} s)"
        )
    else:
        res.ok = False
        msg = last.get("message") if last.get("type") == "error" else ""
        res.errors.append(msg or (lines[-1] if lines else "no output"))
    return res


def warmup_event(line: str) -> dict:
    """A JSON event line of the warm-up, or {} for any other line."""
    line = line.strip()
    if not line.startswith("{"):
        return {}
    try:
        ev = json.loads(line)
    except ValueError:
        return {}
    return ev if isinstance(ev, dict) else {}


@dataclass
class Step:
    """One command of a :class:`Task`; ``before(env)`` runs in the task's thread first, ``then()``
    after it succeeded."""

    command: list[str]
    parse: Callable[[list[str], int], StepResult]
    env: dict | None = None
    then: Callable[[], None] | None = None
    before: Callable[[dict], None] | None = None


def pip_step(command: list[str], then: Callable[[], None] | None = None) -> Step:
    """A :func:`pip_command` as a step: pip bootstrapped first where Blender's Python lacks it."""
    return Step(command, parse_pip_output, then=then, before=lambda env: ensure_pip(command[0], env))


class Task:
    """Commands run one after the other (stopping at the first failure), on a thread or not;
    ``lines()`` gives their output so far, ``result`` is set once all have finished."""

    def __init__(self, steps: list[Step]):
        self.steps = steps
        self._lines: list[str] = []
        self._lock = threading.Lock()
        self.result: InstallResult | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def run(self) -> InstallResult:
        self._run()
        return self.result

    def _run(self) -> None:
        result = InstallResult()
        for step in self.steps:
            env = dict(os.environ if step.env is None else step.env, PYTHONNOUSERSITE="1", PIP_NO_INPUT="1")
            first = len(self._lines)
            try:
                if step.before is not None:
                    step.before(env)
                proc = subprocess.Popen(
                    step.command,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    text=True,
                    env=env,
                    encoding="utf-8",
                    errors="replace",
                )
            except OSError as e:
                result.steps.append(
                    StepResult(step.command[0], errors=[f"cannot run {step.command[0]}: {e.strerror or e}"])
                )
                break
            for line in proc.stdout:
                with self._lock:
                    self._lines.append(line.rstrip())
            rc = proc.wait()
            res = step.parse(self._lines[first:], rc)
            result.steps.append(res)
            if not res.ok:
                break
            if step.then is not None:
                step.then()
        result.lines = self.lines()
        self.result = result

    def lines(self) -> list[str]:
        with self._lock:
            return list(self._lines)

    def done(self) -> bool:
        return self.result is not None

    def last_line(self) -> str:
        """What to show as progress: the warm-up's message, else pip's last line."""
        with self._lock:
            for line in reversed(self._lines[-5:]):
                ev = warmup_event(line)
                if ev.get("type") == "progress":
                    return f"{ev['message']} ({ev['step'] + 1}/{ev['total']}; once per install, 1-2 min)"
            return self._lines[-1] if self._lines else ""


def ensure_pip(python: str, env: dict) -> None:
    """Blender's Python may ship without pip: bootstrap it with ensurepip."""
    ok = subprocess.run([python, "-m", "pip", "--version"], capture_output=True, env=env).returncode == 0
    if not ok:
        subprocess.run([python, "-m", "ensurepip", "--upgrade"], capture_output=True, env=env)


# --------------------------------------------------------------------------- checking
_PROBE = r"""
import importlib, json, sys
out = {"python": sys.version.split()[0], "executable": sys.executable, "modules": {}}
for name in %(mods)r:
    try:
        m = importlib.import_module(name)
        out["modules"][name] = {"ok": True, "version": str(getattr(m, "__version__", "")), "path": str(getattr(m, "__file__", ""))}
    except Exception as e:
        out["modules"][name] = {"ok": False, "error": f"{type(e).__name__}: {e}"[:300]}
try:
    if not out["modules"].get("torch", {}).get("ok"):
        raise ImportError
    import torch
    out["cuda"] = bool(torch.cuda.is_available())
    out["cuda_devices"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    out["mps"] = bool(getattr(torch.backends, "mps", None) and torch.backends.mps.is_available())
except Exception:
    pass
print("MESHREFINE_PROBE " + json.dumps(out))
"""


def probe(python: str, env: dict, timeout: float = 120.0) -> dict:
    """Import every module the worker needs with ``python`` and ``env``; returns what it found."""
    code = _PROBE % {"mods": PROBE_MODULES}
    try:
        cp = subprocess.run([python, "-c", code], capture_output=True, text=True, env=env, timeout=timeout)
    except FileNotFoundError:
        return {"error": f"the interpreter {python!r} does not exist"}
    except OSError as e:
        return {"error": f"cannot run {python!r}: {e.strerror or e}"}
    except subprocess.TimeoutExpired:
        return {"error": f"{python!r} did not answer within {timeout:.0f} s"}
    for line in cp.stdout.splitlines():
        if line.startswith("MESHREFINE_PROBE "):
            return json.loads(line[len("MESHREFINE_PROBE ") :])
    tail = (cp.stderr or cp.stdout).strip().splitlines()[-1:] or ["no output"]
    return {"error": f"{python!r} failed (exit code {cp.returncode}): {tail[0]}"}


def summarise_probe(found: dict, models_dir: str = "") -> list[tuple[bool, str]]:
    """Lines for the preferences: (ok, text)."""
    if "error" in found:
        return [(False, found["error"])]
    out = [(True, f"Python {found.get('python')} ({found.get('executable')})")]
    for name, info in found.get("modules", {}).items():
        if info.get("ok"):
            where = f" ({os.path.dirname(info.get('path', ''))})" if name == "meshrefine_core" else ""
            out.append((True, f"{name} {info.get('version', '')}".strip() + where))
        else:
            out.append((False, f"{name} missing ({info.get('error', '')})"))
    if "cuda" in found:
        gpus = ", ".join(found.get("cuda_devices", [])) or "none"
        out.append(
            (
                True,
                f"CUDA: {'yes' if found['cuda'] else 'no'} (GPUs: {gpus}); Metal: {'yes' if found.get('mps') else 'no'}",
            )
        )
    if models_dir:
        out.append(
            (
                os.path.isdir(models_dir),
                f"model folder {models_dir}" + ("" if os.path.isdir(models_dir) else " does not exist"),
            )
        )
    return out


def blender_python() -> str:
    return sys.executable


def python_tag(version=sys.version_info) -> str:
    """``py311``: the dependency folder of one Python version (compiled wheels are per version)."""
    return f"py{version[0]}{version[1]}"
