"""The results table of scripts/test_blender_versions.sh: JUnit XML of each leg → Markdown (stdlib only).

    python scripts/blender_versions_table.py RESULTS_DIR KEY...

reads ``RESULTS_DIR/<key>.xml`` (pytest's ``--junitxml``) and ``<key>.json`` (bpy and Python
versions, set-up time, pytest's exit status) for each key (4.2, 4.5, 5.0, 5.2) and prints one row per
key, then the failed tests with the first line of their message.

A column is a list of patterns matched against test ids (``tests/test_x.py::test_name[param]``) as
substrings (``*`` matches anything in between). A cell is ✓ when every matching test that ran passed,
✗ n when n of them failed, – when none ran (none matched, or all were skipped).
"""

from __future__ import annotations

import fnmatch
import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

#: column → test-id patterns (substrings; ``*`` for anything in between). Edit here.
COLUMNS: list[tuple[str, list[str]]] = [
    (
        "installs",
        ["test_addon_install.py::test_zip_layout", "test_addon_install.py::test_install_enable_register_disable"],
    ),
    ("registers", ["test_addon_install.py::test_install_enable_register_disable"]),
    ("render", ["test_addon_render.py::"]),
    ("refine", ["test_addon_operators.py::test_refine_chain_result_undo"]),
    # the Texture step runs at the end of the refine-chain test; tests named *texture* count as well
    ("texture", ["test_addon_operators.py::*texture", "test_addon_operators.py::test_refine_chain_result_undo"]),
    ("reference-object refine", ["test_addon_reference.py::"]),
    ("uninstall/exit clean", ["test_addon_install.py::test_update_and_uninstall"]),
]

NAMES = {"4.2": "4.2 LTS", "4.5": "4.5 LTS", "5.0": "5.0", "5.2": "5.2"}


def test_id(classname: str, name: str) -> str:
    """pytest's node id from JUnit's classname (``tests.test_x`` or ``tests.test_x.TestY``) and name."""
    parts = classname.split(".")
    n = next((i for i, p in enumerate(parts) if p[:1].isupper()), len(parts))
    return "/".join(parts[:n]) + ".py::" + "::".join(parts[n:] + [name])


def read_cases(xml_path: Path) -> tuple[dict[str, str], dict[str, str], float]:
    """{test id: passed | failed | skipped}, {failed test id: first line of its message}, pytest's seconds."""
    root = ET.parse(xml_path).getroot()
    suites = [root] if root.tag == "testsuite" else root.findall("testsuite")
    cases: dict[str, str] = {}
    messages: dict[str, str] = {}
    seconds = 0.0
    for suite in suites:
        seconds += float(suite.get("time", 0) or 0)
        for case in suite.iter("testcase"):
            tid = test_id(case.get("classname", ""), case.get("name", ""))
            bad = case.find("failure")
            if bad is None:
                bad = case.find("error")
            if bad is not None:
                # a teardown error after a pass is reported as a second testcase with the same id
                cases[tid] = "failed"
                text = (bad.get("message") or bad.text or "").strip()
                messages[tid] = text.splitlines()[0] if text else ""
            elif case.find("skipped") is not None:
                cases.setdefault(tid, "skipped")
            else:
                cases.setdefault(tid, "passed")
    return cases, messages, seconds


def matches(tid: str, patterns: list[str]) -> bool:
    return any(fnmatch.fnmatchcase(tid, f"*{p}*") for p in patterns)


def cell(cases: dict[str, str], patterns: list[str]) -> str:
    ran = [s for t, s in cases.items() if matches(t, patterns) and s != "skipped"]
    if not ran:
        return "–"
    failed = ran.count("failed")
    return "✓" if failed == 0 else f"✗ {failed}"


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    results = Path(argv[0])
    header = (
        ["Blender", "bpy", "Python"] + [c for c, _ in COLUMNS] + ["passed", "failed", "skipped", "tests s", "set-up s"]
    )
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    failures: list[str] = []
    for key in argv[1:]:
        meta_path, xml_path = results / f"{key}.json", results / f"{key}.xml"
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        row = [NAMES.get(key, key), meta.get("bpy", "?"), meta.get("python", "?")]
        if not xml_path.is_file():
            why = "venv set-up failed" if meta.get("setup_failed") else "no results (pytest did not write its XML)"
            lines.append("| " + " | ".join(row + [why] + [""] * (len(header) - len(row) - 1)) + " |")
            continue
        cases, messages, seconds = read_cases(xml_path)
        failures += [f"- {NAMES.get(key, key)}: `{tid}`: {msg}" for tid, msg in messages.items()]
        counts = [sum(1 for s in cases.values() if s == k) for k in ("passed", "failed", "skipped")]
        row += [cell(cases, pats) for _, pats in COLUMNS]
        row += [str(c) for c in counts] + [f"{seconds:.0f}", str(meta.get("setup_seconds", "?"))]
        lines.append("| " + " | ".join(row) + " |")
    print("\n".join(lines))
    if failures:
        print("\nFailed:\n" + "\n".join(failures))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
