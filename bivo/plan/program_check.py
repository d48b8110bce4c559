"""What a bivo artifact's `model.pt2` may contain, checked before torch reads any of it.

`torch.export.load` is not a data-only operation: it unpickles weights and constants marked
`use_pickle`, custom and opaque objects, and sample inputs that fail a `weights_only` load;
it parses symbolic shapes with `sympy.sympify` (which evaluates Python); and it compiles the
program's `guards_code` strings into a Python function. A crafted archive could run code
through any of these. `checked_program(path)` reads the archive's bytes once, accepts only
what `bivo export` writes, and returns a fresh archive built from exactly the entries it
checked (so torch's zip reader sees nothing else):

- entries: the archive's fixed files (`archive_format`, `archive_version`, `byteorder`,
  `.data/version`, `.data/serialization_id`), one program `models/model.json`, its weight
  and constant configs, raw tensor payloads `data/weights/weight_N` and
  `data/constants/tensor_N`, and `data/sample_inputs/model.pt`; no extra files, no
  duplicate names, no legacy pickled weights, no custom or opaque objects;
- every weight and constant is a raw tensor (`use_pickle: false`);
- the sample inputs load with `torch.load(weights_only=True)` (tensors and containers);
- every graph node calls an ATen operator (`torch.ops.aten.*`) or one of a few pure Python
  operators (`_operator.getitem`, arithmetic, comparisons; `math.floor` and the like);
- every symbolic expression is a sympy expression built from known sympy and
  `torch.utils._sympy` classes, numbers and symbol names only; every guard compares input
  sizes (`L['inputs'][0].size()[0] == ...`) with numbers: no attribute access, no other call.
"""

from __future__ import annotations

import ast
import io
import json
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from bivo.errors import BivoError

_FIXED = frozenset({
    "archive_format", "archive_version", "byteorder", ".data/version", ".data/serialization_id",
    "models/model.json", "data/weights/model_weights_config.json", "data/constants/model_constants_config.json",
    "data/sample_inputs/model.pt",
})
_PAYLOAD = re.compile(r"^data/weights/weight_\d+$|^data/constants/tensor_\d+$")
_CONFIGS = {"data/weights/model_weights_config.json": "weight_",
            "data/constants/model_constants_config.json": "tensor_"}

_OPERATORS = frozenset({"getitem", "add", "sub", "mul", "floordiv", "truediv", "mod", "neg", "pos", "pow", "abs",
                        "eq", "ne", "lt", "le", "gt", "ge", "and_", "or_", "not_", "invert"})
_MATH = frozenset({"floor", "ceil", "trunc", "sqrt"})
_SYMPY_CALLS = frozenset({
    "Symbol", "Integer", "Rational", "Float", "Add", "Mul", "Pow", "Max", "Min", "Abs", "floor", "ceiling", "Eq",
    "Ne", "Lt", "Le", "Gt", "Ge", "StrictLessThan", "StrictGreaterThan", "LessThan", "GreaterThan", "Equality",
    "Unequality", "And", "Or", "Not", "FloorDiv", "ModularIndexing", "Where", "PythonMod", "Mod", "CleanDiv",
    "CeilToInt", "FloorToInt", "CeilDiv", "LShift", "RShift", "PowByNatural", "FloatPow", "FloatTrueDiv",
    "IntTrueDiv", "IsNonOverlappingAndDenseIndicator", "TruncToFloat", "TruncToInt", "RoundToInt", "RoundDecimal",
    "ToFloat", "Identity",
})
_SYMPY_NAMES = frozenset({"true", "false", "oo", "zoo", "nan", "int_oo"})
_SYMBOL = re.compile(r"^[a-z]+\d+$")
_AST_OPS = (ast.Expression, ast.Load, ast.Compare, ast.BoolOp, ast.UnaryOp, ast.BinOp, ast.And, ast.Or, ast.Not,
            ast.USub, ast.UAdd, ast.Add, ast.Sub, ast.Mult, ast.Div, ast.FloorDiv, ast.Mod, ast.Pow, ast.Eq,
            ast.NotEq, ast.Lt, ast.LtE, ast.Gt, ast.GtE)


def _number(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) and type(node.value) in (int, float, bool)


def _parse(text: str) -> ast.Expression | None:
    try:
        return ast.parse(text, mode="eval")
    except (SyntaxError, ValueError):
        return None


def safe_sympy(text: str) -> bool:
    """True when `text` is a sympy expression of known classes, numbers and symbol names only."""
    tree = _parse(text)
    if tree is None:
        return False
    # A string only as a Symbol's name (sympy does not parse it).
    names = {id(c.args[0]) for c in ast.walk(tree) if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)
             and c.func.id == "Symbol" and c.args and isinstance(c.args[0], ast.Constant)
             and isinstance(c.args[0].value, str) and _SYMBOL.match(c.args[0].value)}
    for node in ast.walk(tree):
        if isinstance(node, _AST_OPS) or _number(node) or id(node) in names:
            continue
        if isinstance(node, ast.Name) and (node.id in _SYMPY_CALLS | _SYMPY_NAMES or _SYMBOL.match(node.id)):
            continue
        if isinstance(node, ast.keyword) and node.arg and not node.arg.startswith("_") and _number(node.value):
            continue
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _SYMPY_CALLS:
            continue
        return False
    return True


def safe_guard(text: str) -> bool:
    """True when `text` only compares input sizes (`L['x'][0].size()[1]`) and numbers."""
    tree = _parse(text)
    if tree is None:
        return False
    keys = {id(n.slice) for n in ast.walk(tree) if isinstance(n, ast.Subscript) and isinstance(n.slice, ast.Constant)
            and type(n.slice.value) in (int, str)}
    for node in ast.walk(tree):
        if isinstance(node, _AST_OPS) or _number(node) or id(node) in keys:
            continue
        if isinstance(node, ast.Name) and node.id == "L":
            continue
        if isinstance(node, ast.Subscript) and id(node.slice) in keys:
            continue
        if isinstance(node, ast.Call) and not node.args and not node.keywords and \
                isinstance(node.func, ast.Attribute) and node.func.attr == "size":
            continue
        if isinstance(node, ast.Attribute) and node.attr == "size":
            continue
        return False
    return True


def _safe_target(target: str) -> bool:
    if target.startswith("torch.ops.aten.") and all(p.isidentifier() for p in target.split(".")):
        return True
    head, _, name = target.partition(".")
    return (head == "_operator" and name in _OPERATORS) or (head == "math" and name in _MATH)


def _program_faults(program: Any) -> list[str]:
    """What in the program JSON (`models/model.json`) could run code when torch deserializes or runs it."""
    faults: list[str] = []
    gm = program.get("graph_module") if isinstance(program, dict) else None
    if not isinstance(gm, dict) or not isinstance(gm.get("graph"), dict):
        return ["models/model.json is not an exported program"]
    for code in program.get("guards_code") or []:
        if not isinstance(code, str) or not safe_guard(code):
            faults.append(f"guard {str(code)[:60]!r} is not a comparison of input sizes")
    graph = gm["graph"]
    if graph.get("custom_obj_values"):
        faults.append("the graph holds custom (pickled) objects")
    for node in graph.get("nodes") or []:
        target = node.get("target") if isinstance(node, dict) else None
        if not isinstance(target, str) or not _safe_target(target):
            faults.append(f"a graph node calls {str(target)[:60]!r}, not an ATen or arithmetic operator")
    for spec in (gm.get("signature") or {}).get("input_specs") or []:
        if isinstance(spec, dict) and ("custom_obj" in spec or "token" in spec):
            faults.append(f"the program takes a {next(iter(spec))} input")

    def walk(obj: Any) -> None:
        if isinstance(obj, dict):
            for k, v in obj.items():
                if k == "expr_str" and (not isinstance(v, str) or not safe_sympy(v)):
                    faults.append(f"symbolic expression {str(v)[:60]!r} is not a plain sympy expression")
                walk(v)
        elif isinstance(obj, list):
            for v in obj:
                walk(v)

    walk(program)
    for name in program.get("range_constraints") or {}:
        if not _SYMBOL.match(str(name)):
            faults.append(f"range constraint on {str(name)[:60]!r}, not a symbol name")
    return faults


def _config_faults(name: str, raw: bytes, prefix: str) -> list[str]:
    try:
        config = json.loads(raw).get("config")
    except (ValueError, AttributeError):
        return [f"{name} is not valid JSON"]
    if not isinstance(config, dict):
        return [f"{name} has no config"]
    faults = []
    for fqn, meta in config.items():
        if not isinstance(meta, dict) or meta.get("use_pickle") is not False:
            faults.append(f"{fqn} is stored pickled ({name})")
        elif not re.fullmatch(rf"{prefix}\d+", str(meta.get("path_name"))) or not meta.get("tensor_meta"):
            faults.append(f"{fqn} is not a raw tensor payload ({name})")
    return faults


def checked_program(prog: Path) -> io.BytesIO:
    """The program archive at `prog`, checked (module docstring), rebuilt from the checked entries only.

    Raises BivoError naming the first thing a bivo artifact never contains.
    """
    data = prog.read_bytes()
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        infos = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as err:
        raise BivoError(f"{prog}: cannot load the exported program (not a zip archive: {err})") from None
    names = [i.filename for i in infos]
    roots = {n.split("/", 1)[0] for n in names}
    if len(names) != len(set(names)):
        raise BivoError(f"{prog}: the archive lists an entry twice; refusing it")
    if len(roots) != 1 or any("/" not in n for n in names):
        raise BivoError(f"{prog}: cannot load the exported program (its entries are not under one folder)")
    root = roots.pop()
    rel = {n: n[len(root) + 1:] for n in names}
    faults = [f"it holds {r!r}, which a bivo artifact never contains" for r in rel.values()
              if r not in _FIXED and not _PAYLOAD.match(r) and not r.endswith("/")]
    missing = sorted({"models/model.json", "archive_format", *_CONFIGS} - set(rel.values()))
    faults += [f"it lacks {m}" for m in missing]
    if not faults:
        read = {r: archive.read(n) for n, r in rel.items() if not r.endswith("/")}
        for name, prefix in _CONFIGS.items():
            faults += _config_faults(name, read[name], prefix)
        try:
            faults += _program_faults(json.loads(read["models/model.json"]))
        except ValueError:
            faults.append("models/model.json is not valid JSON")
        if "data/sample_inputs/model.pt" in read:
            try:
                torch.load(io.BytesIO(read["data/sample_inputs/model.pt"]), weights_only=True)
            except Exception:  # noqa: BLE001 - anything but tensors and containers is refused
                faults.append("its sample inputs hold objects other than tensors (pickled code?)")
    if faults:
        raise BivoError(f"{prog}: refusing to load it: {faults[0]}"
                        + (f" (and {len(faults) - 1} more problems)" if len(faults) > 1 else "")
                        + "; export the model again with bivo export")
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as clean:
        for n, r in rel.items():
            if not r.endswith("/"):
                clean.writestr(n, read[r])
    out.seek(0)
    return out
