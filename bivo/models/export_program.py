"""The exported program of an `ExportSpec`: traced with `torch.export` (`trace_program`, a dynamic
batch dimension), checked against the eager module (`check_program`) and its inputs and outputs
described for model.json (`describe_program`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from bivo.models.export_kinds import ExportSpec


def _dim(d: int | torch.SymInt, names: Mapping[Any, Any]) -> int | str:
    if isinstance(d, torch.SymInt):
        expr = d.node.expr
        return str(expr.subs(names)) if expr.free_symbols else int(expr)
    return int(d)


def describe_program(ep: torch.export.ExportedProgram, spec: ExportSpec) -> tuple[list[dict], list[dict]]:
    """Inputs and outputs (name, shape with "batch", dtype) from the traced program's own metadata."""
    import sympy

    sig = ep.graph_signature
    nodes = {n.name: n for n in ep.graph.nodes}
    in_vals = [nodes[name].meta["val"] for name in sig.user_inputs]
    out_node = next(n for n in ep.graph.nodes if n.op == "output")
    out_vals = [a.meta["val"] for a in out_node.args[0]][-len(sig.user_outputs):]
    if len(out_vals) != len(spec.output_names):
        raise ValueError(f"the module returns {len(out_vals)} tensors but output_names has {len(spec.output_names)}")
    names: dict[Any, Any] = {}
    for dim_name, dims in (("batch", spec.batch_dims), ("samples", spec.sample_dims or ())):
        sym = sympy.Symbol(dim_name, integer=True)
        for v, d in zip(in_vals, dims):
            if d is not None and isinstance(v.shape[d], torch.SymInt):
                names[v.shape[d].node.expr] = sym

    def entry(name: str, v: Tensor) -> dict:
        return {"name": name, "shape": [_dim(s, names) for s in v.shape], "dtype": str(v.dtype).removeprefix("torch.")}

    return ([entry(n, v) for n, v in zip(spec.input_names, in_vals)],
            [entry(n, v) for n, v in zip(spec.output_names, out_vals)])


def _with_batch(x: Tensor, dim: int | None, n: int) -> Tensor:
    """The example input `x` resized to batch `n` along `dim` (repeating rows)."""
    if dim is None:
        return x
    reps = -(-n // x.shape[dim]) if n else 1
    return torch.cat([x] * reps, dim).narrow(dim, 0, n)


def check_program(ep: torch.export.ExportedProgram, spec: ExportSpec) -> None:
    """The exported program must agree with the eager module on several batch sizes."""
    exported = ep.module()
    b = next(x.shape[d] for x, d in zip(spec.example_inputs, spec.batch_dims) if d is not None)
    for n in sorted({max(spec.min_batch, 1), spec.min_batch, b + 2}):
        args = tuple(_with_batch(x, d, n) for x, d in zip(spec.example_inputs, spec.batch_dims))
        with torch.no_grad():
            want, got = spec.module(*args), exported(*args)
        want = want if isinstance(want, tuple) else (want,)
        got = got if isinstance(got, tuple) else (got,)
        for w, g in zip(want, got):
            torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6,
                                       msg=lambda m, n=n: f"exported != eager at batch {n}: {m}")


def trace_program(spec: ExportSpec) -> torch.export.ExportedProgram:
    if not (len(spec.example_inputs) == len(spec.input_names) == len(spec.batch_dims)):
        raise ValueError("example_inputs, input_names and batch_dims must have one entry per input")
    batched = [x.shape[d] for x, d in zip(spec.example_inputs, spec.batch_dims) if d is not None]
    if len({id(x) for x in spec.example_inputs}) != len(spec.example_inputs):
        raise ValueError("example inputs must be distinct tensors (their dynamic dims are keyed by tensor)")
    if not batched or len(set(batched)) != 1 or batched[0] < 2:
        # torch.export specialises sizes 0 and 1, so the example batch must be >= 2 to stay symbolic.
        raise ValueError(f"example inputs need one common batch size >= 2 on their batch dims, got {batched}")
    batch = torch.export.Dim("batch", min=spec.min_batch)
    # Keyed by tensor rather than by argument position: a forward(*inputs), like InferenceMethod's, is one
    # tuple argument to torch.export, and a plain tuple of per-input specs would not match its structure.
    samples = torch.export.Dim("samples", min=1)
    dynamic = torch.export.ShapesCollection()
    for i, (x, d) in enumerate(zip(spec.example_inputs, spec.batch_dims)):
        dims = {d: batch} if d is not None else {}
        if spec.sample_dims is not None and spec.sample_dims[i] is not None:
            dims[spec.sample_dims[i]] = samples
        if dims:
            dynamic[x] = dims
    with warnings.catch_warnings():
        # nn.LSTM reassigns its `_flat_weights` list in forward; export warns that these tensor attributes
        # were "assigned during export", but they are the module's registered parameters, traced as such
        # (the check below compares the result with the eager module).
        warnings.filterwarnings("ignore", message=r"The tensor attributes .*_flat_weights")
        return torch.export.export(spec.module, spec.example_inputs, strict=False,
                                   dynamic_shapes=dynamic.dynamic_shapes(spec.module, spec.example_inputs))
