"""The import rules of docs/architecture.md, read from every module's source with `ast`.

Every `import` and `from ... import` counts, at module level or inside a function, relative ones
resolved, and `importlib.import_module("...")` / `__import__("...")` with a literal name. A rule
names a package (and everything under it) and the modules it must not import.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (importer package, forbidden modules, why). A name matches a module and everything under it.
RULES: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("bivo.plan", ("lightning", "pytorch_lightning", "zarr", "bivo.models", "bivo.evaluation", "bivo.demo",
                   "bivo.data.cache", "bivo.plot", "bivo.cli"),
     "the planner takes tensors and exported artifacts"),
    ("bivo.data", ("bivo.synth", "bivo.demo", "bivo.models", "bivo.plan", "bivo.evaluation", "bivo.plot", "bivo.cli"),
     "data is the bottom layer: it reads the input, real or synthetic, and does not make it"),
    ("bivo.synth", ("bivo.data.cache", "bivo.data.datamodules", "bivo.data.datasets", "bivo.data.preprocess",
                    "bivo.models", "bivo.plan", "bivo.evaluation", "bivo.plot", "bivo.demo", "bivo.cli"),
     "the synthetic dataset produces the input; it reads no cache and knows no model"),
    ("bivo.models", ("bivo.evaluation", "bivo.plan", "bivo.plot", "bivo.demo", "bivo.cli"),
     "models build on data only"),
    ("bivo.plot", ("lightning", "bivo.models", "bivo.plan", "bivo.evaluation", "bivo.demo", "bivo.data.cache",
                   "bivo.cli"),
     "drawing takes arrays"),
    ("bivo.evaluation", ("bivo.demo", "bivo.cli"), "nothing imports the command line or the demo's pipeline"),
    ("bivo.demo", ("bivo.cli",), "the demo's pipeline is called by the command line, not the other way"),
    ("bivo.errors", ("bivo",), "a leaf"),
)
#: Outside these, nothing of bivo may import the command line.
CLI = ("bivo.cli", "cli")


def module_files() -> dict[str, Path]:
    """Module name -> file, for bivo/ and cli/ (installed as bivo.cli)."""
    out = {}
    for base, prefix in ((ROOT / "bivo", "bivo"), (ROOT / "cli", "bivo.cli")):
        for f in sorted(base.rglob("*.py")):
            parts = list(f.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([prefix, *parts])] = f
    return out


def _matches(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def imports_of(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module `source` (the code of `module`) imports, wherever the statement is.

    `from a import b` counts as importing `a` and `a.b` (b may be a submodule).
    """
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            found.update(f"{target}.{a.name}" for a in node.names if a.name != "*")
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                found.add(node.args[0].value)
    return found


def import_graph() -> dict[str, set[str]]:
    return {name: imports_of(f.read_text(), name, f.name == "__init__.py") for name, f in module_files().items()}


def violations(graph: Mapping[str, Iterable[str]]) -> list[str]:
    """One line per forbidden import in `graph` (module -> the modules it imports)."""
    out = []
    for module, imported in sorted(graph.items()):
        for name in sorted(set(imported)):
            if not _matches(module, "bivo.cli") and any(_matches(name, c) for c in CLI):
                out.append(f"{module} imports {name}: nothing of bivo imports the command line")
                continue
            for package, forbidden, why in RULES:
                if _matches(module, package) and any(_matches(name, f) for f in forbidden):
                    out.append(f"{module} imports {name}: {package} must not ({why})")
    return out


def test_the_import_rules_hold() -> None:
    assert violations(import_graph()) == []


def test_every_rule_names_packages_that_exist() -> None:
    """A renamed package must not leave a rule that checks nothing."""
    names = set(module_files())
    for package, forbidden, _ in RULES:
        assert package in names, package
        for f in forbidden:
            assert not f.startswith("bivo") or f in names, f
    assert {"bivo.plan.planner", "bivo.evaluation.table2", "bivo.models.generator", "bivo.data.cache.schema",
            "bivo.synth.dataset", "bivo.cli.main"} <= names


def test_the_checker_sees_nested_relative_and_dynamic_imports() -> None:
    source = (
        "import torch\n"
        "from . import lanes\n"
        "from ..data.cache import open_cache\n"
        "def f():\n"
        "    import lightning as L\n"
        "    from bivo.evaluation import report\n"
        "    class C:\n"
        "        def g(self):\n"
        "            import importlib\n"
        "            return importlib.import_module('bivo.models.generator')\n"
    )
    got = imports_of(source, "bivo.plan.planner")
    assert {"torch", "bivo.plan.lanes", "bivo.data.cache", "bivo.data.cache.open_cache", "lightning",
            "bivo.evaluation.report", "bivo.models.generator"} <= got
    bad = violations({"bivo.plan.planner": got, "bivo.data.grid": {"bivo.cli.main"}, "bivo.cli.demo": {"bivo.cli"}})
    flagged = {tuple(line.split(":")[0].split(" imports ")) for line in bad}
    assert flagged == {("bivo.plan.planner", n) for n in ("bivo.data.cache", "bivo.data.cache.open_cache", "lightning",
                                                       "bivo.evaluation", "bivo.evaluation.report",
                                                       "bivo.models.generator")} | {("bivo.data.grid", "bivo.cli.main")}
    assert imports_of("from .synth import positive_int\n", "bivo.cli.demo") == {"bivo.cli.synth",
                                                                                "bivo.cli.synth.positive_int"}
