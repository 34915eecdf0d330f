"""An exported graph cut at its selective scans: onnxruntime runs the pieces between them, the scan kernel the scans.

Why: a Mamba layer at batch 1 is a few dense products and one scan among many small ops (norms, gates, direction
flips, depth-wise convolutions), and eager torch spends much of its time between those ops (the enhancer's
estimator and restorer on a 64x64 crop, the scan left out: about 3 ms in torch, 0.8 ms in onnxruntime).
onnxruntime has no selective scan, so an export leaves each scan as one ``SCAN_OP`` node
(``selective_scan._ScanNode``), and the graph is cut there.

A node's stage is the number of scans on the longest path to it from the graph's inputs; stage k's ordinary nodes
become the k-th onnxruntime session, and the scans whose inputs come from stages up to k run between session k
and k + 1. Values pass between the pieces by name, as numpy arrays shared with torch without copying.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor, nn

from .selective_scan import SCAN_OP, run_scan_node

SCAN_DOMAIN, SCAN_TYPE = SCAN_OP.split("::")


@dataclass(frozen=True)
class ScanNode:
    """One scan between two pieces: where its arguments come from and where its output goes."""

    inputs: dict[str, str]  # the scan's argument name -> the graph value it reads
    constants: dict[str, Tensor]  # the arguments the export folded into initializers (A, D, the dt bias)
    output: str
    delta_softplus: bool


@dataclass(frozen=True)
class Stage:
    """One piece: the values it reads and passes on by name, then the scans that can run once it has."""

    graph: bytes | None  # an ONNX model of this stage's ordinary nodes; None when it has none
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    scans: tuple[ScanNode, ...]  # run after this stage's graph


def split(graph: bytes) -> tuple[list[Stage], list[str], list[str]]:
    """The stages of ``graph`` in the order they run, and the graph's input and output names."""
    import onnx
    from onnx import helper

    model = onnx.load_from_string(graph)
    for node in model.graph.node:  # the scan's output is float, so shape inference can type what follows it
        if _is_scan(node):
            model.graph.value_info.append(helper.make_tensor_value_info(node.output[0], onnx.TensorProto.FLOAT, None))
    model = onnx.shape_inference.infer_shapes(model)
    g = model.graph
    subgraphs = (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
    if any(attr.type in subgraphs for n in g.node for attr in n.attribute):
        raise ValueError("a graph with control flow (If, Loop) cannot be cut at its scans")
    initializers = {t.name: t for t in g.initializer}
    for node in g.node:  # a constant is copied into each piece that reads it, not passed from the first
        if node.op_type == "Constant" and not node.domain and [a.name for a in node.attribute] == ["value"]:
            tensor = onnx.TensorProto()
            tensor.CopyFrom(node.attribute[0].t)
            tensor.name = node.output[0]
            initializers[tensor.name] = tensor
    kept = [n for n in g.node if not (n.output and n.output[0] in initializers and n.op_type == "Constant")]
    types = {v.name: v.type for v in (*g.input, *g.output, *g.value_info)}
    inputs = [v.name for v in g.input if v.name not in initializers]
    outputs = [v.name for v in g.output]
    stage_of = dict.fromkeys([*inputs, *initializers], 0)
    node_stage = []
    for node in kept:  # an exported graph lists its nodes in a topological order
        stage = max((stage_of[name] for name in node.input if name), default=0)
        node_stage.append(stage)
        for name in node.output:
            stage_of[name] = stage + 1 if _is_scan(node) else stage
    count = max(node_stage, default=0) + 1
    consumers: dict[str, set[int]] = {}  # value -> the stages that read it; a scan reads after its stage's graph
    for node, stage in zip(kept, node_stage):
        for name in node.input:
            consumers.setdefault(name, set()).add(stage + 1 if _is_scan(node) else stage)
    for name in outputs:
        consumers.setdefault(name, set()).add(count)
    stages = []
    for k in range(count):
        nodes = [n for n, s in zip(kept, node_stage) if s == k and not _is_scan(n)]
        produced = [name for n in nodes for name in n.output if name]
        wanted = tuple(name for name in produced if any(c > k for c in consumers.get(name, ())))
        read = dict.fromkeys(name for n in nodes for name in n.input if name)
        needed = tuple(name for name in read if name not in initializers and name not in produced)
        graph_k = None
        if nodes:
            sub = helper.make_graph(nodes, f"{g.name}_stage{k}", [_value(name, types) for name in needed],
                                    [_value(name, types) for name in wanted],
                                    [initializers[name] for name in read if name in initializers])
            graph_k = helper.make_model(sub, opset_imports=[o for o in model.opset_import if o.domain != SCAN_DOMAIN],
                                        ir_version=model.ir_version).SerializeToString()
        scans = tuple(_scan(n, initializers) for n, s in zip(kept, node_stage) if s == k and _is_scan(n))
        stages.append(Stage(graph_k, needed, wanted, scans))
    return stages, inputs, outputs


PACKED = b"mambatrack-pieces-1\n"  # how a cut graph begins, kept so: a start reads it without importing onnx


def pack(stages: list[Stage], inputs: list[str], outputs: list[str]) -> bytes:
    """``split``'s result as bytes (plain containers and tensors, so ``unpack`` needs no pickled classes)."""
    buffer = io.BytesIO()
    torch.save({"inputs": inputs, "outputs": outputs, "stages": [
        {"graph": s.graph, "inputs": list(s.inputs), "outputs": list(s.outputs),
         "scans": [{"inputs": c.inputs, "constants": c.constants, "output": c.output,
                    "delta_softplus": c.delta_softplus} for c in s.scans]} for s in stages]}, buffer)
    return PACKED + buffer.getvalue()


def unpack(data: bytes) -> tuple[list[Stage], list[str], list[str]]:
    """``pack``'s bytes back; an error for anything else, so that the cache exports a bad file again."""
    if not data.startswith(PACKED):
        raise ValueError("not a graph cut at its scans")
    saved = torch.load(io.BytesIO(data[len(PACKED):]), weights_only=True)
    stages = [Stage(s["graph"], tuple(s["inputs"]), tuple(s["outputs"]), tuple(ScanNode(**c) for c in s["scans"]))
              for s in saved["stages"]]
    return stages, saved["inputs"], saved["outputs"]


class SegmentedPart(nn.Module):
    """Stands in for a module whose export has scans: the same tensors in and out, from ``pack``'s bytes."""

    def __init__(self, packed: bytes, make_session: Callable[[bytes], Any], name: str) -> None:
        super().__init__()
        self.name = name
        stages, self._inputs, self._outputs = unpack(packed)
        self._stages = [(None if s.graph is None else make_session(s.graph), s) for s in stages]

    def forward(self, *xs: Tensor) -> Tensor | tuple[Tensor, ...]:
        values: dict[str, np.ndarray] = {n: x.detach().float().contiguous().numpy() for n, x in zip(self._inputs, xs)}
        for session, stage in self._stages:
            if session is not None:
                results = session.run(list(stage.outputs), {name: values[name] for name in stage.inputs})
                values.update(zip(stage.outputs, results))
            for scan in stage.scans:
                args = {arg: torch.from_numpy(values[name]) for arg, name in scan.inputs.items()}
                values[scan.output] = run_scan_node({**args, **scan.constants}, scan.delta_softplus).numpy()
        outs = tuple(torch.from_numpy(values[name]) for name in self._outputs)
        return outs[0] if len(outs) == 1 else outs

    def extra_repr(self) -> str:
        scans = sum(len(stage.scans) for _, stage in self._stages)
        return f"{self.name}, onnxruntime in {len(self._stages)} pieces around {scans} scans"


def _is_scan(node: Any) -> bool:
    return node.domain == SCAN_DOMAIN and node.op_type == SCAN_TYPE


def _scan(node: Any, initializers: dict[str, Any]) -> ScanNode:
    from onnx import numpy_helper

    attrs = {a.name: a for a in node.attribute}
    named = dict(zip(attrs["inputs"].s.decode().split(","), node.input))
    constants = {arg: torch.from_numpy(numpy_helper.to_array(initializers[value]).copy())
                 for arg, value in named.items() if value in initializers}
    return ScanNode({arg: value for arg, value in named.items() if arg not in constants}, constants, node.output[0],
                    bool(attrs["delta_softplus"].i))


def _value(name: str, types: dict[str, Any]) -> Any:
    """``name``'s element type, as shape inference found it (any shape)."""
    from onnx import ValueInfoProto

    if name not in types or not types[name].tensor_type.elem_type:
        raise ValueError(f"{name!r} passes between two pieces and shape inference gave it no type")
    info = ValueInfoProto(name=name)
    info.type.tensor_type.elem_type = types[name].tensor_type.elem_type
    return info
