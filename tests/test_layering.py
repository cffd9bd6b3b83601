"""DESIGN.md's layering rules, checked by reading every module's imports (relative ones
resolved to their package) and, for the robot, its string literals."""

from __future__ import annotations

import ast
import re
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP_LAYER = "cropfollow_tools"
PACKAGES = ("cropfollow", "robot_agent", "sim", "training", "app", "migrations", TOP_LAYER)
RUNTIME_PACKAGES = tuple(p for p in PACKAGES if p != TOP_LAYER)

# Which project packages each package may import (DESIGN.md, "Layout and layering").
ALLOWED_PROJECT = {
    "cropfollow": set(),
    "robot_agent": {"cropfollow"},
    "sim": {"cropfollow", "robot_agent"},
    "training": {"cropfollow"},
    "app": {"cropfollow", "migrations"},  # the server applies its schema at start-up
    "migrations": set(),  # schema changes: sqlite-utils only
    TOP_LAYER: set(RUNTIME_PACKAGES),  # the command, benchmarks and demos; nothing imports it
}
# Third-party packages that only one runtime package may import (and the top layer, which
# sits above them all: `bench train` times torch, the server launcher reads app's settings).
OWNED_BY = {"torch": "training", "fastapi": "app", "starlette": "app", "uvicorn": "app"}
# The domain package stays light: the standard library, numpy and pydantic, and
# cryptography for model-package signatures (DESIGN.md names numpy + pydantic only, but the
# robot and the server must both verify Ed25519 signatures, and hand-written curve
# arithmetic would be a security liability).
DOMAIN_THIRD_PARTY = {"numpy", "pydantic", "pydantic_core", "typing_extensions", "cryptography"}
# Reference solvers for benchmarks and tests (pyproject's `bench` extra): never on a robot.
REFERENCE_MODULE = "robot_agent.controller_reference"
BENCH_ONLY = {"cvxpy"}  # importable only by REFERENCE_MODULE and the top layer
# A package's cli.py is read whenever `cropfollow` builds its parser: at module level it
# imports the standard library and other cli modules only; handlers import the rest.
CLI_MODULE_IMPORTS = {"cropfollow.cli", "cropfollow_tools.bench.cli"} | {
    f"{p}.cli" for p in PACKAGES
}
# SQL that names a table: the keyword before a table's name (case-insensitive).
SQL_TABLE_REF = re.compile(
    r"\b(?:from|join|into|update|table(?:\s+if\s+(?:not\s+)?exists)?)\s+[\"'`\[]?(\w+)",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class Import:
    module: str  # top-level name, e.g. "numpy"
    full: str  # the dotted module, relative imports resolved, e.g. "robot_agent.controller"
    names: tuple[str, ...]  # what `from full import …` takes (submodules among them)
    line: int
    in_function: bool  # or under `if TYPE_CHECKING:`: not run when the module is imported

    def reaches(self, dotted: str) -> bool:
        """Whether this imports the module ``dotted`` (``import a.b``, ``from a import b``)."""
        return self.full == dotted or any(f"{self.full}.{n}" == dotted for n in self.names)


class RelativeImportError(ValueError):
    """A relative import that climbs above its top-level package."""


def _package_parts(relpath: str) -> list[str]:
    """The package a module at ``relpath`` lives in: a/b/c.py and a/b/__init__.py → [a, b]."""
    return relpath.removesuffix(".py").split("/")[:-1]


def resolve_relative(relpath: str, level: int, module: str | None) -> str:
    parts = _package_parts(relpath)
    if level - 1 >= len(parts):
        raise RelativeImportError(
            f"{relpath}: {'.' * level}{module or ''} climbs above its package"
        )
    base = parts[: len(parts) - (level - 1)]
    return ".".join([*base, *([module] if module else [])])


def _is_type_checking_block(node: ast.AST) -> bool:
    if not isinstance(node, ast.If):
        return False
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imports_of(source: str, relpath: str = "x/x.py") -> list[Import]:
    """Imports in ``source`` (a module at ``relpath``), noting which sit inside a function."""
    found: list[Import] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = (
                in_function
                or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
                or _is_type_checking_block(child)
            )
            if isinstance(child, ast.Import):
                for alias in child.names:
                    top = alias.name.split(".")[0]
                    found.append(Import(top, alias.name, (), child.lineno, in_function))
            elif isinstance(child, ast.ImportFrom):
                full = (
                    child.module or ""
                    if child.level == 0
                    else resolve_relative(relpath, child.level, child.module)
                )
                names = tuple(a.name for a in child.names)
                found.append(Import(full.split(".")[0], full, names, child.lineno, in_function))
            visit(child, inside)

    visit(ast.parse(source), False)
    return found


@cache
def server_tables() -> frozenset[str]:
    """The server's table names, read from the migrations' CREATE TABLE (and RENAME TO)."""
    names = set()
    for path in sorted((ROOT / "migrations").glob("*.py")):
        text = path.read_text(encoding="utf-8")
        names |= set(
            re.findall(
                r"\bCREATE\s+TABLE\s+(?:IF\s+NOT\s+EXISTS\s+)?[\"'`\[]?(\w+)", text, re.IGNORECASE
            )
        )
        names |= set(re.findall(r"\bRENAME\s+TO\s+[\"'`\[]?(\w+)", text, re.IGNORECASE))
        names |= set(re.findall(r"\bcreate_table\(\s*[\"'](\w+)", text))
    return frozenset(names)


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                ids.add(id(body[0].value))
    return ids


def table_references(source: str, tables: frozenset[str]) -> list[tuple[int, str]]:
    """(line, table) for each string literal (not a docstring) whose SQL names a table."""
    tree = ast.parse(source)
    skip = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
            for name in SQL_TABLE_REF.findall(node.value):
                if name in tables:
                    found.append((node.lineno, name))
    return found


def violations(
    package: str, relpath: str, source: str, tables: frozenset[str] | None = None
) -> list[str]:
    """Every way the module at ``relpath`` (inside ``package``) breaks the layering rules."""
    problems = []
    try:
        imports = imports_of(source, relpath)
    except RelativeImportError as exc:
        return [str(exc)]
    is_cli = relpath.endswith("/cli.py")
    for imp in imports:
        where = f"{relpath}:{imp.line} imports {imp.full or imp.module}"
        if is_cli and not imp.in_function:
            stdlib = imp.module in sys.stdlib_module_names or imp.module == "__future__"
            takes_cli = imp.full in CLI_MODULE_IMPORTS or (
                imp.names and all(f"{imp.full}.{n}" in CLI_MODULE_IMPORTS for n in imp.names)
            )
            if not stdlib and not takes_cli:
                problems.append(
                    f"{where}: a cli module imports only the standard library and cli modules "
                    "at module level; import handlers' dependencies inside them"
                )
        if package != TOP_LAYER and imp.reaches(REFERENCE_MODULE) and not imp.in_function:
            problems.append(
                f"{where}: the reference solvers are for benchmarks and tests; import "
                f"{REFERENCE_MODULE} inside the function that needs it"
            )
        if imp.module in PACKAGES:
            if imp.module == TOP_LAYER and package != TOP_LAYER:
                problems.append(f"{where}: nothing imports the top layer ({TOP_LAYER})")
            elif imp.module != package and imp.module not in ALLOWED_PROJECT[package]:
                problems.append(
                    f"{where}: {package} may import only {ALLOWED_PROJECT[package] or 'no project package'}"
                )
            continue
        if package == TOP_LAYER:
            continue
        if imp.module in BENCH_ONLY and relpath != REFERENCE_MODULE.replace(".", "/") + ".py":
            problems.append(
                f"{where}: {imp.module} is for benchmarks and tests ({REFERENCE_MODULE})"
            )
        owner = OWNED_BY.get(imp.module)
        if owner is not None and owner != package:
            problems.append(f"{where}: only {owner} may import {imp.module}")
        if (
            package == "cropfollow"
            and imp.module not in sys.stdlib_module_names
            and imp.module not in DOMAIN_THIRD_PARTY
        ):
            problems.append(
                f"{where}: cropfollow uses only the standard library, numpy and pydantic"
            )
    if package == "robot_agent":
        for line, table in table_references(source, server_tables() if tables is None else tables):
            problems.append(
                f"{relpath}:{line} names the server's table {table!r}: the robot talks to the "
                "server through the link and the API, never its database"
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


def test_server_tables_are_read_from_the_migrations() -> None:
    tables = server_tables()
    assert {"robots", "telemetry", "runs", "interventions", "commands"} <= tables
    assert len(tables) >= 10


def test_checker_catches_each_kind_of_violation() -> None:
    # The rules above must be able to fail: feed them modules that break each one.
    assert violations("cropfollow", "cropfollow/x.py", "import sim\n")
    assert violations("cropfollow", "cropfollow/x.py", "import cv2\n")
    assert violations("cropfollow", "cropfollow/x.py", "def f():\n    import robot_agent\n")
    assert violations("cropfollow", "cropfollow/cli.py", "def f():\n    import sim\n")
    assert violations("robot_agent", "robot_agent/x.py", "from sim.field import Field\n")
    assert violations("robot_agent", "robot_agent/x.py", "import torch.nn as nn\n")
    assert violations("robot_agent", "robot_agent/x.py", "import fastapi\n")
    assert violations("app", "app/x.py", "import robot_agent.agent\n")
    assert violations("app", "app/x.py", "import torch\n")
    assert violations("sim", "sim/x.py", "from training import model\n")
    assert violations("training", "training/x.py", "import app\n")
    assert violations("migrations", "migrations/x.py", "from app.db import now_utc\n")
    # nothing imports the top layer, lazily or not
    assert violations("sim", "sim/x.py", "from cropfollow_tools.bench import render\n")
    assert violations("app", "app/x.py", "def f():\n    import cropfollow_tools.cli\n")
    # relative imports are resolved: climbing out of a package is caught
    assert violations("cropfollow", "cropfollow/x.py", "from .. import sim\n")
    assert violations("app", "app/routes/x.py", "from ...training import model\n")
    # the reference solvers stay out of a robot's imports
    assert violations("robot_agent", "robot_agent/x.py", "import cvxpy as cp\n")
    assert violations("sim", "sim/x.py", "def f():\n    import cvxpy\n")
    assert violations("robot_agent", "robot_agent/x.py", "from .controller_reference import Q\n")
    assert violations("sim", "sim/x.py", "from robot_agent import controller_reference\n")
    assert violations("sim", "sim/x.py", "import robot_agent.controller_reference as r\n")
    # a cli module stays light at import time
    assert violations("sim", "sim/cli.py", "import numpy as np\n")
    assert violations("training", "training/cli.py", "from training.train import train\n")
    assert violations("sim", "sim/cli.py", "from sim import cli, render\n")
    # the robot never names the server's tables
    tables = frozenset({"telemetry", "robots"})
    sql = 'Q = "SELECT robot_id, COUNT(*) FROM telemetry GROUP BY robot_id"\n'
    assert violations("robot_agent", "robot_agent/x.py", sql, tables)
    assert violations(
        "robot_agent", "robot_agent/x.py", 'q = f"select id from {x} join robots"\n', tables
    )
    assert violations(
        "robot_agent", "robot_agent/x.py", 'q = "INSERT INTO `robots` VALUES (1)"\n', tables
    )
    # ... and let through what is allowed.
    assert not violations("sim", "sim/x.py", "import robot_agent\nimport cropfollow\nimport cv2\n")
    assert not violations(
        "training", "training/x.py", "import torch\nfrom cropfollow import rows\n"
    )
    assert not violations("cropfollow", "cropfollow/x.py", "import numpy as np\nimport json\n")
    assert not violations("app", "app/x.py", "from . import db\nfrom fastapi import APIRouter\n")
    assert not violations("app", "app/routes/x.py", "from ..db import Database\n")
    assert not violations(
        "cropfollow_tools", "cropfollow_tools/bench/x.py", "import torch\nimport sim\nimport app\n"
    )
    assert not violations(
        "robot_agent",
        "robot_agent/x.py",
        "def f():\n    from robot_agent.controller_reference import CvxpyQp\n",
    )
    type_only = "if TYPE_CHECKING:\n    from robot_agent.controller_reference import CvxpyQp\n"
    assert not violations("robot_agent", "robot_agent/x.py", type_only)
    assert not violations(
        "sim", "sim/cli.py", "import argparse\nfrom cropfollow.cli import Groups\n"
    )
    assert not violations("sim", "sim/cli.py", "def f():\n    import cv2\n")
    assert not violations("cropfollow_tools", "cropfollow_tools/cli.py", "from sim import cli\n")
    ok_strings = '"""Rows from robots."""\nTOPIC = "telemetry"\nQ = "SELECT seq FROM outbox"\n'
    assert not violations("robot_agent", "robot_agent/x.py", ok_strings, tables)


def test_relative_imports_resolve_to_their_package() -> None:
    assert resolve_relative("app/routes/x.py", 1, "db") == "app.routes.db"
    assert resolve_relative("app/routes/x.py", 2, "db") == "app.db"
    assert resolve_relative("app/routes/__init__.py", 1, None) == "app.routes"
    assert imports_of("from ..db import Database\n", "app/routes/x.py")[0].module == "app"
