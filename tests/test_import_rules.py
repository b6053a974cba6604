"""The import rules of ARCHITECTURE.md ("What may import what"), checked statically: every import statement of every
product module (lazy ones inside functions too), parsed with `ast`, against the layer table below; and no import
cycle between top-level packages. Modelled on the torch-free API test (tests/test_service_api.py), which checks
what the API process loads at run time; this one checks what the source may import at all."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# package -> the packages it may import (itself, the standard library and third-party libraries always).
# "base" is imitator/__init__.py and imitator/constants.py; "cli" the rest of imitator/ (the `imitator` command).
PRODUCT = {
    "base",
    "assets",
    "face",
    "runtime",
    "client",
    "corpus",
    "tracking",
    "model",
    "export",
    "enrolment",
    "shipping",
    "service",
    "cli",
}
MAY_IMPORT: dict[str, set[str]] = {
    "base": set(),
    "assets": {"base"},
    "face": {"base", "assets"},
    "runtime": {"base", "assets", "face"},
    "corpus": {"base", "assets", "face", "runtime"},
    "tracking": {"base", "assets", "face", "runtime", "corpus"},
    "model": {"base", "assets", "face", "runtime", "corpus"},
    "export": {"base", "assets", "face", "runtime", "corpus", "model"},
    "enrolment": {"base", "assets", "face", "runtime", "corpus", "tracking", "model", "export"},
    "shipping": {"base", "assets", "face", "runtime", "corpus", "tracking", "model", "export"},
    "service": {"base", "assets", "face", "runtime", "tracking", "model", "enrolment"},
    # the Python client of the service; its local mode runs the runtime and the stream sessions in process
    "client": {"base", "assets", "face", "runtime", "service"},
    "cli": PRODUCT - {"cli"},
    # not installed: the shared harness, the benchmarks, the test-only helpers
    "harness": PRODUCT,
    "benchmarks": PRODUCT | {"harness"},
    "tests.support": PRODUCT | {"harness"},
}
# Of these packages, only these modules (the rest may load torch or the tracking libraries).
ONLY = {("service", "model"): {"imitator.model.config", "imitator.model.config_io"}}


def installed_folders() -> dict[str, str]:
    """imitator.X -> the repository folder pyproject.toml's package-dir maps it to (top-level packages only)."""
    dirs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    return {name.split(".", 1)[1]: folder for name, folder in dirs.items() if name.count(".") == 1}


def package_of_file(path: Path, folders: dict[str, str]) -> str | None:
    rel = path.relative_to(ROOT).parts
    if rel[0] == "imitator":
        return "base" if rel[1:] in (("__init__.py",), ("constants.py",)) else "cli"
    if rel[0] == "tests":
        return "tests.support" if rel[1:2] == ("support",) else None
    if rel[0] in ("harness", "benchmarks"):
        return rel[0]
    by_folder = {f: name for name, f in folders.items()}
    return by_folder.get(rel[0])


def package_of_module(module: str, folders: dict[str, str]) -> str | None:
    parts = module.split(".")
    if parts[0] == "imitator":
        if len(parts) == 1 or parts[1] == "constants":
            return "base"
        if parts[1] in ("cli", "__main__"):
            return "cli"
        return parts[1] if parts[1] in folders else "base"
    if parts[0] in ("harness", "benchmarks"):
        return parts[0]
    if parts[0] in ("support", "tests"):
        return "tests.support" if "support" in parts[:2] else "tests"
    if parts[0] in folders:  # a folder imported by its own name, outside the installed namespace
        return f"unmapped:{parts[0]}"
    return None  # the standard library or a third-party library


def imports_of(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute module) of every import in `source`, the module named `module`."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((node.lineno, target))
            # `from imitator import cli` names a package; `from imitator import __version__` does not
            out += [(node.lineno, f"{target}.{a.name}") for a in node.names if target == "imitator"]
    return out


def module_name(path: Path, folders: dict[str, str]) -> str:
    rel = list(path.relative_to(ROOT).with_suffix("").parts)
    by_folder = {f: name for name, f in folders.items()}
    if rel[0] in by_folder:
        rel = ["imitator", by_folder[rel[0]]] + rel[1:]
    if rel[-1] == "__init__":
        rel = rel[:-1]
    return ".".join(rel)


def source_files(folders: dict[str, str]) -> list[Path]:
    tops = ["imitator", *folders.values(), "harness", "benchmarks", "tests/support"]
    return sorted(p for t in tops for p in (ROOT / t).rglob("*.py") if "node_modules" not in p.parts)


def violations(path: Path, source: str, folders: dict[str, str]) -> tuple[list[str], set[tuple[str, str]]]:
    """The forbidden imports of one file, and its package-to-package edges."""
    pkg = package_of_file(path, folders)
    if pkg is None:
        return [], set()
    name = module_name(path, folders)
    bad, edges = [], set()
    for line, target in imports_of(source, name, path.name == "__init__.py"):
        dep = package_of_module(target, folders)
        if dep is None or dep == pkg:
            continue
        edges.add((pkg, dep))
        where = f"{path.relative_to(ROOT)}:{line} imports {target}"
        if dep not in MAY_IMPORT[pkg]:
            bad.append(f"{where} ({pkg} may not import {dep})")
        elif (pkg, dep) in ONLY and not any(target == m or target.startswith(m + ".") for m in ONLY[(pkg, dep)]):
            bad.append(f"{where} ({pkg} may import only {sorted(ONLY[(pkg, dep)])} of {dep})")
    return bad, edges


def find_cycle(edges: set[tuple[str, str]]) -> list[str] | None:
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt] if nxt in path else path + [nxt]
            if not state.get(nxt):
                found = visit(nxt, path + [nxt])
                if found:
                    return found
        state[node] = 2
        return None

    for start in sorted(graph):
        if not state.get(start):
            found = visit(start, [start])
            if found:
                return found
    return None


def test_every_installed_package_has_a_row_in_the_layer_table():
    folders = installed_folders()
    missing = sorted(set(folders) - set(MAY_IMPORT))
    assert not missing, f"add these packages to MAY_IMPORT and ARCHITECTURE.md's layer table: {missing}"
    # the table itself has no cycle
    assert find_cycle({(a, b) for a, deps in MAY_IMPORT.items() for b in deps if a != b}) is None


def test_no_forbidden_imports_and_no_package_cycles():
    folders = installed_folders()
    files = source_files(folders)
    assert len(files) > 150, len(files)  # the whole product was walked
    bad, edges = [], set()
    for path in files:
        b, e = violations(path, path.read_text(encoding="utf-8"), folders)
        bad += b
        edges |= e
    assert not bad, "imports against ARCHITECTURE.md's layer table:\n" + "\n".join(bad)
    assert find_cycle(edges) is None, f"import cycle between packages: {find_cycle(edges)}"
    # the loops issue 30 removed stay removed
    assert ("runtime", "corpus") not in edges and ("model", "export") not in edges
    assert ("benchmarks", "tests.support") not in edges and ("tests.support", "benchmarks") not in edges


def test_the_checker_reports_a_forbidden_import():
    """The rules can fail: serving code reaching into corpus generation, a lazy one inside a function included,
    is reported, as is the service importing torch-side model code, and a cycle is found."""
    folders = installed_folders()
    src = "import numpy as np\n\ndef g2p(w):\n    from imitator.corpus.tts.kokoro import tokens_to_phones\n"
    bad, edges = violations(ROOT / "runtime" / "text_alignment.py", src, folders)
    assert len(bad) == 1 and "runtime may not import corpus" in bad[0], bad
    bad, _ = violations(ROOT / "service" / "worker.py", "from imitator.model.adapt import adapt_profile\n", folders)
    assert len(bad) == 1 and "may import only" in bad[0], bad
    bad, _ = violations(ROOT / "benchmarks" / "x.py", "from support.service import wav_bytes\n", folders)
    assert len(bad) == 1 and "benchmarks may not import tests.support" in bad[0], bad
    bad, _ = violations(
        ROOT / "service" / "worker.py", "from .settings import Settings\nimport imitator.runtime\n", folders
    )
    assert bad == []
    assert find_cycle({("model", "export"), ("export", "model")}) in (
        ["model", "export", "model"],
        ["export", "model", "export"],
    )
