"""DESIGN.md's layering rules, checked by reading every module's imports."""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cropfollow", "robot_agent", "sim", "training", "app", "migrations")

# Which project packages each package may import (DESIGN.md, "Layout and layering").
ALLOWED_PROJECT = {
    "cropfollow": set(),
    "robot_agent": {"cropfollow"},
    "sim": {"cropfollow", "robot_agent"},
    "training": {"cropfollow"},
    "app": {"cropfollow", "migrations"},  # the server applies its schema at start-up
    "migrations": set(),  # schema changes: sqlite-utils only
}
# Third-party packages that only one package may import.
OWNED_BY = {"torch": "training", "fastapi": "app", "starlette": "app", "uvicorn": "app"}
# The domain package stays light: the standard library, numpy and pydantic, and
# cryptography for model-package signatures (DESIGN.md names numpy + pydantic only, but the
# robot and the server must both verify Ed25519 signatures, and hand-written curve
# arithmetic would be a security liability).
DOMAIN_THIRD_PARTY = {"numpy", "pydantic", "pydantic_core", "typing_extensions", "cryptography"}
# cropfollow/cli.py may import anything, but only inside functions (lazily).
LAZY_MODULES = {"cropfollow/cli.py"}


@dataclass(frozen=True)
class Import:
    module: str  # top-level name, e.g. "numpy"
    line: int
    in_function: bool


def imports_of(source: str) -> list[Import]:
    """Absolute imports in ``source``, noting which sit inside a function body."""
    found: list[Import] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                for alias in child.names:
                    found.append(Import(alias.name.split(".")[0], child.lineno, in_function))
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                found.append(Import(child.module.split(".")[0], child.lineno, in_function))
            visit(child, inside)

    visit(ast.parse(source), False)
    return found


def violations(package: str, relpath: str, source: str) -> list[str]:
    """Every way the module at ``relpath`` (inside ``package``) breaks the layering rules."""
    problems = []
    for imp in imports_of(source):
        where = f"{relpath}:{imp.line} imports {imp.module}"
        lazy_ok = relpath in LAZY_MODULES and imp.in_function
        if imp.module in PACKAGES:
            if imp.module != package and imp.module not in ALLOWED_PROJECT[package] and not lazy_ok:
                problems.append(
                    f"{where}: {package} may import only {ALLOWED_PROJECT[package] or 'no project package'}"
                )
            continue
        owner = OWNED_BY.get(imp.module)
        if owner is not None and owner != package:
            problems.append(f"{where}: only {owner} may import {imp.module}")
        if (
            package == "cropfollow"
            and not lazy_ok
            and imp.module not in sys.stdlib_module_names
            and imp.module not in DOMAIN_THIRD_PARTY
        ):
            problems.append(
                f"{where}: cropfollow uses only the standard library, numpy and pydantic"
            )
    return problems


def project_modules() -> list[tuple[str, str, str]]:
    modules = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            modules.append((package, rel, path.read_text(encoding="utf-8")))
    return modules


def test_every_package_exists_and_is_checked() -> None:
    names = {package for package, _, _ in project_modules()}
    assert names == set(PACKAGES)


def test_project_follows_layering_rules() -> None:
    problems = [p for args in project_modules() for p in violations(*args)]
    assert problems == [], "\n".join(problems)


def test_checker_catches_each_kind_of_violation() -> None:
    # The rules above must be able to fail: feed them modules that break each one.
    assert violations("cropfollow", "cropfollow/x.py", "import sim\n")
    assert violations("cropfollow", "cropfollow/x.py", "import cv2\n")
    assert violations("cropfollow", "cropfollow/x.py", "def f():\n    import robot_agent\n")
    assert violations("robot_agent", "robot_agent/x.py", "from sim.field import Field\n")
    assert violations("robot_agent", "robot_agent/x.py", "import torch.nn as nn\n")
    assert violations("robot_agent", "robot_agent/x.py", "import fastapi\n")
    assert violations("app", "app/x.py", "import robot_agent.agent\n")
    assert violations("app", "app/x.py", "import torch\n")
    assert violations("sim", "sim/x.py", "from training import model\n")
    assert violations("training", "training/x.py", "import app\n")
    assert violations("migrations", "migrations/x.py", "from app.db import now_utc\n")
    # ... and let through what is allowed.
    assert not violations("cropfollow", "cropfollow/cli.py", "def f():\n    import sim\n")
    assert violations("cropfollow", "cropfollow/cli.py", "import sim\n")
    assert not violations("sim", "sim/x.py", "import robot_agent\nimport cropfollow\nimport cv2\n")
    assert not violations(
        "training", "training/x.py", "import torch\nfrom cropfollow import rows\n"
    )
    assert not violations("cropfollow", "cropfollow/x.py", "import numpy as np\nimport json\n")
    assert not violations("app", "app/x.py", "from . import db\nfrom fastapi import APIRouter\n")
