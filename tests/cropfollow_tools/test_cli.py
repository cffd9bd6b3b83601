"""The whole `cropfollow` command: every subcommand has help and a place in docs/cli.md, in
the section of its package; the packages' commands are assembled without importing their
heavy dependencies; the console script runs."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cropfollow_tools.cli import SHARED_GROUPS, _Groups, build_parser

ROOT = Path(__file__).resolve().parents[2]
# docs/cli.md's section for each top-level command: by package, then by purpose.
SECTION_OF = {
    "label": "Ground truthing",
    "gt": "Ground truthing",
    "camera": "Cameras",
    "sim": "Simulator",
    "agent": "Onboard agent",
    "dataset": "Training",
    "merge-datasets": "Training",
    "train": "Training",
    "evaluate": "Training",
    "study": "Training",
    "keys": "Model packages",
    "model": "Model packages",
    "server": "Fleet server",
    "bench": "Benchmarks",
}


def _leaf_commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from _leaf_commands(sub, (*prefix, name))


def _documented_sections(docs: str) -> dict[str, str]:
    """Each `### `cropfollow …`` heading's commands → the `## ` section it sits in."""
    section, found = "", {}
    for line in docs.splitlines():
        if line.startswith("## "):
            section = line[3:].strip()
        elif line.startswith("### "):
            for command in re.findall(r"`cropfollow ([^`]+)`", line):
                found[command] = section
    return found


def test_every_subcommand_has_help_and_is_documented_in_its_section() -> None:
    docs = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    sections = _documented_sections(docs)
    commands = list(_leaf_commands(build_parser()))
    assert len(commands) >= 40
    for path, sub in commands:
        name = " ".join(path)
        assert sub.description, f"`cropfollow {name}` has no description"
        assert f"cropfollow {name}" in docs, f"docs/cli.md lacks `cropfollow {name}`"
        assert path[0] in SECTION_OF, f"choose a docs/cli.md section for `cropfollow {path[0]}`"
        if not sub._subparsers:  # a leaf: it has its own heading, in its package's section
            assert sections.get(name) == SECTION_OF[path[0]], (
                f"docs/cli.md files `cropfollow {name}` under {sections.get(name)!r}, "
                f"not {SECTION_OF[path[0]]!r}"
            )


def test_the_section_check_catches_a_misfiled_command() -> None:
    docs = "## Training\n\n### `cropfollow sim run`\n\n## Simulator\n\n### `cropfollow sim eval`\n"
    sections = _documented_sections(docs)
    assert sections["sim run"] != SECTION_OF["sim"]
    assert sections["sim eval"] == SECTION_OF["sim"]


def test_shared_groups_hold_every_package_s_actions() -> None:
    parser = build_parser()
    leaves = {" ".join(path) for path, _ in _leaf_commands(parser)}
    # `model`: training exports and packs, the robot verifies and inspects
    assert {"model export", "model pack", "model verify", "model info"} <= leaves
    # `sim`: the simulator's commands and the top layer's fleet demo
    assert {"sim run", "sim eval", "sim robot", "sim fleet-demo"} <= leaves
    groups = _Groups(argparse.ArgumentParser().add_subparsers())
    assert set(groups) == set(SHARED_GROUPS) and groups["model"] is groups["model"]
    with pytest.raises(KeyError, match="not a shared command group"):
        groups["weather"]


def test_building_the_parser_imports_no_heavy_dependency() -> None:
    # argparse only at import time: help must not wait for torch, FastAPI or the renderer.
    code = (
        "import sys\n"
        "from cropfollow_tools.cli import build_parser\n"
        "build_parser()\n"
        "heavy = {'torch', 'fastapi', 'uvicorn', 'cv2', 'onnxruntime', 'cvxpy', 'scipy',\n"
        "         'numpy', 'pydantic', 'sqlite_utils', 'websockets', 'filterpy', 'matplotlib'}\n"
        "print(sorted(heavy & set(sys.modules)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


def test_console_script_runs_help() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "cropfollow_tools.cli", "label", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "ANNOTATIONS.jsonl" in out.stdout
