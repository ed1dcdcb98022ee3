"""The exact convolution + pool fusion of exported graphs (`companion.vision.training.graph`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from companion.vision.training import graph as graph_mod  # noqa: E402
from companion.vision.training.graph import (  # noqa: E402
    fuse_conv_pools,
    fuse_file,
    fused_convolutions,
    phase_kernels,
    unfuse_conv_pools,
    unfuse_file,
    unphase_kernels,
)

FUSED = graph_mod.FUSED_SUFFIX
MODELS = Path(__file__).resolve().parents[2] / "companion" / "vision" / "models"


def _chain_model(
    height: int,
    width: int,
    filters: tuple[int, ...] = (4, 20),
    *,
    act: str = "LeakyRelu",
    alpha: float = 0.1,
    conv_attrs: dict[str, Any] | None = None,
    pool_attrs: dict[str, Any] | None = None,
    expose: str | None = None,
    bias: bool = True,
    names: str = "/layers.{i}",
    opset: int = 17,
) -> Any:
    """Conv 3x3 -> activation -> MaxPool stages, one per entry of `filters`; `expose` names a
    tensor that is also a graph output (an intermediate one that something else reads)."""
    rng = np.random.default_rng(3)
    nodes, inits, channels, x = [], [], 3, "images"
    for i, f in enumerate(filters):
        group = int((conv_attrs or {}).get("group", 1))
        w = rng.normal(0, 0.5, (f, channels // group, 3, 3)).astype(np.float32)
        inits.append(numpy_helper.from_array(w, f"w{i}"))
        inputs = [x, f"w{i}"]
        if bias:
            inits.append(numpy_helper.from_array(rng.normal(0, 0.5, f).astype(np.float32), f"b{i}"))
            inputs.append(f"b{i}")
        prefix = names.format(i=2 * i)
        c_attrs = {"kernel_shape": [3, 3], "pads": [1, 1, 1, 1], **(conv_attrs or {})}
        nodes.append(
            helper.make_node("Conv", inputs, [f"c{i}"], name=f"{prefix}/conv/Conv", **c_attrs)
        )
        attrs: dict[str, Any] = {"alpha": alpha} if act == "LeakyRelu" else {}
        nodes.append(helper.make_node(act, [f"c{i}"], [f"a{i}"], name=f"{prefix}/act", **attrs))
        p_attrs = {"kernel_shape": [2, 2], "strides": [2, 2], **(pool_attrs or {})}
        nodes.append(
            helper.make_node("MaxPool", [f"a{i}"], [f"p{i}"], name=f"{prefix}/MaxPool", **p_attrs)
        )
        x, channels = f"p{i}", f
    shape = ["n", "c", "h", "w"]
    outputs = [helper.make_tensor_value_info(x, TensorProto.FLOAT, shape)]
    if expose is not None:
        outputs.append(helper.make_tensor_value_info(expose, TensorProto.FLOAT, shape))
    g = helper.make_graph(
        nodes,
        "chain",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, height, width])],
        outputs,
        inits,
    )
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])


def _run(model: Any, x: np.ndarray) -> list[np.ndarray]:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return list(session.run(None, {"images": x}))


def test_phase_kernels_round_trip_and_an_altered_one_is_refused() -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=(5, 2, 3, 3)).astype(np.float32)
    b = rng.normal(size=5).astype(np.float32)
    w4, b4 = phase_kernels(w, b)
    assert w4.shape == (20, 2, 4, 4) and b4.shape == (20,)
    # filter group (dy, dx) = (1, 0): the 3x3 kernel one row down, zeros elsewhere
    np.testing.assert_array_equal(w4[10:15, :, 1:4, 0:3], w)
    assert not w4[10:15, :, 0, :].any() and not w4[10:15, :, :, 3].any()
    back_w, back_b = unphase_kernels(w4, b4)
    np.testing.assert_array_equal(back_w, w)
    np.testing.assert_array_equal(back_b, b)
    w4[7, 1, 0, 2] += 1.0  # group (0, 1) no longer the same kernel
    with pytest.raises(ValueError, match="groups differ"):
        unphase_kernels(w4, b4)
    with pytest.raises(ValueError, match="not a fused"):
        unphase_kernels(w, b)


@pytest.mark.parametrize("size", [(32, 48), (31, 45)])
def test_fusion_computes_what_the_chain_did(size: tuple[int, int]) -> None:
    # odd sizes too: the pool drops the last row and column, and so does the fused stride
    original = _chain_model(*size)
    model = _chain_model(*size)
    assert fuse_conv_pools(model) == ["/layers.0/conv/Conv"]  # 20 filters: left alone
    onnx.checker.check_model(model)
    ops = [n.op_type for n in model.graph.node]
    assert ops == ["Conv", "LeakyRelu", "Split", "Max", "Conv", "LeakyRelu", "MaxPool"]
    assert {i.name for i in model.graph.initializer} == {
        "w1",
        "b1",
        *(f"c0_pool2x2/{k}" for k in ("W", "B", "split")),  # named by the output
    }
    assert fused_convolutions(model) == ["/layers.0/conv/Conv"]
    x = np.random.default_rng(1).normal(size=(1, 3, *size)).astype(np.float32)
    (want,), (got,) = _run(original, x), _run(model, x)
    assert got.shape == want.shape == (1, 20, size[0] // 4, size[1] // 4)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    wider = _chain_model(*size)
    assert fuse_conv_pools(wider, max_filters=20) == ["/layers.0/conv/Conv", "/layers.2/conv/Conv"]
    np.testing.assert_allclose(_run(wider, x)[0], want, rtol=1e-5, atol=1e-5)


def test_a_relu_chain_without_bias_is_fused() -> None:
    original = _chain_model(16, 16, (6,), act="Relu", bias=False)
    model = _chain_model(16, 16, (6,), act="Relu", bias=False)
    assert fuse_conv_pools(model) == ["/layers.0/conv/Conv"]
    x = np.random.default_rng(2).normal(size=(1, 3, 16, 16)).astype(np.float32)
    np.testing.assert_allclose(_run(model, x)[0], _run(original, x)[0], rtol=1e-5, atol=1e-5)


def _weights_as_graph_inputs(m: Any) -> None:  # old exporters' keep_initializers_as_inputs
    m.graph.input.extend(
        helper.make_tensor_value_info(t.name, TensorProto.FLOAT, list(t.dims))
        for t in m.graph.initializer
    )


def _half_weights(m: Any) -> None:
    w = m.graph.initializer[0]
    w.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(w).astype(np.float16), w.name))


def _other_domain(m: Any) -> None:
    m.graph.node[0].domain = "com.example"


@pytest.mark.parametrize(
    ("kwargs", "edit"),
    [
        ({"expose": "c0"}, None),  # the convolution's output is read elsewhere (a route)
        ({"expose": "a0"}, None),  # so is the activation's
        ({"alpha": -0.5}, None),  # not monotonic: max and activation do not commute
        ({"act": "Sigmoid"}, None),  # not one the fusion knows
        ({"pool_attrs": {"strides": [1, 1]}}, None),
        ({"pool_attrs": {"pads": [0, 0, 1, 1]}}, None),
        ({"pool_attrs": {"ceil_mode": 1}}, None),
        ({"pool_attrs": {"dilations": [2, 2]}}, None),
        ({"pool_attrs": {"auto_pad": "SAME_UPPER"}}, None),
        ({"conv_attrs": {"strides": [2, 2]}}, None),
        ({"conv_attrs": {"dilations": [2, 2]}}, None),
        ({"conv_attrs": {"group": 3}, "filters": (6,)}, None),
        ({"conv_attrs": {"pads": [0, 0, 0, 0]}}, None),
        ({"opset": 11}, None),  # Split takes its sizes as an input from opset 13
        ({}, _weights_as_graph_inputs),  # weights a caller may replace
        ({}, _half_weights),
        ({}, _other_domain),
    ],
)
def test_chains_that_are_not_the_pattern_are_left_alone(kwargs: dict[str, Any], edit: Any) -> None:
    kwargs = {"filters": (4,), **kwargs}
    model = _chain_model(16, 16, **kwargs)
    if edit is not None:
        edit(model)
    before = model.SerializeToString()
    assert fuse_conv_pools(model) == []
    assert model.SerializeToString() == before


def test_stages_with_the_same_node_names_get_tensors_of_their_own() -> None:
    # ONNX allows repeated node names (onnxruntime does not), so names come from outputs
    model = _chain_model(32, 32, (4, 8), names="/stage")
    assert fuse_conv_pools(model) == ["/stage/conv/Conv", "/stage/conv/Conv"]
    onnx.checker.check_model(model, full_check=True)
    names = [i.name for i in model.graph.initializer]
    assert len(names) == len(set(names)) == 6
    assert unfuse_conv_pools(model) == ["/stage/conv/Conv", "/stage/conv/Conv"]
    onnx.checker.check_model(model, full_check=True)
    assert [n.op_type for n in model.graph.node] == ["Conv", "LeakyRelu", "MaxPool"] * 2


def test_fusion_and_its_inverse_leave_the_rest_of_the_graph_alone() -> None:
    original = _chain_model(32, 32, (4, 8))
    model = _chain_model(32, 32, (4, 8))
    model.graph.value_info.extend(onnx.shape_inference.infer_shapes(model).graph.value_info)
    model.graph.initializer.append(numpy_helper.from_array(np.ones(2, np.float32), "unused"))
    assert fuse_conv_pools(model) == ["/layers.0/conv/Conv", "/layers.2/conv/Conv"]
    onnx.checker.check_model(model, full_check=True)
    assert "unused" in {i.name for i in model.graph.initializer}  # not the fusion's to drop
    # no shape records left for the tensors that went away, the others kept
    recorded = {v.name for v in model.graph.value_info}
    assert not recorded & {"c0", "a0", "c1", "a1"} and {"p0"} <= recorded
    x = np.random.default_rng(5).normal(size=(1, 3, 32, 32)).astype(np.float32)
    (want,) = _run(original, x)
    np.testing.assert_allclose(_run(model, x)[0], want, rtol=1e-5, atol=1e-5)

    assert unfuse_conv_pools(model) == ["/layers.0/conv/Conv", "/layers.2/conv/Conv"]
    onnx.checker.check_model(model, full_check=True)
    assert [n.op_type for n in model.graph.node] == ["Conv", "LeakyRelu", "MaxPool"] * 2
    assert [n.name for n in model.graph.node] == [n.name for n in original.graph.node]
    assert fused_convolutions(model) == []
    assert all(FUSED not in i.name for i in model.graph.initializer)
    np.testing.assert_allclose(_run(model, x)[0], want, rtol=1e-5, atol=1e-5)


def test_fuse_file_checks_before_it_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = tmp_path / "m.onnx"
    onnx.save(_chain_model(16, 24), str(src))
    out = tmp_path / "fused.onnx"
    assert fuse_file(src, out) == ["/layers.0/conv/Conv"]
    assert fused_convolutions(onnx.load(str(out))) == ["/layers.0/conv/Conv"]
    assert fused_convolutions(onnx.load(str(src))) == []  # the source untouched

    def wrong(w: Any, b: Any) -> Any:
        w4, b4 = phase_kernels(w, b)
        return w4[::-1].copy(), b4  # filter groups (and filters) in the wrong order

    monkeypatch.setattr(graph_mod, "phase_kernels", wrong)
    with pytest.raises(ValueError, match="computes something else"):
        fuse_file(src, tmp_path / "bad.onnx")
    assert not (tmp_path / "bad.onnx").exists()

    dynamic = _chain_model(16, 24)
    dynamic.graph.input[0].type.tensor_type.shape.dim[2].dim_param = "h"
    onnx.save(dynamic, str(tmp_path / "dyn.onnx"))
    with pytest.raises(ValueError, match="static"):
        fuse_file(tmp_path / "dyn.onnx")


def test_the_shipped_model_is_fused_as_its_card_says() -> None:
    path = MODELS / "helipad.onnx"
    if not path.is_file():
        pytest.skip("the shipped model is not built yet")
    card = json.loads(path.with_suffix(".json").read_text())
    fused = fused_convolutions(onnx.load(str(path)))
    assert fused and card["graph"]["fused_conv_pools"] == fused
    model = onnx.load(str(path))
    assert fuse_conv_pools(model) == []  # nothing left to fuse


def test_the_shipped_model_unfuses_to_a_plain_graph_with_the_same_outputs(tmp_path: Path) -> None:
    path = MODELS / "helipad.onnx"
    if not path.is_file():
        pytest.skip("the shipped model is not built yet")
    plain = tmp_path / "plain.onnx"
    fused = fused_convolutions(onnx.load(str(path)))
    assert unfuse_file(path, plain) == fused  # unfuse_file compares outputs before writing
    model = onnx.load(str(plain))
    assert fused_convolutions(model) == []
    assert [n.op_type for n in model.graph.node[:3]] == ["Conv", "LeakyRelu", "MaxPool"]
    assert fuse_file(plain, tmp_path / "again.onnx") == fused
