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
    unphase_kernels,
)

MODELS = Path(__file__).resolve().parents[2] / "companion" / "vision" / "models"


def _chain_model(
    height: int,
    width: int,
    filters: tuple[int, ...] = (4, 20),
    *,
    act: str = "LeakyRelu",
    alpha: float = 0.1,
    pool_strides: tuple[int, int] = (2, 2),
    conv_strides: tuple[int, int] = (1, 1),
    expose_first_act: bool = False,
    bias: bool = True,
) -> Any:
    """Conv 3x3 -> activation -> MaxPool stages, one per entry of `filters`."""
    rng = np.random.default_rng(3)
    nodes, inits, channels, x = [], [], 3, "images"
    for i, f in enumerate(filters):
        w = rng.normal(0, 0.5, (f, channels, 3, 3)).astype(np.float32)
        inits.append(numpy_helper.from_array(w, f"w{i}"))
        inputs = [x, f"w{i}"]
        if bias:
            inits.append(numpy_helper.from_array(rng.normal(0, 0.5, f).astype(np.float32), f"b{i}"))
            inputs.append(f"b{i}")
        nodes.append(
            helper.make_node(
                "Conv",
                inputs,
                [f"c{i}"],
                name=f"/layers.{2 * i}/conv/Conv",
                kernel_shape=[3, 3],
                pads=[1, 1, 1, 1],
                strides=list(conv_strides),
            )
        )
        attrs: dict[str, Any] = {"alpha": alpha} if act == "LeakyRelu" else {}
        nodes.append(
            helper.make_node(act, [f"c{i}"], [f"a{i}"], name=f"/layers.{2 * i}/act", **attrs)
        )
        nodes.append(
            helper.make_node(
                "MaxPool",
                [f"a{i}"],
                [f"p{i}"],
                name=f"/layers.{2 * i + 1}/MaxPool",
                kernel_shape=[2, 2],
                strides=list(pool_strides),
            )
        )
        x, channels = f"p{i}", f
    outputs = [helper.make_tensor_value_info(x, TensorProto.FLOAT, ["n", "c", "h", "w"])]
    if expose_first_act:
        outputs.append(helper.make_tensor_value_info("a0", TensorProto.FLOAT, ["n", "c", "h", "w"]))
    g = helper.make_graph(
        nodes,
        "chain",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, height, width])],
        outputs,
        inits,
    )
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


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
        *(f"/layers.0/conv/Conv_pool2x2/{k}" for k in ("W", "B", "split")),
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


@pytest.mark.parametrize(
    "kwargs",
    [
        {"expose_first_act": True},  # the activation is used elsewhere too
        {"alpha": -0.5},  # not monotonic: max and activation do not commute
        {"act": "Sigmoid"},  # not one the fusion knows
        {"pool_strides": (1, 1)},
        {"conv_strides": (2, 2)},
    ],
)
def test_chains_that_are_not_the_pattern_are_left_alone(kwargs: dict[str, Any]) -> None:
    model = _chain_model(16, 16, (4,), **kwargs)
    before = model.SerializeToString()
    assert fuse_conv_pools(model) == []
    assert model.SerializeToString() == before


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
