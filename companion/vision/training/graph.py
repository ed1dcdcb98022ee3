"""Exact rewrites of an exported ONNX graph for onnxruntime's CPU kernels (onnx and numpy only).

`fuse_conv_pools` rewrites each narrow `Conv 3x3 (stride 1, pad 1) -> LeakyRelu -> MaxPool 2x2
(stride 2)` chain as one `Conv 4x4 (stride 2, pad 1)` with four times the filters, one set per
position of the 2x2 pooling window, then the activation, then the elementwise `Max` of the
four filter groups. Pooling output (Y, X) is the maximum of the 3x3 convolution at rows
2Y+dy and columns 2X+dx, dy, dx in {0, 1}; those four 3x3 windows lie in the 4x4 window at
(2Y-1, 2X-1), so each is the 3x3 kernel placed at (dy, dx) in a 4x4 kernel of zeros. The
activation is non-decreasing, so it commutes with the maximum. So the rewrite is exact in
exact arithmetic; in float32 onnxruntime's x86 kernels gave the shipped model's outputs to
the last bit (the sums in another order could differ in the last bits elsewhere), and
`fuse_file` checks them to within 1e-5 before it writes. `unfuse_conv_pools` undoes it.

Why it pays: on x86, onnxruntime runs convolutions in blocks of 16 channels (AVX-512; 8 with
AVX2), so the shipped network's first convolution (4 filters at 384x288) filled a quarter of
each block and took a quarter of the whole network's time, and its full-resolution output
was written, reordered and pooled. Fused, it computes 16 filters at a quarter of the pixels.
Measured on one thread of a 2.0 GHz Xeon (Skylake-SP, AVX-512), the shipped network went from
18.1 to 13.4 ms median (interleaved runs); fusing a 16-filter layer as well gained nothing,
hence `max_filters`. A convolution whose output is also used elsewhere (a route) is left alone.
On ARM (a Raspberry Pi) onnxruntime has no such blocks: there the fused form does 16/9 of
those layers' multiply-adds (7 % more in the whole shipped network) and saves a full-size
pool; which wins there is not measured (`unfuse_file` gives the plain graph to compare).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companion.files import replacing

# The fused convolution's name: the original's with this suffix, so that its layer index
# ("/layers.N/") still maps it back to the cfg (export.import_onnx).
FUSED_SUFFIX = "_pool2x2"
# Fuse convolutions with fewer filters than onnxruntime's AVX-512 channel block (see above).
MAX_FUSED_FILTERS = 15
# Window positions (dy, dx) in the order of the fused convolution's filter groups.
_PHASES = ((0, 0), (0, 1), (1, 0), (1, 1))


def _attrs(node: Any) -> dict[str, Any]:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _is_plain_conv3x3(node: Any) -> bool:
    a = _attrs(node)
    return (
        list(a.get("kernel_shape", [])) == [3, 3]
        and list(a.get("strides", [1, 1])) == [1, 1]
        and list(a.get("pads", [0, 0, 0, 0])) == [1, 1, 1, 1]
        and list(a.get("dilations", [1, 1])) == [1, 1]
        and a.get("group", 1) == 1
        and a.get("auto_pad", b"NOTSET") in (b"NOTSET", "NOTSET")
    )


def _is_non_decreasing(node: Any) -> bool:
    if node.op_type == "Relu":
        return True
    return node.op_type == "LeakyRelu" and float(_attrs(node).get("alpha", 0.01)) >= 0.0


def _is_pool2x2(node: Any) -> bool:
    a = _attrs(node)
    return (
        node.op_type == "MaxPool"
        and len(node.output) == 1
        and list(a.get("kernel_shape", [])) == [2, 2]
        and list(a.get("strides", [1, 1])) == [2, 2]
        and list(a.get("pads", [0, 0, 0, 0])) == [0, 0, 0, 0]
        and list(a.get("dilations", [1, 1])) == [1, 1]
        and a.get("ceil_mode", 0) == 0
        and a.get("storage_order", 0) == 0
        and a.get("auto_pad", b"NOTSET") in (b"NOTSET", "NOTSET")
    )


def phase_kernels(
    weight: npt.ArrayLike, bias: npt.ArrayLike
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The fused convolution's (4F, C, 4, 4) weights and (4F,) bias for a 3x3 convolution's
    (F, C, 3, 3) weights and (F,) bias."""
    w = np.asarray(weight, dtype=np.float32)
    b = np.asarray(bias, dtype=np.float32).reshape(-1)
    if w.ndim != 4 or w.shape[2:] != (3, 3) or b.shape != (w.shape[0],):
        raise ValueError(f"need (F, C, 3, 3) weights and (F,) bias, got {w.shape}, {b.shape}")
    f, c = w.shape[:2]
    out = np.zeros((4 * f, c, 4, 4), dtype=np.float32)
    for p, (dy, dx) in enumerate(_PHASES):
        out[p * f : (p + 1) * f, :, dy : dy + 3, dx : dx + 3] = w
    return out, np.tile(b, 4)


def unphase_kernels(
    weight: npt.ArrayLike, bias: npt.ArrayLike
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The inverse of `phase_kernels`; `ValueError` where the weights are not of that form."""
    w = np.asarray(weight, dtype=np.float32)
    b = np.asarray(bias, dtype=np.float32).reshape(-1)
    if w.ndim != 4 or w.shape[2:] != (4, 4) or w.shape[0] % 4 or b.shape != (w.shape[0],):
        raise ValueError(f"not a fused 2x2-pool convolution: weights {w.shape}, bias {b.shape}")
    f = w.shape[0] // 4
    base, base_bias = w[:f, :, :3, :3], b[:f]
    again, again_bias = phase_kernels(base, base_bias)
    if not (np.array_equal(again, w) and np.array_equal(again_bias, b)):
        raise ValueError("not a fused 2x2-pool convolution: its filter groups differ")
    return np.ascontiguousarray(base), np.ascontiguousarray(base_bias)


def _opset(model: Any) -> int:
    return max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)


def _used_names(graph: Any) -> set[str]:
    """Every tensor name a node of `graph`, or of a subgraph of one, reads; and its outputs."""
    from onnx import AttributeProto

    used = {o.name for o in graph.output}
    for node in graph.node:
        used.update(node.input)
        for a in node.attribute:
            if a.type == AttributeProto.GRAPH:
                used |= _used_names(a.g)
            elif a.type == AttributeProto.GRAPHS:
                for g in a.graphs:
                    used |= _used_names(g)
    return used


def _replace_nodes(
    graph: Any, replace: dict[int, list[Any]], drop: set[int], removed: set[str]
) -> None:
    """Puts each replacement where its first node was, drops `drop`, and then the
    initializers and shape records of the `removed` tensors that nothing reads any more."""
    nodes = []
    for node in graph.node:
        if id(node) in replace:
            nodes.extend(replace[id(node)])
        elif id(node) not in drop:
            nodes.append(node)
    del graph.node[:]
    graph.node.extend(nodes)
    gone = removed - _used_names(graph)
    for field in (graph.initializer, graph.value_info):
        kept = [t for t in field if t.name not in gone]
        del field[:]
        field.extend(kept)


def _readers(graph: Any) -> tuple[Callable[[str], Any | None], set[str]]:
    """`only_reader(tensor)`: the one node that reads the tensor (None where no node or several
    do, or where it is a graph input or output); and the graph's input and output names."""
    readers: dict[str, list[Any]] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    boundary = {i.name for i in graph.input} | {o.name for o in graph.output}

    def only_reader(tensor: str) -> Any | None:
        found = readers.get(tensor, [])
        return found[0] if len(found) == 1 and tensor not in boundary else None

    return only_reader, boundary


def fuse_conv_pools(model: Any, *, max_filters: int = MAX_FUSED_FILTERS) -> list[str]:
    """Rewrites `model` (an `onnx.ModelProto`) in place as the module docstring says, for each
    chain of standard-domain nodes whose convolution has at most `max_filters` filters and
    float32 weights (and bias) held as initializers, and whose intermediate outputs nothing
    else uses. Returns the names of the convolutions fused, in graph order; none below
    opset 13 (the two-input Split)."""
    from onnx import TensorProto, helper, numpy_helper

    if _opset(model) < 13:
        return []
    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    only_user, boundary = _readers(graph)

    def constant(name: str) -> bool:  # a float32 initializer that is no graph input
        t = inits.get(name)
        return t is not None and t.data_type == TensorProto.FLOAT and name not in boundary

    fused: list[str] = []
    replace: dict[int, list[Any]] = {}  # id(conv node) -> its replacement
    drop: set[int] = set()
    removed: set[str] = set()
    for conv in graph.node:
        if conv.op_type != "Conv" or conv.domain not in ("", "ai.onnx"):
            continue
        has_bias = len(conv.input) > 2 and bool(conv.input[2])
        if not (_is_plain_conv3x3(conv) and constant(conv.input[1])):
            continue
        if has_bias and not constant(conv.input[2]):
            continue
        act = only_user(conv.output[0])
        if act is None or act.domain not in ("", "ai.onnx") or not _is_non_decreasing(act):
            continue
        pool = only_user(act.output[0])
        if pool is None or pool.domain not in ("", "ai.onnx") or not _is_pool2x2(pool):
            continue
        w = numpy_helper.to_array(inits[conv.input[1]])
        if w.shape[0] > max_filters:
            continue
        b = numpy_helper.to_array(inits[conv.input[2]]) if has_bias else np.zeros(w.shape[0])
        w4, b4 = phase_kernels(w, b)
        name = conv.name or conv.output[0]
        base = f"{conv.output[0]}{FUSED_SUFFIX}"  # tensor names: outputs are unique
        w_name, b_name, split_name = (f"{base}/{k}" for k in ("W", "B", "split"))
        graph.initializer.extend(
            [
                numpy_helper.from_array(w4, w_name),
                numpy_helper.from_array(b4, b_name),
                numpy_helper.from_array(np.full(4, w.shape[0], dtype=np.int64), split_name),
            ]
        )
        pre, post = f"{base}/conv", f"{base}/act"
        groups = [f"{base}/group{p}" for p in range(len(_PHASES))]
        replace[id(conv)] = [
            helper.make_node(
                "Conv",
                [conv.input[0], w_name, b_name],
                [pre],
                name=f"{name}{FUSED_SUFFIX}",
                kernel_shape=[4, 4],
                strides=[2, 2],
                pads=[1, 1, 1, 1],
            ),
            helper.make_node(act.op_type, [pre], [post], name=act.name, **_attrs(act)),
            helper.make_node(
                "Split", [post, split_name], groups, name=f"{name}{FUSED_SUFFIX}/Split", axis=1
            ),
            helper.make_node("Max", groups, [pool.output[0]], name=pool.name),
        ]
        drop.update((id(act), id(pool)))
        removed.update((*conv.input[1:], conv.output[0], act.output[0]))
        fused.append(name)
    if fused:
        # Each replacement sits where its convolution was: it reads only the convolution's
        # input and yields the pool's output, which nothing before the pool can have read.
        _replace_nodes(graph, replace, drop, removed)
    return fused


def unfuse_conv_pools(model: Any) -> list[str]:
    """The inverse of `fuse_conv_pools`, in place: each fused stage becomes its `Conv 3x3 ->
    activation -> MaxPool 2x2` again (to compare the two on a machine, an ARM board for
    example). Returns the names of the convolutions restored, in graph order."""
    from onnx import helper, numpy_helper

    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    only_user, boundary = _readers(graph)

    taken = _used_names(graph) | {t.name for t in graph.initializer} | boundary
    taken |= {o for node in graph.node for o in node.output}
    restored: list[str] = []
    replace: dict[int, list[Any]] = {}
    drop: set[int] = set()
    removed: set[str] = set()
    for conv in graph.node:
        if conv.op_type != "Conv" or not conv.name.endswith(FUSED_SUFFIX):
            continue
        act = only_user(conv.output[0])
        split = only_user(act.output[0]) if act is not None else None
        if act is None or split is None or split.op_type != "Split":
            continue
        maxes = [only_user(g) for g in split.output]
        top = maxes[0]
        if top is None or top.op_type != "Max" or any(m is not top for m in maxes):
            continue
        if sorted(top.input) != sorted(split.output) or len(conv.input) < 3:
            continue
        if conv.input[1] not in inits or conv.input[2] not in inits:
            continue
        w, b = unphase_kernels(
            numpy_helper.to_array(inits[conv.input[1]]),
            numpy_helper.to_array(inits[conv.input[2]]),
        )
        name = conv.name[: -len(FUSED_SUFFIX)]
        # the convolution's output gets its name from before the fusion back, where it is free
        base = conv.output[0].removesuffix(f"{FUSED_SUFFIX}/conv")
        if base == conv.output[0] or base in taken:
            base = f"{conv.output[0]}/unfused"
        w_name, b_name = f"{base}/W", f"{base}/B"
        graph.initializer.extend(
            [numpy_helper.from_array(w, w_name), numpy_helper.from_array(b, b_name)]
        )
        replace[id(conv)] = [
            helper.make_node(
                "Conv",
                [conv.input[0], w_name, b_name],
                [base],
                name=name,
                kernel_shape=[3, 3],
                strides=[1, 1],
                pads=[1, 1, 1, 1],
            ),
            helper.make_node(act.op_type, [base], [f"{base}/act"], name=act.name, **_attrs(act)),
            helper.make_node(
                "MaxPool",
                [f"{base}/act"],
                [top.output[0]],
                name=top.name,
                kernel_shape=[2, 2],
                strides=[2, 2],
            ),
        ]
        drop.update((id(act), id(split), id(top)))
        removed.update((*conv.input[1:], *split.input[1:], conv.output[0], act.output[0]))
        removed.update(split.output)
        restored.append(name)
    if restored:
        _replace_nodes(graph, replace, drop, removed)
    return restored


def fused_convolutions(model: Any) -> list[str]:
    """The names of the convolutions `fuse_conv_pools` fused in `model`, in graph order."""
    return [
        n.name[: -len(FUSED_SUFFIX)]
        for n in model.graph.node
        if n.op_type == "Conv" and n.name.endswith(FUSED_SUFFIX)
    ]


def _run(model: Any, x: npt.NDArray[np.float32]) -> Sequence[npt.NDArray[Any]]:
    import onnxruntime as ort

    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {session.get_inputs()[0].name: x})  # type: ignore[no-any-return]


def _rewrite_file(src: Path | str, dst: Path | str | None, rewrite: Any) -> list[str]:
    import onnx

    src = Path(src)
    original = onnx.load(str(src))
    model = onnx.load(str(src))
    if len(original.graph.input) != 1:
        raise ValueError(
            f"{src}: the graph must have one input, it has {len(original.graph.input)}"
        )
    dims = original.graph.input[0].type.tensor_type.shape.dim
    if not dims or any(d.dim_value <= 0 for d in dims):
        raise ValueError(f"{src}: the input shape must be static")
    changed = rewrite(model)
    x = np.random.default_rng(0).random([d.dim_value for d in dims], dtype=np.float32)
    try:
        onnx.checker.check_model(model)
        before, after = _run(original, x), _run(model, x)
    except Exception as exc:  # onnx and onnxruntime raise their own untyped errors
        raise ValueError(f"{src}: the rewritten graph does not run: {exc}") from exc
    for a, b in zip(before, after, strict=True):
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-5, atol=1e-5):
            raise ValueError(f"{src}: the rewritten graph computes something else")
    with replacing(Path(dst) if dst is not None else Path(src)) as tmp:
        onnx.save(model, str(tmp))
    return list(changed)


def fuse_file(
    src: Path | str, dst: Path | str | None = None, *, max_filters: int = MAX_FUSED_FILTERS
) -> list[str]:
    """`fuse_conv_pools` on an ONNX file (one input, of static shape), written to `dst`
    (default: in place) only after onnxruntime gave the same outputs as the original, to
    within 1e-5, on a random input; `ValueError` otherwise, with nothing written. Returns the
    names of the convolutions fused."""
    return _rewrite_file(src, dst, lambda m: fuse_conv_pools(m, max_filters=max_filters))


def unfuse_file(src: Path | str, dst: Path | str | None = None) -> list[str]:
    """`unfuse_conv_pools` on an ONNX file, checked and written as `fuse_file` does. Returns
    the names of the convolutions restored. For example, the shipped network's plain form:
    `unfuse_file(shipped_model_path(), "helipad-plain.onnx")` (copy the card beside it)."""
    return _rewrite_file(src, dst, unfuse_conv_pools)
