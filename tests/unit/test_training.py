"""vision.training: cfg parser, anchors, splits, a seconds-long training run, ONNX export."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from companion.vision.training.anchors import kmeans_anchors, mean_best_iou  # noqa: E402
from companion.vision.training.data import (  # noqa: E402
    PAD_VALUE,
    Augment,
    DatasetError,
    Sample,
    augment,
    dataset_name,
    dataset_pairs,
    load_sample,
    load_samples,
    scale_boxes,
)
from companion.vision.training.loss import LossWeights, YoloLoss  # noqa: E402
from companion.vision.training.metrics import (  # noqa: E402
    decode_heads,
    detection_metrics,
    nms,
)
from companion.vision.training.model import (  # noqa: E402
    CfgError,
    YoloHead,
    build_model,
    builtin_cfgs,
)
from companion.vision.training.splits import real_images, split_of  # noqa: E402

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"

TINY_CFG = """
[net]
width=64
height=64
[convolutional]
batch_normalize=1
filters=4
size=3
stride=1
pad=1
activation=leaky
[maxpool]
size=2
stride=2
[convolutional]
batch_normalize=1
filters=8
size=3
stride=1
pad=1
activation=leaky
[maxpool]
size=2
stride=2
[convolutional]
batch_normalize=1
filters=8
size=3
stride=1
pad=1
activation=leaky
[maxpool]
size=2
stride=2
[convolutional]
filters=12
size=1
activation=linear
[yolo]
mask=2,3
anchors=4,4, 8,8, 16,16, 32,32
classes=1
num=4
[route]
layers=-3
[upsample]
stride=2
[route]
layers=-1, 4
[convolutional]
filters=12
size=1
activation=linear
[yolo]
mask=0,1
anchors=4,4, 8,8, 16,16, 32,32
classes=1
num=4
"""


def test_paper_topology() -> None:
    model = build_model("yolov3-tiny-3l.cfg").eval()
    assert (model.width, model.height) == (416, 416)
    assert len(model.layers) == 31
    assert model.types.count("convolutional") == 16  # 7 in the backbone, 3 per head
    assert model.types.count("yolo") == 3
    assert model.strides == [32, 16, 8]
    assert [len(a) for a in model.anchors] == [2, 2, 2]
    with torch.no_grad():
        outs = model(torch.zeros(1, 3, 416, 416))
    assert [tuple(o.shape) for o in outs] == [(1, 12, 13, 13), (1, 12, 26, 26), (1, 12, 52, 52)]


@pytest.mark.parametrize(
    "name",
    [
        "helipad-tiny-3l-s.cfg",
        "helipad-tiny-3l-xs.cfg",
        "helipad-tiny-3l-m.cfg",
        "helipad-tiny-3l-m-dw.cfg",
    ],
)
def test_slim_variants_keep_the_topology(name: str) -> None:
    model = build_model(name, width=320, height=256)
    with torch.no_grad():
        outs = model.eval()(torch.zeros(1, 3, 256, 320))
    assert [tuple(o.shape) for o in outs] == [(1, 12, 8, 10), (1, 12, 16, 20), (1, 12, 32, 40)]
    assert sum(p.numel() for p in model.parameters()) < 1_000_000  # fits the 4 MB budget


def test_scale_x_y_is_read_from_the_cfg_and_kept_by_set_anchors() -> None:
    model = build_model("helipad-tiny-3l-m.cfg", width=384, height=288)
    assert [h.xy_scale for h in model.heads] == [2.0, 2.0, 2.0]
    model.set_anchors([(float(k), float(k)) for k in range(10, 70, 10)])
    assert [h.xy_scale for h in model.heads] == [2.0, 2.0, 2.0]
    assert [h.xy_scale for h in build_model(TINY_CFG).heads] == [1.0, 1.0]
    with pytest.raises(CfgError, match="scale_x_y"):
        build_model(TINY_CFG.replace("classes=1", "classes=1\nscale_x_y=0.5", 1))
    with pytest.raises(CfgError, match="not a number"):
        build_model(TINY_CFG.replace("classes=1", "classes=1\nscale_x_y=two", 1))


def test_neighbour_cells_are_positives_only_with_xy_scale_2() -> None:
    # One box whose centre sits in the lower-right quarter of cell (2, 1): with scale_x_y = 2
    # the cells to its right and below are trained as positives too, so they score high.
    torch.manual_seed(0)
    for scale, expected in ((1.0, {(2, 1)}), (2.0, {(2, 1), (3, 1), (2, 2)})):
        head = YoloHead(layer=0, stride=8, anchors=((16.0, 16.0),), classes=1, xy_scale=scale)
        raw = torch.zeros(1, 6, 5, 6, requires_grad=True)
        target = torch.tensor([[0, 0, 2.7 * 8, 1.8 * 8, 16.0, 16.0]])
        loss = YoloLoss([head], LossWeights(balance=((8, 1.0),)))
        opt = torch.optim.Adam([raw], lr=0.1)
        for _ in range(150):
            opt.zero_grad()
            loss([raw], target)[0].backward()
            opt.step()
        obj = torch.sigmoid(raw.detach()[0, 4])
        hot = {(int(x), int(y)) for y, x in zip(*np.nonzero(obj.numpy() > 0.5), strict=True)}
        assert hot == expected


def test_shipped_cfgs_listed() -> None:
    assert {"yolov3-tiny-3l.cfg", "helipad-tiny-3l-s.cfg"} <= set(builtin_cfgs())


def test_cfg_errors() -> None:
    with pytest.raises(CfgError, match=r"\[net\]"):
        build_model("[convolutional]\nfilters=4\n")
    with pytest.raises(CfgError, match="filters"):
        build_model(TINY_CFG.replace("filters=12", "filters=10", 1))
    with pytest.raises(CfgError, match="multiple"):
        build_model(TINY_CFG, width=60)
    # each once a traceback (IndexError, ZeroDivisionError), a mask silently wrapping round,
    # or a network that built and failed at its first forward pass, after the rendering; a
    # stock Darknet cfg's 80 classes trained, and the runtime refused the model
    for old, new, message in (
        ("mask=2,3", "mask=2,4", "mask refers past the anchors"),
        ("mask=2,3", "mask=-1,3", "mask refers past the anchors"),
        ("size=2\nstride=2", "size=2\nstride=0", r"\[maxpool\] stride=0 must be >= 1"),
        ("size=3\nstride=1", "size=3\nstride=0", r"\[convolutional\] stride=0 must be >= 1"),
        ("filters=4\nsize=3", "filters=4\nsize=0", r"\[convolutional\] size=0 must be >= 1"),
        ("filters=4\n", "filters=0\n", r"\[convolutional\] filters=0 must be >= 1"),
        ("[upsample]\nstride=2", "[upsample]\nstride=0", r"\[upsample\] stride=0 must be"),
        ("height=64\n", "height=64\nchannels=1\n", r"channels=1: the frames have 3"),
        ("classes=1", "classes=80", "classes=80: companion detects one class"),
    ):
        assert old in TINY_CFG, old
        with pytest.raises(CfgError, match=message):
            build_model(TINY_CFG.replace(old, new, 1))


def test_groups_make_a_depthwise_convolution() -> None:
    # The second convolution (8 filters, 3x3) as a depthwise one: each filter sees one channel.
    text = TINY_CFG.replace("filters=8\nsize=3", "filters=8\nsize=3\ngroups=8", 1)
    text = text.replace("filters=4", "filters=8", 1)
    model = build_model(text).eval()
    conv = model.layers[2].conv
    assert conv.groups == 8 and tuple(conv.weight.shape) == (8, 1, 3, 3)
    x = torch.randn(1, 8, 6, 6)
    with torch.no_grad():
        per_channel = torch.cat(
            [
                torch.nn.functional.conv2d(x[:, c : c + 1], conv.weight[c : c + 1], padding=1)
                for c in range(8)
            ],
            1,
        )
        np.testing.assert_allclose(conv(x).numpy(), per_channel.numpy(), atol=1e-6)
    with pytest.raises(CfgError, match="groups=3 must divide"):
        build_model(TINY_CFG.replace("filters=8\nsize=3", "filters=8\nsize=3\ngroups=3", 1))


def test_set_anchors_gives_the_largest_to_the_coarsest_head() -> None:
    model = build_model(TINY_CFG)
    model.set_anchors([(30.0, 30.0), (2.0, 3.0), (10.0, 10.0), (5.0, 5.0)])
    assert model.strides == [8, 4]
    assert model.anchors == [((10.0, 10.0), (30.0, 30.0)), ((2.0, 3.0), (5.0, 5.0))]


def test_kmeans_anchors_find_clusters() -> None:
    rng = np.random.default_rng(0)
    centres = np.array([[10, 12], [30, 30], [60, 40], [120, 150]], float)
    wh = np.vstack([c * rng.uniform(0.95, 1.05, (50, 2)) for c in centres])
    anchors = kmeans_anchors(wh, 4, seed=1)
    np.testing.assert_allclose(anchors, centres, rtol=0.06)
    assert mean_best_iou(wh, anchors) > 0.9
    with pytest.raises(ValueError, match="distinct"):
        kmeans_anchors(np.ones((10, 2)), 3)


def test_decode_follows_the_contract() -> None:
    head = np.zeros((12, 2, 3))
    head[4] = -20.0  # objectness off everywhere...
    head[10] = -20.0
    head[:, 1, 2] = [0.0, 0.0, np.log(2.0), 0.0, 20.0, 20.0] + [0.0] * 6  # ...but one cell
    dets = decode_heads([head], [16], [((10.0, 20.0), (5.0, 5.0))], conf=0.5)
    assert dets.shape == (1, 5)
    cx, cy = (0.5 + 2) * 16, (0.5 + 1) * 16
    np.testing.assert_allclose(dets[0, :4], [cx - 10, cy - 10, cx + 10, cy + 10])
    assert dets[0, 4] == pytest.approx(1.0)


def test_validation_metrics_are_the_benchmarks() -> None:
    truth = [np.array([[0, 0, 10, 10.0]]), np.zeros((0, 4))]
    perfect = [np.array([[0, 0, 10, 10, 0.9]]), np.zeros((0, 5))]
    assert detection_metrics(perfect, truth) == pytest.approx(
        {"map50": 1.0, "map50_95": 1.0, "median_iou": 1.0}
    )
    # a false positive ranked first halves the precision at full recall (all-points AP)
    fp_first = [np.array([[0, 0, 10, 10, 0.5]]), np.array([[50, 50, 60, 60, 0.9]])]
    assert detection_metrics(fp_first, truth)["map50"] == pytest.approx(0.5)
    # the median IoU is the top-scoring box's, not the best-overlapping one's
    two = [np.array([[0, 0, 10, 5, 0.9], [0, 0, 10, 9.2, 0.8]])]
    m = detection_metrics(two, truth[:1])
    assert m["median_iou"] == pytest.approx(0.5)
    assert m["map50"] == pytest.approx(1.0)
    # at IoU 0.55..0.9 only the second box matches, behind a false positive: AP 0.5 at those
    # eight thresholds, 1 at 0.5 and 0 at 0.95
    assert m["map50_95"] == pytest.approx((1.0 + 8 * 0.5) / 10)


def _tiny_model_that_finds_boxes() -> Any:
    """TINY_CFG's network, seeded, its objectness biased up: some cells of any frame pass
    the validation's score floor (0.001)."""
    torch.manual_seed(0)
    model = build_model(TINY_CFG).eval()
    with torch.no_grad():
        for layer in (6, 11):
            model.layers[layer][0].bias[4::6] += 4.0
    return model


def test_validation_runs_the_exported_graph_as_torch_would() -> None:
    """`predict` runs the network exported and in onnxruntime: the boxes torch's own forward
    pass decodes to, in float32 even inside a bfloat16 run, and a frame of another size than
    the network's is refused, not scored."""
    pytest.importorskip("onnxruntime")
    from companion.vision.training.data import to_chw_rgb
    from companion.vision.training.train import predict

    model = _tiny_model_that_finds_boxes()
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(3)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = predict(model, images)
    for image, dets in zip(images, got, strict=True):
        with torch.no_grad():
            heads = [h[0].numpy() for h in model(torch.from_numpy(to_chw_rgb(image)[None]))]
        want = nms(decode_heads(heads, model.strides, model.anchors, conf=0.001), 0.45)
        assert len(want) > 0 and dets.shape == want.shape
        np.testing.assert_allclose(dets, want, rtol=1e-4, atol=1e-3)
    assert model.training is False
    with pytest.raises(ValueError, match=r"image 1 has shape \(48, 64, 3\).*letterbox"):
        predict(model, [images[0], images[1][:48]])


def test_validation_in_worker_processes_finds_what_one_process_finds(
    process_pools: list[int],
) -> None:
    """`predict_sets` shares the frames out to forked processes where each has 64 or more:
    every frame's detections the same to the bit, in the sets' order; fewer frames stay in
    this process."""
    pytest.importorskip("onnxruntime")
    from companion.vision.training import parallel
    from companion.vision.training import train as train_module

    pools = process_pools
    model = _tiny_model_that_finds_boxes()
    rng = np.random.default_rng(2)
    sets = [
        [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(n)] for n in (70, 5, 91)
    ]
    alone = train_module.predict_sets(model, sets, workers=1)
    assert pools == []
    shared = train_module.predict_sets(model, sets, workers=2)
    assert pools == [2]
    assert [len(found) for found in shared] == [70, 5, 91]
    assert sum(len(d) for found in alone for d in found) > 166  # boxes to compare
    for found_alone, found_shared in zip(alone, shared, strict=True):
        for a, b in zip(found_alone, found_shared, strict=True):
            np.testing.assert_array_equal(a, b)
    assert len(train_module.predict_sets(model, [sets[0] + sets[2][:57]], workers=2)[0]) == 127
    assert pools == [2]  # 63 frames a worker: one process did them
    assert parallel._forked is None  # the frames are not held after the pass
    with pytest.raises(ValueError, match="workers must be at least 1, got 0"):
        train_module.predict_sets(model, sets, workers=0)


def test_network_input_is_rgb_scaled_to_one() -> None:
    from companion.vision.training.data import to_chw_rgb

    image = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    x = to_chw_rgb(image)
    assert x.shape == (3, 5, 7) and x.dtype == np.float32 and x.flags.c_contiguous
    np.testing.assert_array_equal(x, image[..., ::-1].transpose(2, 0, 1).astype(np.float32) / 255)


@pytest.mark.parametrize(("height", "expected"), [(95, 1.0), (90, 0.9), (70, 0.5), (60, 0.3)])
def test_map50_95_counts_a_box_at_every_threshold_it_meets(height: int, expected: float) -> None:
    """A box at IoU exactly 0.6, 0.7, 0.9 or 0.95 meets that threshold (COCO's ten, 0.50 to
    0.95): the thresholds were `np.arange(0.5, 0.96, 0.05)`, which drifts above them
    (0.9500000000000004), so each such box missed one (0.9 for 1.0 at 0.95, 0.2 for 0.3 at 0.6)."""
    from companion.vision.training.metrics import IOU_THRESHOLDS

    assert IOU_THRESHOLDS == (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)
    truth = [np.array([[0.0, 0.0, 100.0, 100.0]])]
    found = [np.array([[0.0, 0.0, 100.0, float(height), 0.9]])]  # IoU height / 100
    assert detection_metrics(found, truth)["map50_95"] == pytest.approx(expected)


def test_threshold_keeps_false_positives_within_the_allowance() -> None:
    from companion.vision.training.threshold import choose_threshold

    pad = np.array([[0, 0, 10, 10.0]])
    hit = np.array([[0, 0, 10, 10, 0.3], [30, 30, 40, 40, 0.2]])
    # 10 labelled frames found at 0.3 (each with a stray box at 0.2, so that F1 peaks just
    # above 0.2), and 2000 pad-free frames, three of them with a false
    # positive (0.9, 0.8, 0.7): an expected 1 per 1000 new frames lets one through (a new
    # frame passes the 2nd highest of 2000 with probability 2/2001), so it clears the second
    dets = [hit] * 10 + [np.array([[50, 50, 60, 60, s]]) for s in (0.9, 0.8, 0.7)]
    dets += [np.zeros((0, 5))] * 1997
    truths = [pad] * 10 + [np.zeros((0, 4))] * 2000
    t = choose_threshold(dets, truths, confidence=None)
    assert t == 0.801  # on the card's 0.001 grid, strictly above the excluded 0.8
    assert choose_threshold(dets, truths, fp_per_1000=0.5, confidence=None) == 0.901
    assert choose_threshold(dets, truths, fp_per_1000=1.5, confidence=None) == 0.701
    assert choose_threshold(dets, truths, fp_per_1000=2.0, confidence=None) == pytest.approx(0.21)
    # with fewer than 999 pad-free frames, 1 per 1000 lets none through
    assert choose_threshold(dets[:11], truths[:11], confidence=None) == 0.901
    # with 95 % confidence (the default), 2000 frames show 1 per 1000 with none let through
    # only (1 - 0.999^2000 = 0.86 < 0.95), so none is; 2 per 1000: 1 - 0.998^2000 = 0.98
    assert choose_threshold(dets, truths) == 0.901
    assert choose_threshold(dets, truths, fp_per_1000=2.0) == 0.901
    assert choose_threshold(dets, truths, fp_per_1000=3.0) == 0.801
    with pytest.raises(ValueError, match="fp_per_1000"):
        choose_threshold(dets, truths, fp_per_1000=-1.0)
    with pytest.raises(ValueError, match="confidence"):
        choose_threshold(dets, truths, confidence=1.0)


def test_a_threshold_at_its_cap_says_the_limit_is_not_met(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # pad-free frames with 20 boxes scored over the cap: the threshold stops at 0.995 and
    # lets them through, which the log and the card's rule say (the rule once claimed the
    # limit held, from the count of frames alone)
    from companion.vision.training.threshold import (
        THRESHOLD_CAP,
        choose_threshold,
        pad_free_false_positives,
        threshold_rule,
    )

    dets = [np.array([[0, 0, 10, 10, 0.99]])] + [np.array([[0, 0, 10, 10, 0.999]])] * 20
    dets += [np.zeros((0, 5))] * 3000
    truths = [np.array([[0, 0, 10, 10.0]])] + [np.zeros((0, 4))] * 3020
    t = choose_threshold(dets, truths)
    assert t == THRESHOLD_CAP
    assert "20 of the false positives on the 3020 pad-free" in caplog.text
    through = pad_free_false_positives(dets, truths, t)
    assert through == 20
    rule = threshold_rule(1.0, 3020, let_through=through)
    assert "20 of the false positives on the 3020 pad-free validation frames let through" in rule
    assert "where the rule allows 0: NOT MET" in rule and "(confidence 0.000)" in rule
    # within the rule: the count given is the count said, nothing more
    caplog.clear()
    dets[1:21] = [np.zeros((0, 5))] * 20
    t = choose_threshold(dets, truths)
    assert not caplog.text and pad_free_false_positives(dets, truths, t) == 0
    assert "NOT MET" not in threshold_rule(1.0, 3020, let_through=0)
    with pytest.raises(ValueError, match="finite"):
        choose_threshold(dets, truths, fp_per_1000=float("inf"), confidence=0.5)


def test_false_positives_allowed_follows_the_order_statistic() -> None:
    from companion.vision.training.threshold import false_positives_allowed, threshold_rule

    cases = {0: 0, 50: 0, 999: 0, 1050: 0, 1998: 0, 1999: 1, 2998: 1, 2999: 2}
    assert {n: false_positives_allowed(1.0, n, None) for n in cases} == cases
    assert false_positives_allowed(0.0, 3000, None) == 0
    assert threshold_rule(1.0, 3000, None).endswith(
        "for at most 1 expected false positive(s) per 1000 new pad-free frames: 2 of the false "
        "positives on the 3000 pad-free validation frames let through"
    )


def test_the_confident_allowance_is_the_beta_quantile_of_the_order_statistic() -> None:
    from scipy.stats import beta, betabinom

    from companion.vision.training.threshold import (
        false_positives_allowed,
        rate_confidence,
        threshold_rule,
    )

    # above the k-th highest of n, a new frame's chance of passing is Beta(k, n + 1 - k):
    # k = allowed + 1 is the largest k whose chance is within the rate with the confidence
    for n, rate, conf in [
        (3050, 1.0, 0.95),
        (10050, 1.0, 0.95),
        (10050, 1.0, 0.9),
        (20000, 2.0, 0.99),
    ]:
        k = false_positives_allowed(rate, n, conf) + 1
        assert beta(k, n + 1 - k).cdf(rate / 1000) >= conf > beta(k + 1, n - k).cdf(rate / 1000)
    assert false_positives_allowed(1.0, 10050) == 4  # against 9 for the expected rate
    # none let through reaches 0.95 from 2995 frames (1 - 0.999^n), one from 4742
    assert rate_confidence(1.0, 2994, 0) == pytest.approx(1 - 0.999**2994)
    assert rate_confidence(1.0, 2994, 0) < 0.95 <= rate_confidence(1.0, 2995, 0)
    assert false_positives_allowed(1.0, 4741) == 0 and false_positives_allowed(1.0, 4742) == 1
    assert rate_confidence(1.0, 3, 5) == 0.0  # more let through than there are frames
    assert false_positives_allowed(1.0, 0) == 0 and false_positives_allowed(0.0, 10050) == 0
    assert rate_confidence(0.0, 10050, 0) == 0.0  # a rate of 0 cannot be shown
    with pytest.raises(ValueError, match="confidence"):
        false_positives_allowed(1.0, 100, 0.0)
    with pytest.raises(ValueError, match="fp_per_1000"):
        false_positives_allowed(-1.0, 100)
    # by simulation: the 5th highest of 10050 uniform scores as the threshold, a new frame
    # passes it with chance 1 - u; that chance is within 1 / 1000 as often as said
    rng = np.random.default_rng(0)
    fifth = np.concatenate(
        [np.partition(rng.random((200, 10050)), -5, axis=1)[:, -5] for _ in range(10)]
    )
    assert np.mean(1 - fifth <= 0.001) == pytest.approx(rate_confidence(1.0, 10050, 4), abs=0.01)
    # and 1000 new frames then count at most 1 false positive as often as the beta-binomial says
    counts = rng.binomial(1000, 1 - fifth)
    assert np.mean(counts <= 1) == pytest.approx(betabinom(1000, 5, 10046).cdf(1), abs=0.02)
    assert threshold_rule(1.0, 10050).endswith(
        "for at most 1 false positive(s) per 1000 new pad-free frames with confidence 0.95: 4 "
        "of the false positives on the 10050 pad-free validation frames let through "
        "(confidence 0.972)"
    )


def test_augment_keeps_boxes_on_the_pad() -> None:
    img = np.full((100, 200, 3), 200, np.uint8)
    img[20:40, 150:190] = 0  # a dark pad: its box is where the pixels are dark
    sample = Sample(img, np.array([[150.0, 20.0, 190.0, 40.0]]), "t")
    rng = np.random.default_rng(4)
    checked = 0
    for _ in range(20):
        out, boxes = augment(rng, [sample], 0, (128, 96), Augment(mosaic=0.0, hsv=(0, 0, 0)))
        assert out.shape == (96, 128, 3)
        for x1, y1, x2, y2 in boxes:
            inner = out[int(y1) + 2 : int(y2) - 1, int(x1) + 2 : int(x2) - 1]
            if inner.size:
                assert inner.mean() < 30
                checked += 1
    assert checked >= 8  # 11 of the 20 draws keep a box big enough to look inside


def _centroid_px(img: np.ndarray) -> np.ndarray:
    w = img[:, :, 0].astype(np.float64) - PAD_VALUE  # the canvas and the floor are PAD_VALUE
    ys, xs = np.nonzero(w)
    return np.array([(xs * w[ys, xs]).sum(), (ys * w[ys, xs]).sum()]) / w[ys, xs].sum()


@pytest.mark.parametrize(("mosaic", "canvas"), [(0.0, (96, 96)), (1.0, (96, 96)), (0.0, (96, 67))])
def test_augment_moves_boxes_with_their_pixels(mosaic: float, canvas: tuple[int, int]) -> None:
    # A bright square's centre of intensity is its box's centre, in OpenCV's convention (the
    # centre of the top-left pixel is (0, 0)); after every flip, quarter turn, shift and the
    # mosaic's halving it must still be. (Flips once put the box a whole pixel off.) On the
    # 96x67 canvas a quarter-turned 80x60 sample no longer fits and is shrunk to 50x67 (the
    # two axes by 50/60 and 67/80).
    img = np.full((60, 80, 3), PAD_VALUE, np.uint8)
    img[20:30, 44:58] = 255
    sample = Sample(img, np.array([[43.5, 19.5, 57.5, 29.5]]), "t")
    aug = Augment(scale=(1.0, 1.0), mosaic=mosaic, hsv=(0, 0, 0), blur=0.0, gray=0.0)
    rng = np.random.default_rng(7)
    checked = 0
    w, h = (canvas[0] // 2, canvas[1] // 2) if mosaic else canvas
    for _ in range(60):
        out, boxes = augment(rng, [sample], 0, canvas, aug)
        b = boxes[:1]
        inside = len(b) and b[0, 0] >= 1 and b[0, 1] >= 1 and b[0, 2] <= w - 2 and b[0, 3] <= h - 2
        if len(boxes) != (4 if mosaic else 1) or not inside:
            continue  # a square shifted partly off the canvas: its centroid moved with the cut
        centre = (b[0, :2] + b[0, 2:]) / 2
        # to 0.03 px: an area resize at 50/60 and uint8 rounding move it by up to 0.015
        np.testing.assert_allclose(centre, _centroid_px(out[:h, :w]), atol=0.03)
        checked += 1
    assert checked >= 20


def test_resized_samples_keep_boxes_on_their_pixels(tmp_path: Path) -> None:
    import cv2

    # 641x359 into 384x288: 384x215, scales 384/641 and 215/359, which differ (by 0.05 px
    # at the square)
    img = np.full((359, 641, 3), PAD_VALUE, np.uint8)
    img[280:340, 500:572] = 255
    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), img)
    # the box's edges, normalised: pixels 500..571 span 499.5 .. 571.5
    (tmp_path / "labels" / "a.txt").write_text(
        f"0 {535.5 / 641} {309.5 / 359} {72 / 641} {60 / 359}\n"
    )
    sample = load_sample(
        tmp_path / "images" / "a.png", tmp_path / "labels" / "a.txt", (384, 288), "t"
    )
    assert sample.image.shape == (215, 384, 3)
    box = sample.boxes[0]
    np.testing.assert_allclose((box[:2] + box[2:]) / 2, _centroid_px(sample.image), atol=0.01)
    np.testing.assert_allclose(
        scale_boxes(np.array([[-0.5, -0.5, 639.5, 479.5]]), 0.6, 0.6),
        [[-0.5, -0.5, 383.5, 287.5]],
    )


def test_real_split_is_fixed_and_disjoint() -> None:
    assert split_of("yolo-mark-helipad", "20190926_125848_00000003") == split_of(
        "yolo-mark-helipad", "20190926_125848_00000005"
    )  # same block of 8 frames
    if not DATA.is_dir():
        pytest.skip(f"real data absent: {DATA}")
    parts = {s: {i.image for i in real_images(DATA, s)} for s in ("train", "val", "test")}
    assert all(parts.values())
    assert not parts["train"] & parts["test"] and not parts["val"] & parts["test"]
    assert sum(len(p) for p in parts.values()) == 324


def test_held_out_frames_beside_a_training_frame_are_named(tmp_path: Path) -> None:
    from companion.vision.training.splits import beside_training

    # session v0_: frames 0-7 train, 8-15 test, 16-23 val
    assert [split_of("yolo-mark-helipad", f"v0_{8 * b:08d}") for b in range(3)] == [
        "train",
        "test",
        "val",
    ]

    def session(root: Path, frames: range, missing: int | None = None) -> dict[int, Path]:
        source = root / "yolo-mark-helipad"
        for sub in ("images", "labels"):
            (source / sub).mkdir(parents=True)
        out = {}
        for k in frames:
            if k != missing:
                (source / "labels" / f"v0_{k:08d}.txt").write_text("0 0.5 0.5 0.1 0.1\n")
                out[k] = source / "images" / f"v0_{k:08d}.jpg"
                out[k].write_bytes(b"")
        return out

    # the test frame after the last training one (not the val frame after the last test one)
    v0 = session(tmp_path / "a", range(24))
    assert beside_training(tmp_path / "a") == {v0[8]}
    # nor where the training frame before it is missing
    session(tmp_path / "b", range(24), missing=7)
    assert beside_training(tmp_path / "b") == set()
    assert beside_training(tmp_path / "absent") == set()


def _yolo_folder(root: Path, n: int, seed: int = 0) -> Path:
    import cv2

    from companion.sim.scene import render_random_scene
    from companion.vision.camera import CameraModel
    from companion.vision.training.synth import yolo_label

    cam = CameraModel(fx=80.0, fy=80.0, cx=48.0, cy=32.0, width=96, height=64)
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    rng = np.random.default_rng(seed)
    for i in range(n):
        scene = render_random_scene(rng, cam, pad_free=i == 0)
        cv2.imwrite(str(root / "images" / f"{i}.jpg"), scene.image_bgr)
        (root / "labels" / f"{i}.txt").write_text(yolo_label(scene))
    return root


def _six_frames_and_tiny_cfg(tmp_path: Path) -> tuple[Path, Path]:
    """A YOLO folder of six rendered frames (the first pad-free) and the tiny cfg's file."""
    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    return _yolo_folder(tmp_path / "data", 6), cfg_file


def _tiny_train_config(cfg: Path, data: Path, **overrides: Any) -> Any:
    """A seconds-long training configuration: 64x64 inputs, one thread, `data` to train and
    validate on."""
    from companion.vision.training.train import TrainConfig

    settings: dict[str, Any] = {"width": 64, "height": 64, "batch": 4, "threads": 1}
    settings |= {"train_dirs": (str(data),), "val_dirs": (str(data),)}
    return TrainConfig(cfg=str(cfg), **(settings | overrides))


def _fake_clock(monkeypatch: pytest.MonkeyPatch, *readings: float) -> None:
    """The training loop's `time.monotonic` gives `readings`, one a call."""
    import types

    from companion.vision.training import train as train_module

    it = iter(readings)
    monkeypatch.setattr(train_module, "time", types.SimpleNamespace(monotonic=lambda: next(it)))


def test_a_time_limit_keeps_the_warm_up_and_refuses_a_run_it_left_no_step(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The clock of --time-limit-min started before the data was read: loading that took 60 %
    # of the limit put the first step at 60 % of the cosine, past the warm-up
    import torch

    from companion.vision.training import train as train_module

    data, cfg_file = _six_frames_and_tiny_cfg(tmp_path)

    # the run's start; the first epoch and its first step 600 s on (the loading: 600 s of the
    # 1000), a second step a second after, the epoch's validation from 601.5 to 602; then, at
    # the third step, 90 % of the 400 s left spent
    _fake_clock(monkeypatch, 0.0, 600.0, 600.0, 601.0, 601.5, 602.0, *np.arange(960.0, 1000.0))
    # 6 frames, batch 3: 2 steps an epoch; 3 epochs, 1 of warm-up
    config = _tiny_train_config(cfg_file, data, epochs=3, batch=3, lr=0.01, time_limit_s=1000.0)
    lrs: list[float] = []
    step = torch.optim.AdamW.step

    def spy(self: torch.optim.AdamW, *args: Any, **kwargs: Any) -> Any:
        lrs.append(self.param_groups[0]["lr"] / self.param_groups[0]["lr_ratio"])
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.AdamW, "step", spy)
    train_module.train(config, tmp_path / "run", progress=False)
    # the warm-up's two steps as without a limit (the time left at the first step far from
    # spent), then the cosine where the clock has it: 90 % of the time, step 5 of 6
    expected = 0.01 * train_module._lr_factor(5, 6, 2, config.final_lr_ratio)
    assert len(lrs) == 6 and lrs[:3] == pytest.approx([0.005, 0.01, expected])
    assert expected < 0.002
    # a limit that passes before the first step: refused, nothing exported (the untrained
    # network was, exit status 0)
    _fake_clock(monkeypatch, 0.0, *np.arange(10.0, 100.0))
    config = _tiny_train_config(cfg_file, data, time_limit_s=5.0)
    with pytest.raises(ValueError, match="passed before the first training step"):
        train_module.train(config, tmp_path / "run2", progress=False)
    assert not (tmp_path / "run2" / "model.onnx").exists()


def test_a_time_limit_passed_between_epochs_validates_no_epoch_that_trained_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The limit passed after an epoch's validation: the next epoch stopped at its first step,
    and its network, the last one's, was validated again (a shipped-recipe run spent 18 s so)
    and counted as an epoch in the card."""
    import json

    from companion.vision.training import train as train_module

    data, cfg_file = _six_frames_and_tiny_cfg(tmp_path)
    # the run's start; epoch 1 at 1 s, its two steps at 1 and 2 s, its validation from 3 to
    # 4 s; epoch 2 at 5 s, its first step after the limit
    _fake_clock(monkeypatch, 0.0, 1.0, 1.0, 2.0, 3.0, 4.0, 5.0, *np.arange(100.0, 200.0))
    config = _tiny_train_config(cfg_file, data, epochs=3, batch=3, time_limit_s=10.0)
    summary = train_module.train(config, tmp_path / "run", progress=False)
    history = (tmp_path / "run" / "history.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in history] == [1]
    assert summary["training"]["epochs"] == 1 and summary["training"]["stopped"] == "time limit"
    assert summary["training"]["best_epoch"] == 1


def test_boxes_of_too_few_sizes_keep_the_cfg_anchors(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # 16 boxes of one size are enough by count for k-means on 4 anchors but not by sizes:
    # the run failed after loading ("need at least 4 distinct box sizes, got 16 boxes")
    from companion.vision.training.train import train

    data = _yolo_folder(tmp_path / "data", 2)
    image, label = (data / "images" / "1.jpg").read_bytes(), (data / "labels" / "1.txt").read_text()
    for i in range(2, 18):
        (data / "images" / f"{i}.jpg").write_bytes(image)
        (data / "labels" / f"{i}.txt").write_text(label)
    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    summary = train(_tiny_train_config(cfg_file, data, epochs=1), tmp_path / "run", progress=False)
    assert summary["training"]["anchors"] == (
        "the cfg's: 17 training boxes of 1 distinct sizes, k-means takes 4 or more"
    )
    # one epoch with the default one-epoch warm-up: said, since the rate never decays
    assert "the warm-up (1 epochs) is the whole run (1)" in caplog.text


def test_smoke_training_run_and_export(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ort = pytest.importorskip("onnxruntime")
    from companion.vision.detector import HelipadDetector
    from companion.vision.training.train import load_checkpoint, train

    data, cfg_file = _six_frames_and_tiny_cfg(tmp_path)
    config = _tiny_train_config(cfg_file, data, epochs=2)
    summary = train(config, tmp_path / "run", progress=False)
    assert summary["training"]["epochs"] == 2
    history = (tmp_path / "run" / "history.jsonl").read_text().splitlines()
    assert len(history) == 2
    # a folder of frames not rendered by the renderer is your own, not synthetic
    assert set(json.loads(history[0])["val"]) == {"own_val"}
    assert "map50_95" in json.loads(history[0])["val"]["own_val"]
    card = json.loads((tmp_path / "run" / "model.json").read_text())
    assert card["format"] == "companion-yolo/1"
    assert card["datasets"]["train"]["by_folder"] == {
        "data": {"frames": 6, "pad_free": 1, "rendered": False}
    }
    assert card["datasets"]["train"]["own"] == 6 and card["datasets"]["train"]["synthetic"] == 0
    assert card["datasets"]["val"]["own_pad_free"] == 1
    assert card["datasets"]["val"]["folders"] == ["data"]
    from companion.sim.scene import RENDERER_VERSION

    assert f"(renderer {RENDERER_VERSION})" in card["datasets"]["synthetic"]
    # 5 boxes are too few for k-means on 4 anchors: the cfg's are kept, and the card says so
    assert card["training"]["anchors"].startswith("the cfg's: 5 training boxes")
    assert [o["name"] for o in card["outputs"]] == ["head_s8", "head_s4"]
    assert card["input"] == {
        "name": "images",
        "width": 64,
        "height": 64,
        "color": "RGB",
        "scale": 1 / 255,
        "letterbox_pad": 114,
        "box_map": "pixel_centres",  # trained with labels that move with their pixels
        "resize": "area",  # the threshold was chosen on frames letterboxed as in training
    }
    assert HelipadDetector(tmp_path / "run" / "model.onnx").resize == "area"
    # the ONNX graph computes what the checkpoint does
    model = load_checkpoint(tmp_path / "run" / "best.pt")
    x = np.random.default_rng(0).random((1, 3, 64, 64)).astype(np.float32)
    with torch.no_grad():
        ref = [t.numpy() for t in model(torch.from_numpy(x))]
    sess = ort.InferenceSession(str(tmp_path / "run" / "model.onnx"))
    assert [i.name for i in sess.get_inputs()] == ["images"]
    assert sess.get_inputs()[0].shape == [1, 3, 64, 64]
    got = sess.run(None, {"images": x})
    for a, b in zip(ref, got, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
    # and it can be scored as the card says
    from companion.vision.training.evaluate import evaluate_held_out

    scores = evaluate_held_out(
        tmp_path / "run" / "model.onnx", card, data_root=None, synthetic_dirs=[data]
    )
    assert scores["synthetic_test/data"]["images"] == 6
    assert scores["synthetic_test/data"]["pad_free_images"] == 1
    assert scores["latency_ms_640x480_1thread"] > 0
    # its threshold can be chosen again on other validation frames, rewriting the card
    from companion.vision.training.train import rethreshold

    again_card = rethreshold(tmp_path / "run", val_dirs=[str(data)], data_root=None)
    assert again_card == json.loads((tmp_path / "run" / "model.json").read_text())
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["operating_threshold"] == again_card["operating_threshold"]
    assert summary["metrics"] == again_card["metrics"] and "training" in summary
    assert 0.05 <= again_card["operating_threshold"] <= 0.995
    assert "on the 1 pad-free validation frames" in again_card["metrics"]["threshold_rule"]
    assert again_card["datasets"]["val"]["own_pad_free"] == 1
    assert again_card["datasets"]["val"]["by_folder"] == {
        "data": {"frames": 6, "pad_free": 1, "rendered": False}
    }
    assert set(again_card["metrics"]["validation"]) == {"own_val"}
    # beside rendered frames (labelled: frames 1 and 2), each kind is its own set
    from companion.vision.training.synth import render_frames

    rendered = render_frames("val", [1, 2], tmp_path / "synth_val" / "val")
    mixed_card = rethreshold(tmp_path / "run", val_dirs=[str(data), str(rendered)], data_root=None)
    assert set(mixed_card["metrics"]["validation"]) == {"own_val", "synthetic_val"}
    assert mixed_card["datasets"]["val"]["by_folder"]["val"]["rendered"] is True
    assert mixed_card["datasets"]["val"]["by_folder"]["val"]["renderer"] == RENDERER_VERSION
    assert (mixed_card["datasets"]["val"]["synthetic"], mixed_card["datasets"]["val"]["own"]) == (
        2,
        6,
    )
    # the same from the command line, rendering nothing
    from companion.cli import main

    args = ["train", "--rethreshold", str(tmp_path / "run"), "--val", str(data), "--no-real"]
    args += ["--synthetic-val", "0", "--pad-free-val", "0", "--fp-per-1000", "0"]
    args += ["--synth-dir", str(tmp_path / "synth")]
    # --export naming the run's own model: in place, as for an exported model (it was a
    # SameFileError)
    assert main([*args, "--export", str(tmp_path / "run" / "model.onnx")]) == 0
    assert json.loads((tmp_path / "run" / "model.json").read_text())["metrics"][
        "threshold_rule"
    ].startswith(
        "F1-best on the validation frames, raised for at most 0 false positive(s) per 1000 new "
        "pad-free frames with confidence 0.95"
    )
    assert not (tmp_path / "synth").exists()
    # a run whose card links a box refiner (by `train-refiner --link`): its thresholds are for
    # the runtime's verified scores, which torch's network alone does not give; refused, with
    # the way that works, before anything is read
    linked = tmp_path / "linked"
    shutil.copytree(tmp_path / "run", linked)
    linked_card = json.loads((linked / "model.json").read_text())
    linked_card["box_refiner"] = {"model": "helipad-box.onnx", "operating_threshold_unrefined": 0.8}
    (linked / "model.json").write_text(json.dumps(linked_card))
    with pytest.raises(ValueError, match=r"links a verifying box refiner.*--rethreshold .*\.onnx"):
        rethreshold(linked, val_dirs=[str(data)], data_root=None)
    assert main(["train", "--rethreshold", str(linked), *args[3:]]) == 2
    assert json.loads((linked / "model.json").read_text()) == linked_card
    # a refiner that does not verify leaves the network's scores and threshold as they are
    from companion.vision.training.train import check_run_dir

    (linked / "helipad-box.json").write_text(json.dumps({"verifier": None}))
    check_run_dir(linked)
    (linked / "helipad-box.json").write_text(json.dumps({"verifier": {"output": "p"}}))
    with pytest.raises(ValueError, match="verifying box refiner"):
        check_run_dir(linked)
    # a run can continue from a checkpoint, keeping its anchors; here in bfloat16 autocast
    again = dataclasses.replace(
        config,
        epochs=1,
        init_from=str(tmp_path / "run" / "best.pt"),
        precision="bf16",
        epoch_pad_free_val=0,
    )
    from companion.vision.training.model import Darknet

    calls: list[tuple[bool, bool]] = []  # (training mode, under bfloat16 autocast)
    forward = Darknet.forward

    def recording(self: Darknet, x: torch.Tensor) -> list[torch.Tensor]:
        calls.append((self.training, torch.is_autocast_enabled("cpu")))
        return forward(self, x)

    monkeypatch.setattr(Darknet, "forward", recording)
    summary2 = train(again, tmp_path / "run2", progress=False)
    monkeypatch.undo()
    # the training steps in autocast; validation (the epoch's and the threshold's) exports the
    # network in float32, as it ships: every eval-mode forward (the export's trace) is outside
    assert calls[0] == (True, True)
    assert (False, False) in calls and (False, True) not in calls
    assert load_checkpoint(tmp_path / "run2" / "best.pt").anchors == model.anchors
    assert summary2["training"]["config"]["precision"] == "bf16"
    # the epoch scored the 5 frames with a pad only, the threshold all 6
    record = json.loads((tmp_path / "run2" / "history.jsonl").read_text())
    assert record["val_frames"] == {"own_val": 5}
    # the epoch's parts within the run's time (each rounded to 0.1 s, so within 0.1 s more)
    assert record["train_seconds"] >= 0 and record["val_seconds"] >= 0
    assert record["train_seconds"] + record["val_seconds"] <= record["seconds"] + 0.1 + 1e-9
    assert "on the 1 pad-free validation frames" in summary2["metrics"]["threshold_rule"]
    assert np.isfinite(json.loads((tmp_path / "run2" / "history.jsonl").read_text())["loss"]["box"])


def test_anchors_are_k_means_of_the_training_boxes_only(tmp_path: Path) -> None:
    """The anchors are `kmeans_anchors` of the training frames' boxes (at the input size,
    as the frames are scaled to fit it), not of the validation frames', and the card says so."""
    from companion.vision.training.train import load_checkpoint, train

    data = _yolo_folder(tmp_path / "data", 17)  # 16 boxes: 4 per anchor
    val = _yolo_folder(tmp_path / "val", 4, seed=1)
    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    config = _tiny_train_config(cfg_file, data, epochs=1, val_dirs=(str(val),), seed=3)
    summary = train(config, tmp_path / "run", progress=False)
    boxes = np.vstack([s.boxes for s in load_samples(dataset_pairs(data), (64, 64), "data")])
    expected = kmeans_anchors(boxes[:, 2:] - boxes[:, :2], 4, seed=3)
    got = load_checkpoint(tmp_path / "run" / "best.pt").anchors
    got_sorted = sorted((a for head in got for a in head), key=lambda a: a[0] * a[1])
    np.testing.assert_allclose(got_sorted, expected)
    assert summary["training"]["anchors"].startswith("k-means (1 - IoU) on the 16 training boxes")


def test_warm_up_then_cosine_to_the_final_ratio() -> None:
    from companion.vision.training.train import _lr_factor

    factors = [_lr_factor(step, 100, 10, 0.02) for step in range(100)]
    np.testing.assert_allclose(factors[:10], np.arange(1, 11) / 10)  # linear warm-up
    assert factors[10] == pytest.approx(1.0)
    import itertools

    assert all(a > b for a, b in itertools.pairwise(factors[10:]))  # then decays
    assert factors[55] == pytest.approx(0.02 + 0.98 * 0.5)  # half way down the cosine
    assert factors[-1] == pytest.approx(0.02, abs=1e-3)


def test_the_best_epoch_is_kept_and_flat_epochs_stop_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Validation every epoch; `best.pt` is the epoch of the highest fitness; `patience` epochs
    without a better one stop the run ("early stop")."""
    import companion.vision.training.train as train_mod

    data, cfg_file = _six_frames_and_tiny_cfg(tmp_path)
    per_epoch = iter([0.2, 0.6, 0.5, 0.4, 0.9])  # mAP@0.5:0.95 the validation "finds"
    monkeypatch.setattr(
        train_mod,
        "evaluate",
        lambda _model, sets, _workers: {
            s.name: {"map50": 0.5, "map50_95": next(per_epoch)} for s in sets
        },
    )
    config = _tiny_train_config(cfg_file, data, epochs=5, patience=2)
    summary = train_mod.train(config, tmp_path / "run", progress=False)
    assert summary["training"]["stopped"] == "early stop"
    assert summary["training"]["epochs"] == 4 and summary["metrics"]["best_epoch"] == 2
    history = [
        json.loads(line) for line in (tmp_path / "run" / "history.jsonl").read_text().splitlines()
    ]
    assert [h["val"]["own_val"]["map50_95"] for h in history] == [0.2, 0.6, 0.5, 0.4]
    best = torch.load(tmp_path / "run" / "best.pt", map_location="cpu", weights_only=False)
    assert best["epoch"] == 2


def test_per_epoch_validation_keeps_the_first_pad_free_frames_and_every_pad() -> None:
    from companion.vision.training.train import EvalSet, with_pad_free

    pad, free = np.array([[1.0, 1.0, 5.0, 5.0]]), np.zeros((0, 4))
    truths = [free, pad, free, free, pad, free]
    images = [np.full((2, 2, 3), i, np.uint8) for i in range(6)]
    s = EvalSet("v", images, truths)
    assert with_pad_free(s, None) is s
    two = with_pad_free(s, 2)
    assert [int(im[0, 0, 0]) for im in two.images] == [0, 1, 2, 4]
    assert [len(t) for t in two.truths] == [0, 1, 0, 1]
    assert [int(im[0, 0, 0]) for im in with_pad_free(s, 0).images] == [1, 4]


def test_bf16_autocast_heads_are_close_to_float32() -> None:
    # The bf16 training path runs the same network: its heads differ by bfloat16 rounding
    # only (8 bits of mantissa), and come back as float32 for the loss.
    from companion.vision.training.model import build_model
    from companion.vision.training.precision import autocast

    torch.manual_seed(0)
    model = build_model("helipad-tiny-3l-m.cfg", width=96, height=64).eval()
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        ref = model(x)
        with autocast("bf16"):
            low = model(x)
        with autocast("fp32"):
            same = model(x)
    assert all(h.dtype == torch.bfloat16 for h in low)
    for a, b, c in zip(ref, low, same, strict=True):
        assert torch.equal(a, c)
        err = (a - b.float()).abs().max().item()
        assert 0 < err < 0.05 * a.abs().max().item()


def test_model_card_records_a_known_resize_and_refuses_others() -> None:
    from companion.vision.training.export import model_card

    model = build_model("helipad-tiny-3l-xs.cfg", width=64, height=64)
    card = model_card(model, cfg_name="helipad-tiny-3l-xs.cfg", operating_threshold=0.5)
    assert "resize" not in card["input"]  # the runtime's default then: linear
    card = model_card(
        model, cfg_name="helipad-tiny-3l-xs.cfg", operating_threshold=0.5, resize="area_fast"
    )
    assert card["input"]["resize"] == "area_fast"
    with pytest.raises(ValueError, match="resize must be one of"):
        model_card(
            model, cfg_name="helipad-tiny-3l-xs.cfg", operating_threshold=0.5, resize="cubic"
        )


def _decode_as_the_loss_does(
    raw: np.ndarray, stride: int, anchors: Sequence[tuple[float, float]], xy_scale: float
) -> np.ndarray:
    """One head (A*6, H, W) of a one-class model decoded by the loss's own formulas (its
    centre `xy_scale * sigmoid - (xy_scale - 1) / 2 + cell`, size `exp * anchor`), written out
    here apart from the runtime's `decode_head`: (N, 5) boxes and scores of 0.01 or more, in the
    runtime's order (anchor, row, column)."""
    v = raw.reshape(len(anchors), 6, *raw.shape[1:]).astype(np.float64)
    sig = 1.0 / (1.0 + np.exp(-v))
    score = sig[:, 4] * sig[:, 5]
    a, gy, gx = np.nonzero(score >= 0.01)
    shift = (xy_scale - 1.0) / 2.0
    cx = (xy_scale * sig[a, 0, gy, gx] - shift + gx) * stride
    cy = (xy_scale * sig[a, 1, gy, gx] - shift + gy) * stride
    anchor = np.asarray(anchors)[a]
    w, h = np.exp(v[a, 2, gy, gx]) * anchor[:, 0], np.exp(v[a, 3, gy, gx]) * anchor[:, 1]
    return np.column_stack((cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2, score[a, gy, gx]))


def test_an_xy_scale_2_model_decodes_alike_in_torch_and_at_runtime(tmp_path: Path) -> None:
    """The torch model's heads decoded as its loss reads them, against the exported model's
    heads decoded by the runtime from the card (its xy_scale, strides and anchors)."""
    pytest.importorskip("onnxruntime")
    from companion.vision.detector import HelipadDetector, decode_head
    from companion.vision.training.card import write_card
    from companion.vision.training.export import export_onnx, model_card

    torch.manual_seed(3)
    model = build_model("helipad-tiny-3l-m.cfg", width=128, height=96).eval()
    export_onnx(model, tmp_path / "m.onnx")
    write_card(
        model_card(model, cfg_name="helipad-tiny-3l-m.cfg", operating_threshold=0.5),
        tmp_path / "m.json",
    )
    det = HelipadDetector(tmp_path / "m.onnx", score_threshold=0.01)
    assert [h.xy_scale for h in det.card.heads] == [2.0, 2.0, 2.0]
    x = np.random.default_rng(0).random((1, 3, 96, 128)).astype(np.float32)
    with torch.no_grad():
        heads = [t[0].numpy() for t in model(torch.from_numpy(x))]
    ref = np.vstack(
        [
            _decode_as_the_loss_does(t, stride, anchors, h.xy_scale)
            for t, stride, anchors, h in zip(
                heads, model.strides, model.anchors, model.heads, strict=True
            )
        ]
    )
    raw = det.run_raw(x)
    got = []
    for head in det.card.heads:
        boxes, scores, _ = decode_head(
            raw[head.name], head.stride, head.anchors_px, 1, 0.01, head.xy_scale
        )
        got.append(np.column_stack((boxes, scores)))
    assert len(ref) > 10 and ref.shape == np.vstack(got).shape
    np.testing.assert_allclose(np.vstack(got), ref, rtol=1e-3, atol=2e-3)  # card anchors: 0.01 px


def test_export_of_a_shipped_cfg(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    import onnx

    from companion.vision.training.export import export_onnx
    from companion.vision.training.graph import fused_convolutions

    path = export_onnx("helipad-tiny-3l-xs.cfg", tmp_path / "m.onnx")
    graph = onnx.load(str(path))
    assert max(o.version for o in graph.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert [o.name for o in graph.graph.output] == ["head_s32", "head_s16", "head_s8"]
    # its 4- and 8-filter stages are fused with their pools; the 16-filter one is not
    assert fused_convolutions(graph) == ["/layers.0/conv/Conv", "/layers.2/conv/Conv"]
    unfused = export_onnx("helipad-tiny-3l-xs.cfg", tmp_path / "plain.onnx", fuse=False)
    assert fused_convolutions(onnx.load(str(unfused))) == []


def test_export_simplifies_the_graph_and_says_when_it_cannot(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """onnxslim folds the exporter's shape arithmetic away (the padding of the size-2
    stride-1 pool: Constant, Slice, Reshape ... nodes); without onnxslim the graph went out
    unsimplified without a word."""
    pytest.importorskip("onnxslim")
    import sys

    import onnx

    from companion.vision.training.export import export_onnx

    def ops(path: Path) -> set[str]:
        return {n.op_type for n in onnx.load(str(path)).graph.node}

    slim = ops(export_onnx("helipad-tiny-3l-xs.cfg", tmp_path / "slim.onnx", fuse=False))
    assert slim == {"Conv", "LeakyRelu", "MaxPool", "Resize", "Concat", "Pad"}
    monkeypatch.setitem(sys.modules, "onnxslim", None)  # as if not installed
    with caplog.at_level("WARNING", logger="companion.vision.training.export"):
        plain = ops(export_onnx("helipad-tiny-3l-xs.cfg", tmp_path / "plain.onnx", fuse=False))
    assert {"Constant", "Reshape"} <= plain
    assert f"onnxslim is not installed: {tmp_path / 'plain.onnx'} is not simplified" in caplog.text


def test_stored_synthetic_frames_are_kept_and_stale_ones_refused(tmp_path: Path) -> None:
    from companion.vision.training.synth import StaleFramesError, render_split

    out = tmp_path / "val"
    assert sorted(render_split("val", [0, 1], out)) == [0, 1]
    assert list(render_split("val", [0, 1, 2], out)) == [2]  # only the missing one
    images = out / "images"
    (images / "val_000000.jpg").write_bytes((images / "val_000001.jpg").read_bytes())
    with pytest.raises(StaleFramesError, match="val_000000 differs"):
        list(render_split("val", [0, 1, 2, 3], out))
    assert not (out / "labels" / "val_000003.txt").exists()


def test_a_folder_drawn_by_another_renderer_is_refused(tmp_path: Path) -> None:
    # a renderer change may draw only some frames differently, so the folder's stamp, not one
    # frame compared, must tell
    from companion.sim.scene import RENDERER_VERSION
    from companion.vision.training.synth import STAMP_NAME, StaleFramesError, render_split

    out = tmp_path / "val"
    list(render_split("val", [0, 1], out))
    stamp = out / STAMP_NAME
    assert stamp.read_text().strip() == str(RENDERER_VERSION)
    assert list(render_split("val", [0, 1, 2], out)) == [2]
    stamp.write_text(f"{RENDERER_VERSION - 1}\n")
    with pytest.raises(StaleFramesError, match=f"renderer {RENDERER_VERSION - 1}, this is"):
        list(render_split("val", [3], out))  # frames other than the ones asked for count too
    stamp.unlink()
    with pytest.raises(StaleFramesError, match=f"before {STAMP_NAME} was written"):
        list(render_split("val", [0], out))
    assert not (out / "labels" / "val_000003.txt").exists()


def test_a_run_takes_the_frames_it_asks_for_from_a_folder_holding_more(tmp_path: Path) -> None:
    from companion.vision.training.synth import render_split, rendered_frames

    out = tmp_path / "val"
    list(render_split("val", [0, 1, 2], out))
    assert rendered_frames("val", [0, 1, 2], out) == out  # the folder holds just those
    listing = rendered_frames("val", [0, 1], out)  # an earlier run asked for more
    assert listing.parent == out and listing.suffix == ".txt"
    assert dataset_pairs(listing) == dataset_pairs(out)[:2]
    assert dataset_name(listing) == dataset_name(out) == "val"
    assert rendered_frames("val", [0, 1], out) == listing  # written again, the same
    with pytest.raises(ValueError, match="no frames asked for"):
        rendered_frames("val", [], out)


def test_companion_train_uses_the_synthetic_frames_asked_for_not_all_those_stored(
    tmp_path: Path,
) -> None:
    from companion.cli import main
    from companion.sim.scene import RENDERER_VERSION

    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    cards = []
    for n_train, n_val in ((3, 3), (2, 2)):
        args = ["train", "--cfg", str(cfg_file), "--size", "64x64", "--epochs", "1"]
        args += ["--batch", "1", "--threads", "1", "--no-real", "--no-progress"]
        args += ["--synthetic", str(n_train), "--pad-free-train", "0", "--hard-negatives", "0"]
        args += ["--synthetic-val", str(n_val), "--pad-free-val", "0"]
        args += ["--synth-dir", str(tmp_path / "synth"), "--out", str(tmp_path / f"run{n_val}")]
        assert main(args) == 0
        cards.append(json.loads((tmp_path / f"run{n_val}" / "model.json").read_text()))
    # the second run asked for fewer than the first left in the folders
    assert len(list((tmp_path / "synth" / "val" / "images").iterdir())) == 3
    for card, n in zip(cards, (3, 2), strict=True):
        assert card["datasets"]["train"]["by_folder"]["train"] == {
            "frames": n,
            "pad_free": 1,  # frame 0 of a series is pad-free
            "rendered": True,
            "renderer": RENDERER_VERSION,
        }
        assert card["datasets"]["train"]["synthetic"] == n and card["datasets"]["train"]["own"] == 0
        assert card["datasets"]["val"]["by_folder"]["val"]["frames"] == n
        assert card["datasets"]["val"]["synthetic"] == n
        assert card["datasets"]["val"]["folders"] == ["val"]


def test_your_own_folders_are_counted_and_scored_apart_from_the_rendered_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The card called every `--train`/`--val` folder synthetic, your photos included, and
    training pooled your validation frames into `synthetic_val`."""
    from companion.cli import main
    from companion.sim.scene import RENDERER_VERSION

    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    own_train = _yolo_folder(tmp_path / "mypad" / "train", 3)
    own_val = _yolo_folder(tmp_path / "mypad" / "val", 4, seed=1)
    args = ["train", "--cfg", str(cfg_file), "--size", "64x64", "--epochs", "1"]
    args += ["--batch", "1", "--threads", "1", "--no-real", "--no-progress"]
    args += ["--train", str(own_train), "--val", str(own_val)]
    args += ["--synthetic", "2", "--pad-free-train", "0", "--hard-negatives", "0"]
    args += ["--synthetic-val", "2", "--pad-free-val", "0", "--epoch-pad-free-val", "0"]
    args += ["--synth-dir", str(tmp_path / "synth"), "--out", str(tmp_path / "run")]
    assert main(args) == 0
    card = json.loads((tmp_path / "run" / "model.json").read_text())
    train, val = card["datasets"]["train"], card["datasets"]["val"]
    # both named "train" (and "val"): each by the tail of its path that tells them apart,
    # the rendered one a list file in synth/train
    assert set(train["by_folder"]) == {"mypad/train", "synth/train"}
    own_key, synth_key = "mypad/train", "synth/train"
    assert train["by_folder"][own_key] == {"frames": 3, "pad_free": 1, "rendered": False}
    assert train["by_folder"][synth_key] == {
        "frames": 2,
        "pad_free": 1,
        "rendered": True,
        "renderer": RENDERER_VERSION,
    }
    assert (train["synthetic"], train["own"], train["own_pad_free"]) == (2, 3, 1)
    assert (val["synthetic"], val["synthetic_pad_free"], val["own"], val["own_pad_free"]) == (
        2,
        1,
        4,
        1,
    )
    history = json.loads((tmp_path / "run" / "history.jsonl").read_text())
    # each set's pad-free frames left out each epoch (frame 0 of each), scored at the end
    assert history["val_frames"] == {"synthetic_val": 1, "own_val": 3}
    assert set(card["metrics"]["validation"]) == {"synthetic_val", "own_val"}
    assert "data: 2 synthetic + 3 own + 0 real (x5) train, 2 synthetic + 4 own + 0 real val" in (
        capsys.readouterr().err
    )


def test_a_folder_is_rendered_only_where_every_frame_is_a_stored_one(tmp_path: Path) -> None:
    import shutil

    from companion.sim.scene import RENDERER_VERSION
    from companion.vision.training.synth import render_frames, rendered_folders

    stored = render_frames("val", [0, 1], tmp_path / "synth" / "val")
    copy = tmp_path / "copy"  # the frames without the renderer's stamp: not known as rendered
    shutil.copytree(stored, copy)
    (copy / "renderer.txt").unlink()
    own = _yolo_folder(tmp_path / "own", 2)
    mixed = tmp_path / "mixed.txt"
    mixed.write_text(f"{stored / 'images' / 'val_000000.jpg'}\n{own / 'images' / '1.jpg'}\n")
    listing = tmp_path / "synth" / "val" / "one.txt"
    listing.write_text("images/val_000001.jpg\n")
    foreign = tmp_path / "foreign"  # stamped, but one image not named as a stored frame
    shutil.copytree(stored, foreign)
    (foreign / "images" / "val_000001.jpg").rename(foreign / "images" / "IMG_1.jpg")
    (foreign / "labels" / "val_000001.txt").rename(foreign / "labels" / "IMG_1.txt")
    empty = tmp_path / "empty"
    (empty / "images").mkdir(parents=True)
    (empty / "renderer.txt").write_text("3\n")
    # the folder and the list in it share a name: each goes by its path (`dataset_names`)
    assert rendered_folders([stored, copy, own, mixed, listing, foreign, empty]) == {
        str(stored): RENDERER_VERSION,
        str(listing): RENDERER_VERSION,
    }
    assert rendered_folders([]) == {}
    # the renderer by the folder's stamp; a list of frames of two folders drawn by two, both
    older = tmp_path / "older"
    shutil.copytree(stored, older)
    (older / "renderer.txt").write_text(f"{RENDERER_VERSION + 1}\n")
    both = tmp_path / "both.txt"
    both.write_text(
        f"{stored / 'images' / 'val_000000.jpg'}\n{older / 'images' / 'val_000001.jpg'}\n"
    )
    assert list(rendered_folders([older, both]).values()) == [
        RENDERER_VERSION + 1,
        [RENDERER_VERSION, RENDERER_VERSION + 1],
    ]


def test_a_folder_set_without_a_labelled_pad_is_one_set_with_the_other() -> None:
    """Footage of your site without the pad beside rendered frames: its set had no mAP, so
    its false positives no longer lowered the mAP that chooses the best epoch."""
    from companion.vision.training.data import Sample
    from companion.vision.training.train import _val_sets

    image = np.zeros((64, 64, 3), np.uint8)
    mine = Sample(image, np.array([[10.0, 10.0, 30.0, 30.0]]), "mine")
    site = Sample(image, np.zeros((0, 4)), "site")
    synth = Sample(image, np.array([[5.0, 5.0, 20.0, 20.0]]), "val")
    synth_free = Sample(image, np.zeros((0, 4)), "val_free")
    rendered = frozenset({"val", "val_free"})

    def sets(folders: list[Sample], real: tuple[Sample, ...] = ()) -> dict[str, int]:
        return {s.name: len(s.images) for s in _val_sets(folders, real, rendered, (64, 64))}

    assert sets([mine, synth, synth_free]) == {"synthetic_val": 2, "own_val": 1}
    assert sets([site, synth, synth_free]) == {"val": 3}
    assert sets([mine, synth_free]) == {"val": 2}
    assert sets([synth, synth_free], (mine,)) == {"synthetic_val": 2, "real_val": 1}
    # beside the real split alone a pad-free folder stays a set of its own (threshold only)
    assert sets([site], (mine,)) == {"own_val": 1, "real_val": 1}


def test_a_folder_given_twice_is_read_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from companion.vision.training.data import distinct_roots

    folder = _yolo_folder(tmp_path / "data", 2)
    other = _yolo_folder(tmp_path / "other", 2)
    monkeypatch.chdir(tmp_path)
    assert distinct_roots([str(folder), "data", other, "./data/"], "--val") == [
        str(folder),
        other,
    ]
    assert caplog.text.count("given twice") == 2


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("0 0.5 0.5 abc 0.2", "labels.txt:2: not five numbers: '0 0.5 0.5 abc 0.2'"),
        ("0 0.5 0.5 -0.2 0.2", "labels.txt:2: a box needs finite numbers, w, h > 0"),
        ("0 nan 0.5 0.2 0.2", "labels.txt:2: a box needs finite numbers"),
        ("0 0.5 0.5 0.2 0", "labels.txt:2: a box needs finite numbers"),
    ],
)
def test_a_bad_label_names_its_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    # they were a bare "could not convert string to float", or boxes inverted or NaN that
    # validation could never match
    from companion.vision.training.data import read_yolo_labels

    path = tmp_path / "labels.txt"
    path.write_text(f"0 0.5 0.5 0.2 0.2\n{line}\n")
    with pytest.raises(DatasetError, match=re.escape(message)):
        read_yolo_labels(path, 64, 48)
    path.write_text("0 0.5 0.5 0.2 0.2\n")
    np.testing.assert_allclose(read_yolo_labels(path, 64, 48), [[25.6, 19.2, 38.4, 28.8]])


def test_folders_of_one_name_are_counted_each_on_its_own(tmp_path: Path) -> None:
    # mypad/train beside runs/synth/train: the card and the refiner's crop counts merged them
    # under "train" (the refiner's counted only the last)
    from companion.vision.training.box_refiner import jittered_crops, labelled_sources
    from companion.vision.training.data import dataset_names
    from companion.vision.training.train import train

    first = _yolo_folder(tmp_path / "a" / "data", 2)
    second = _yolo_folder(tmp_path / "b" / "data", 3, seed=1)
    # each by the tail of its path that tells the two apart (it was the whole path as given)
    assert dataset_names([first, second]) == ["a/data", "b/data"]
    assert dataset_names([first, tmp_path]) == ["data", tmp_path.name]
    # a list file goes by the folder holding it
    listed = first / "list.txt"
    listed.write_text("")
    assert dataset_names([listed, second]) == ["a/data", "b/data"]
    listed.unlink()
    # where no tail tells them apart (one folder given twice), each by its path as given
    assert dataset_names([first, f"{first}/"]) == [str(first), f"{first}/"]
    # a link by its own name, not its target's
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "data").symlink_to(tmp_path / "b" / "data")
    assert dataset_names([first, tmp_path / "c" / "data"]) == ["a/data", "c/data"]
    sources = labelled_sources([str(first), str(second)], None, "train")
    crops = jittered_crops(
        sources, size_px=16, context=2.0, crops_per_box=2, rng=np.random.default_rng(0)
    )
    assert crops.counts == {
        "a/data": {"images": 1, "boxes": 1, "crops": 2},
        "b/data": {"images": 2, "boxes": 2, "crops": 4},
    }
    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    config = _tiny_train_config(cfg_file, first, epochs=1, train_dirs=(str(first), str(second)))
    train(config, tmp_path / "run", progress=False)
    card = json.loads((tmp_path / "run" / "model.json").read_text())
    assert card["datasets"]["train"]["by_folder"] == {
        "a/data": {"frames": 2, "pad_free": 1, "rendered": False},
        "b/data": {"frames": 3, "pad_free": 1, "rendered": False},
    }


@pytest.mark.skipif(not (DATA / "yolo-mark-helipad").is_dir(), reason="../shared/data absent")
def test_the_shipped_digests_of_the_real_frames_are_those_of_the_data(tmp_path: Path) -> None:
    # the list the held-out guard knows a renamed copy of the data by: every real labelled
    # frame, with the split the fixed rule gives it
    from importlib import resources

    from companion.vision.training.splits import REAL_FRAME_DIGESTS, write_real_frame_digests

    assert write_real_frame_digests(DATA, tmp_path / "now.sha256") == 324 + 180  # and the flight
    with pytest.raises(ValueError, match="not the data folder"):
        write_real_frame_digests(tmp_path, tmp_path / "none.sha256")
    shipped = resources.files("companion.vision.training").joinpath(REAL_FRAME_DIGESTS)
    assert (tmp_path / "now.sha256").read_text() == shipped.read_text()


def test_a_list_file_names_images_of_a_yolo_folder(tmp_path: Path) -> None:
    data = _yolo_folder(tmp_path / "data", 3)
    pairs = dataset_pairs(data)
    listing = tmp_path / "lists" / "some.txt"
    listing.parent.mkdir()
    first, last = pairs[0][0], pairs[2][0]
    listing.write_text(f"# a subset\n{last}\n\n../data/images/{first.name}  # relative\n")
    resolved = [(i.resolve(), lab.resolve()) for i, lab in dataset_pairs(listing)]
    assert resolved == [pairs[2], pairs[0]]  # in the list's order
    assert dataset_name(listing) == "lists"
    for text, message in (
        ("../data/images/none.jpg\n", "some.txt:1: ../data/images/none.jpg: no such image"),
        (f"{data / 'labels' / '0.txt'}\n", "no such image"),  # not an image
        ("# nothing\n", "lists no image"),
    ):
        listing.write_text(text)
        with pytest.raises(DatasetError, match=message):
            dataset_pairs(listing)
    elsewhere = tmp_path / "loose.jpg"
    elsewhere.write_bytes(first.read_bytes())
    listing.write_text(f"{elsewhere}\n")
    with pytest.raises(DatasetError, match="not in an images/ folder"):
        dataset_pairs(listing)


@pytest.mark.parametrize(
    "bad",
    [
        {"epochs": 0},
        {"batch": 0},
        {"width": -32},
        {"lr": 0.0},
        {"time_limit_s": 0.0},
        {"precision": "fp16"},
        {"epoch_pad_free_val": -1},
        {"loader_workers": -1},
    ],
)
def test_bad_training_settings_are_refused(bad: dict[str, Any]) -> None:
    from companion.vision.training.train import TrainConfig

    with pytest.raises(ValueError, match="must be"):
        TrainConfig(**bad)


def test_batches_augmented_by_a_worker_process_are_the_ones_made_in_the_training_process(
    tmp_path: Path,
) -> None:
    import cv2

    from companion.vision.training.train import TrainBatches, _loader

    data, cfg_file = _six_frames_and_tiny_cfg(tmp_path)
    # frames large enough for OpenCV to warp them on its thread pool, in both processes
    config = _tiny_train_config(cfg_file, data, batch=2, width=640, height=480)
    samples = load_samples(dataset_pairs(data), (640, 480), "data")
    batches = TrainBatches(samples, config, epoch=3)
    assert len(batches) == 3
    threads = cv2.getNumThreads()
    inline = list(_loader(batches, 0))
    # out of order, and again: each batch depends on its step alone
    assert torch.equal(batches[2][0], inline[2][0]) and torch.equal(batches[0][1], inline[0][1])
    worker = list(_loader(batches, 1))
    assert cv2.getNumThreads() == threads  # the training process's own, back
    assert len(worker) == 3
    for (xa, ta), (xb, tb) in zip(inline, worker, strict=True):
        assert xa.shape == (2, 3, 480, 640) and xa.dtype == torch.float32
        assert torch.equal(xa, xb) and torch.equal(ta, tb)
    assert not torch.equal(inline[0][0], inline[1][0])
    other_epoch = TrainBatches(samples, config, epoch=4)
    assert not torch.equal(other_epoch[0][0], inline[0][0])
    with pytest.raises(IndexError):
        batches[3]


def test_a_run_is_the_same_with_and_without_loader_workers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from companion.vision.training.train import load_checkpoint, train

    data, cfg_file = _six_frames_and_tiny_cfg(tmp_path)
    weights = []
    for workers in (0, 1):
        config = _tiny_train_config(cfg_file, data, epochs=1, batch=2, loader_workers=workers)
        train(config, tmp_path / f"run{workers}", progress=False)
        weights.append(load_checkpoint(tmp_path / f"run{workers}" / "last.pt").state_dict())
    for name, w in weights[0].items():
        assert torch.equal(w, weights[1][name]), name
    # a time limit ends the epoch with batches still to come: their worker does not outlive it
    import multiprocessing

    # the epoch and its first step at 1 s, the limit passed at the second
    _fake_clock(monkeypatch, 0.0, 1.0, 1.0, *np.arange(100.0, 200.0))
    config = _tiny_train_config(cfg_file, data, epochs=3, batch=2, time_limit_s=10.0)
    alive: list[int] = []
    summary = train(
        config,
        tmp_path / "limited",
        progress=False,
        on_epoch=lambda *_: alive.append(len(multiprocessing.active_children())),
    )
    assert summary["training"]["stopped"] == "time limit"
    assert alive == [0]  # by the end of the epoch's validation


def _labelled_and_pad_free(tmp_path: Path, n: int) -> tuple[Path, Path, Path]:
    """A YOLO folder of `n` labelled frames, a folder holding one of its images without a
    label (pad-free), and the tiny cfg: (data, free, cfg_file)."""
    data = _yolo_folder(tmp_path / "data", n)
    free = tmp_path / "free"
    (free / "images").mkdir(parents=True)
    (free / "images" / "0.jpg").write_bytes((data / "images" / "0.jpg").read_bytes())
    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    return data, free, cfg_file


def test_validation_frames_without_a_labelled_pad_are_refused_before_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.vision.training.train import train

    data, free, cfg_file = _labelled_and_pad_free(tmp_path, 3)
    config = dataclasses.replace(_tiny_train_config(cfg_file, data), val_dirs=(str(free),))
    with pytest.raises(ValueError, match="the 1 validation frames have no labelled pad"):
        train(config, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "history.jsonl").exists()
    # the command refuses it before anything is rendered
    from companion.cli import main

    args = [*_tiny_train_args(tmp_path), "--synthetic-val", "0", "--val", str(free)]
    assert main([*args, "--out", str(tmp_path / "run2")]) == 2
    assert "the --val frames have no labelled pad" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists()


def test_a_pad_free_validation_set_beside_a_labelled_one_leaves_the_choice_to_that_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`--val` footage without the pad beside the real validation split (`--synthetic-val 0
    --pad-free-val 0`): its set has no mAP (NaN); averaged into the fitness it made every
    epoch's NaN, no epoch the best, and the run fail at its end for want of `best.pt`."""
    import companion.vision.training.train as train_mod

    data, free, cfg_file = _labelled_and_pad_free(tmp_path, 6)
    real_val = load_samples(dataset_pairs(data), (64, 64), "real")  # the real val split's part
    monkeypatch.setattr(
        train_mod, "_real_samples", lambda _root, split, _size: real_val if split == "val" else []
    )
    config = _tiny_train_config(cfg_file, data, epochs=2, val_dirs=(str(free),))
    config = dataclasses.replace(config, data_root=str(tmp_path))
    summary = train_mod.train(config, tmp_path / "run", progress=False)
    assert summary["metrics"]["best_epoch"] in (1, 2)
    assert set(summary["metrics"]["validation"]) == {"own_val", "real_val"}
    assert (tmp_path / "run" / "best.pt").is_file()
    # the fitness averages the sets with pads only
    assert train_mod.fitness(
        {
            "free": {"map50": float("nan"), "map50_95": float("nan")},
            "real": {"map50": 1.0, "map50_95": 0.5},
        }
    ) == pytest.approx(0.55)


def test_train_commands_refuse_frames_of_another_split(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A `--train` or `--val` folder holding held-out frames (the real test split of a source
    under `--data-root`, the synthetic test frames `--held-out` renders) or frames of the
    other split is refused, before any frame is rendered: they were read like any other."""
    from companion.cli import main
    from companion.vision.training.splits import split_of
    from companion.vision.training.synth import STAMP_NAME, render_split, stored_split

    data = _yolo_folder(tmp_path / "data", 2)
    image, label = (data / "images" / "1.jpg").read_bytes(), (data / "labels" / "1.txt").read_text()

    def frame(folder: Path, stem: str) -> None:
        for sub in ("images", "labels"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        (folder / "images" / f"{stem}.jpg").write_bytes(image)
        (folder / "labels" / f"{stem}.txt").write_text(label)

    root = tmp_path / "root"
    source = root / "yolo-mark-helipad"
    names = {split_of("yolo-mark-helipad", f"s_{8 * i:08d}"): f"s_{8 * i:08d}" for i in range(64)}
    frame(source, names["train"])
    frame(source, names["test"])
    synth_test, synth_val = tmp_path / "synth_test", tmp_path / "synth_val"
    frame(synth_test, "test_000001")
    (synth_test / STAMP_NAME).write_text("2\n")
    for _ in render_split("val", [1], synth_val):
        pass
    assert stored_split(synth_val / "images" / "val_000001.jpg") == "val"
    assert stored_split(data / "images" / "1.jpg") is None
    base = [*_tiny_train_args(tmp_path), "--out", str(tmp_path / "run"), "--data-root", str(root)]
    for flag, folder, message in (
        (
            "--train",
            source,
            f"holds {names['test']}.jpg, a real yolo-mark-helipad frame of the test",
        ),
        (
            "--val",
            source,
            f"holds {names['train']}.jpg, a real yolo-mark-helipad frame of the train",
        ),
        (
            "--val",
            synth_test,
            "holds test_000001.jpg, a synthetic frame of the test split (held out",
        ),
        ("--train", synth_val, "holds val_000001.jpg, a synthetic frame of the val split"),
    ):
        assert main([*base, flag, str(folder)]) == 2
        err = capsys.readouterr().err
        assert f"{flag} {folder}: {message}" in err, err
    # a real source is known by its folder's path too, wherever --data-root points: with
    # --no-real run from another folder (a relative default root that is not there) the test
    # frames were once trained on
    elsewhere = [*base[:-1], str(tmp_path / "elsewhere"), "--no-real"]
    assert main([*elsewhere, "--train", str(source)]) == 2
    assert "a real yolo-mark-helipad frame of the test split (held out" in capsys.readouterr().err
    # and a copy of a real frame by its bytes, wherever it lies and whatever it is called:
    # in a folder of one's own, in one named as a source's under a name of the train split,
    # named as a rendered frame beside a renderer's stamp (the shipped list of the real
    # frames' digests patched here to know this image as a held-out one)
    from companion.vision.training import splits

    train_name = names["train"]
    copies = [(tmp_path / "mine", "pad"), (tmp_path / "x" / "yolo-mark-helipad", train_name)]
    copies.append((tmp_path / "stamped", "train_000001"))
    for folder, stem in copies:
        frame(folder, stem)
    (tmp_path / "stamped" / STAMP_NAME).write_text("3\n")
    pad = (tmp_path / "mine" / "images" / "pad.jpg").read_bytes()
    known = {(len(pad), hashlib.sha256(pad).hexdigest()): ("test", "yolo-mark-helipad/s_8.jpg")}
    monkeypatch.setattr(splits, "_real_frame_digests", lambda: known)
    monkeypatch.setattr(splits, "_real_frame_sizes", lambda: frozenset({len(pad)}))
    for folder, stem in copies:
        assert main([*elsewhere, "--train", str(folder)]) == 2
        assert (
            f"holds {stem}.jpg, a real yolo-mark-helipad (a copy of yolo-mark-helipad/s_8.jpg) "
            "frame of the test split (held out"
        ) in capsys.readouterr().err
    # the held-out flight's frames are in the list too, as test (pad-free in a --val folder)
    known[next(iter(known))] = ("test", "helipad-yolo/flight-2020-09-25/image0001_1.jpg")
    assert main([*elsewhere, "--val", str(tmp_path / "mine")]) == 2
    assert "(a copy of helipad-yolo/flight-2020-09-25/image0001_1.jpg) frame of the test" in (
        capsys.readouterr().err
    )
    monkeypatch.undo()
    # nor is a threshold chosen on them
    from companion.vision.training.export import tiny_test_model

    model, _ = tiny_test_model(tmp_path / "model")
    args = ["train", "--rethreshold", str(model), "--val", str(synth_test), "--no-real"]
    assert main([*args, "--synth-dir", str(tmp_path / "synth")]) == 2
    assert "holds test_000001.jpg, a synthetic frame of the test split" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()
    # the refiner's training takes the same care
    args = ["train-refiner", "--no-real", "--data-root", str(root), "--train", str(source)]
    args += ["--synth-dir", str(tmp_path / "synth"), "--out", str(tmp_path / "run")]
    assert main(args) == 2
    assert "frame of the test split (held out" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()


def test_train_command_refuses_bad_settings_with_status_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli import main

    args = ["train", "--epochs", "0", "--no-real", "--synthetic", "0", "--pad-free-train", "0"]
    args += ["--hard-negatives", "0", "--synthetic-val", "0", "--pad-free-val", "0"]
    args += ["--synth-dir", str(tmp_path / "synth"), "--out", str(tmp_path / "run")]
    assert main(args) == 2
    assert "epochs must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("command", "bad_flag"), [("train", "--epochs"), ("train-refiner", "--batch")]
)
def test_training_commands_check_the_settings_they_are_given(
    command: str, bad_flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # no setting shapes training, but a mistyped --set must not pass unnoticed; checked
    # first (a bad flag too, so that the command stops at once where the check is missing)
    from companion.cli import main

    args = [command, "--set", "detector.treshold=0.5", bad_flag, "0"]
    args += ["--out", str(tmp_path / "run")]
    assert main(args) == 2
    assert "detector.treshold" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def _tiny_train_args(tmp_path: Path) -> list[str]:
    """`companion train` options for a seconds-long run that renders one synthetic training
    frame and two validation frames (the first pad-free) into `tmp_path/synth` first: a
    refusal that comes after the rendering (or the training) leaves that folder behind."""
    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    args = ["train", "--cfg", str(cfg_file), "--size", "64x64", "--epochs", "1"]
    args += ["--batch", "1", "--threads", "1", "--no-real", "--no-progress", "--workers", "1"]
    args += ["--synthetic", "1", "--pad-free-train", "0", "--hard-negatives", "0"]
    args += ["--synthetic-val", "2", "--pad-free-val", "0", "--synth-dir", str(tmp_path / "synth")]
    return args


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--out", "{tmp}/afile"], "--out {tmp}/afile: not a folder"),
        (["--out", "{tmp}/afile/run"], "--out {tmp}/afile/run: cannot make this folder"),
        (["--synth-dir", "{tmp}/afile"], "--synth-dir {tmp}/afile: not a folder"),
        (["--export", "{tmp}/afile/m.onnx"], "--export {tmp}/afile/m.onnx: {tmp}/afile: not a"),
        (["--export", "{tmp}/run/model.onnx"], "would overwrite {tmp}/run/model.onnx, a file of"),
        (["--export", "{tmp}/run/summary.onnx"], "would overwrite {tmp}/run/summary.json"),
        (["--export", "{tmp}"], "--export {tmp}: a folder"),
    ],
)
def test_train_command_refuses_unusable_paths_before_rendering(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], options: list[str], message: str
) -> None:
    """An --out, --synth-dir or --export that cannot be written, or an --export over a file
    of the run itself: one line and status 2 before any frame is rendered (they were
    tracebacks, some after the whole training run)."""
    from companion.cli import main

    (tmp_path / "afile").write_text("")
    tmp = str(tmp_path)
    args = [*_tiny_train_args(tmp_path), "--out", f"{tmp}/run"]
    args += [o.format(tmp=tmp) for o in options]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message.format(tmp=tmp) in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "synth").is_dir()  # nothing rendered
    assert not (tmp_path / "run").exists() and not (tmp_path / "afile" / "run").exists()


def test_train_command_refuses_a_run_with_no_validation_frames(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # with no --val, no --synthetic-val and --no-real, the best epoch and the threshold were
    # chosen on the first training frames, exit status 0
    from companion.cli import main

    args = [*_tiny_train_args(tmp_path), "--out", str(tmp_path / "run"), "--synthetic-val", "0"]
    assert main(args) == 2
    assert "no validation frames to choose the best epoch" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--iou-ratio", "2", "must be a finite number in [0, 1], got '2'"),
        ("--iou-ratio", "nan", "must be a finite number in [0, 1], got 'nan'"),
        ("--time-limit-min", "nan", "must be a finite number > 0, got 'nan'"),
        ("--time-limit-min", "0", "must be a finite number > 0, got '0'"),
        ("--warmup-epochs", "nan", "must be a finite number >= 0, got 'nan'"),
        ("--seed", "-1", "must be an integer >= 0, got '-1'"),
        # frame counts: a negative one ran as 0, unsaid
        ("--close-pads", "-3", "must be an integer >= 0, got '-3'"),
        ("--synthetic", "-1", "must be an integer >= 0, got '-1'"),
        ("--pad-free-val", "x", "must be an integer >= 0, got 'x'"),
        ("--workers", "0", "must be an integer >= 1, got '0'"),
        # refused after the whole run (train-refiner --link) or the rendering (--rethreshold)
        ("--fp-per-1000", "inf", "must be a finite number >= 0, got 'inf'"),
    ],
)
def test_train_command_options_name_themselves_when_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str, message: str
) -> None:
    from companion.cli import main

    args = [*_tiny_train_args(tmp_path), "--out", str(tmp_path / "run"), option, value]
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2
    assert f"argument {option}: {message}" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "bad",
    [{"iou_ratio": 1.5}, {"iou_ratio": -0.1}, {"iou_ratio": float("nan")}],
)
def test_an_objectness_target_outside_0_1_is_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=r"iou_ratio must be in \[0, 1\]"):
        LossWeights(**bad)


@pytest.mark.parametrize(
    "bad",
    [
        {"seed": -1},
        {"warmup_epochs": float("nan")},
        {"time_limit_s": float("nan")},
        {"time_limit_s": float("inf")},
    ],
)
def test_bad_numbers_are_refused_by_the_training_config(bad: dict[str, Any]) -> None:
    from companion.vision.training.train import TrainConfig

    with pytest.raises(ValueError, match="must be"):
        TrainConfig(**bad)


def test_train_command_refuses_missing_inputs_before_rendering(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A missing --data-root (the run trained on no real image, its card listing the real
    sources), an empty --cfg (named as '', a cfg name), a missing --train folder or
    --init-from model: one line naming it, before any frame is rendered."""
    from companion.cli import main

    base = [*_tiny_train_args(tmp_path), "--out", str(tmp_path / "run")]
    real = [a for a in base if a != "--no-real"]
    assert main([*real, "--data-root", str(tmp_path / "none")]) == 2
    assert f"--data-root {tmp_path / 'none'}: no such folder (or --no-real)" in (
        capsys.readouterr().err
    )
    (tmp_path / "root" / "helipad-yolo" / "train" / "images").mkdir(parents=True)
    assert main([*real, "--data-root", str(tmp_path / "root")]) == 2
    assert "no yolo-mark-helipad/images folder in it (or --no-real)" in capsys.readouterr().err
    empty = tmp_path / "empty.cfg"
    empty.write_text("")
    assert main([*base, "--cfg", str(empty)]) == 2
    assert f"{empty}: empty cfg file" in capsys.readouterr().err
    assert main([*base, "--train", str(tmp_path / "nope")]) == 2
    assert f"--train {tmp_path / 'nope'}: no such folder or list file" in capsys.readouterr().err
    assert main([*base, "--init-from", str(tmp_path / "none.pt")]) == 2
    assert f"--init-from {tmp_path / 'none.pt'}: no such file" in capsys.readouterr().err
    # a model of another input size or other heads: refused after the rendering and loading
    from companion.vision.training.export import tiny_test_model

    model, _ = tiny_test_model(tmp_path / "model")  # 320x320, three heads
    for flag in ("--init-from", "--distill-from"):
        assert main([*base, flag, str(model)]) == 2
        assert f"{flag} {model}: its input is 320x320, the run's 64x64 (give --size 320x320)" in (
            capsys.readouterr().err
        )
    at_320 = [*base, "--size", "320x320", "--distill-from", str(model)]
    assert main(at_320) == 2
    assert "its heads (stride, anchors) [(32, 2), (16, 2), (8, 2)] are not those of --cfg" in (
        capsys.readouterr().err
    )
    # a --cfg of another network than the graph's (it was refused after the rendering)
    wrong = [
        *base,
        "--size",
        "320x320",
        "--init-from",
        str(model),
        "--cfg",
        "helipad-tiny-3l-s.cfg",
    ]
    assert main(wrong) == 2
    assert f"--init-from {model} with --cfg helipad-tiny-3l-s.cfg: " in capsys.readouterr().err
    card = json.loads(model.with_suffix(".json").read_text())
    del card["outputs"]
    model.with_suffix(".json").write_text(json.dumps(card))
    assert main(at_320) == 2
    assert "model.json: not a model card (its outputs: KeyError('outputs'))" in (
        capsys.readouterr().err
    )
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert main([*base, "--init-from", str(tmp_path / "bad.pt")]) == 2
    assert f"{tmp_path / 'bad.pt'}: not a training checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()


def test_a_cfg_file_without_a_newline_is_read_as_cfg_text(tmp_path: Path) -> None:
    from companion.vision.training.model import read_cfg

    one_line = tmp_path / "one.cfg"
    one_line.write_text("[net]")
    assert read_cfg(one_line) == ("one.cfg", "[net]\n")  # text for build_model, not a name
    (tmp_path / "blank.cfg").write_text("\n  \n")
    with pytest.raises(CfgError, match=r"blank\.cfg: empty cfg file"):
        read_cfg(tmp_path / "blank.cfg")


def test_rethreshold_of_a_folder_that_is_no_run_is_refused_before_rendering(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli import main

    empty = tmp_path / "empty"
    empty.mkdir()
    args = ["train", "--rethreshold", str(empty), "--no-real", "--synthetic-val", "1"]
    args += ["--pad-free-val", "0", "--synth-dir", str(tmp_path / "synth")]
    assert main(args) == 2
    assert f"{empty}: not a finished training run (no best.pt nor model.json in it)" in (
        capsys.readouterr().err
    )
    (empty / "best.pt").write_bytes(b"")
    (empty / "model.json").write_text("{")
    assert main(args) == 2
    assert f"{empty / 'model.json'}: not a readable JSON model card" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists()


def test_an_exported_model_is_imported_and_fine_tuned_with_frozen_batch_norms(
    tmp_path: Path,
) -> None:
    pytest.importorskip("onnxruntime")
    from companion.vision.training.card import write_card
    from companion.vision.training.export import (
        export_onnx,
        freeze_batch_norm,
        import_onnx,
        model_card,
    )
    from companion.vision.training.train import load_checkpoint, train

    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    torch.manual_seed(5)
    net = build_model(str(cfg_file), width=64, height=64)
    net.set_anchors([(6.25, 5.5), (11.0, 9.75), (20.5, 17.0), (33.0, 30.25)])
    bns = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():  # batch norms that do something, for the folding to undo
        for bn in bns:
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.uniform_(-0.5, 0.5)
            bn.running_mean.uniform_(-0.3, 0.3)
            bn.running_var.uniform_(0.5, 2.0)
    net.eval()
    export_onnx(net, tmp_path / "m.onnx")
    card = model_card(
        net, cfg_name="tiny.cfg", operating_threshold=0.5, onnx_path=tmp_path / "m.onnx"
    )
    # the 4- and 8-filter convolutions are exported fused with their pools, and come back
    assert card["graph"]["fused_conv_pools"] == ["/layers.0/conv/Conv", "/layers.2/conv/Conv"]
    write_card(card, tmp_path / "m.json")

    got = import_onnx(tmp_path / "m.onnx", cfg=cfg_file)
    assert got.anchors == net.anchors
    x = torch.from_numpy(np.random.default_rng(1).random((2, 3, 64, 64)).astype(np.float32))
    with torch.no_grad():
        for a, b in zip(net(x), got(x), strict=True):
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=1e-4)
        # frozen batch norms: training mode computes what eval mode does, stats untouched
        got.train()
        freeze_batch_norm(got)
        trained_mode = got(x)
        got.eval()
        for a, b in zip(got(x), trained_mode, strict=True):
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-6, atol=1e-6)
    # the card's "tiny.cfg" is no shipped cfg; another network does not fit the graph
    with pytest.raises(ValueError, match="cfg"):
        import_onnx(tmp_path / "m.onnx")
    narrower = TINY_CFG.replace("filters=8", "filters=6", 1)
    with pytest.raises(ValueError, match="convolution"):
        import_onnx(tmp_path / "m.onnx", cfg=narrower)

    data = _yolo_folder(tmp_path / "data", 6)
    config = _tiny_train_config(cfg_file, data, epochs=1, init_from=str(tmp_path / "m.onnx"))
    summary = train(config, tmp_path / "run", progress=False)
    assert summary["training"]["batch_norm"] == "frozen (from an exported model)"
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert best.anchors == net.anchors
    for bn in (m for m in best.modules() if isinstance(m, torch.nn.BatchNorm2d)):
        np.testing.assert_allclose(bn.running_mean.numpy(), 0.0)
        np.testing.assert_allclose(bn.running_var.numpy(), 1.0 - bn.eps)
    # and the weights moved
    moved = next(m for m in best.modules() if isinstance(m, torch.nn.Conv2d)).weight
    first = next(m for m in got.modules() if isinstance(m, torch.nn.Conv2d)).weight
    assert not torch.allclose(moved, first)
    run_card = json.loads((tmp_path / "run" / "model.json").read_text())
    assert run_card["cfg"] == "tiny.cfg" and run_card["cfg_text"] == TINY_CFG
    # its card holds its cfg: imported, resized, continued from with no cfg file at hand
    # (the card's "tiny.cfg" was looked up in the working folder and the shipped cfgs)
    from companion.vision.training.export import resize_onnx

    cfg_file.unlink()
    assert import_onnx(tmp_path / "run" / "model.onnx").anchors == net.anchors
    # no cfg given: the model's own, by its card, and the run's record names it (it named
    # the default cfg, which was not trained)
    own = dataclasses.replace(config, cfg=None, init_from=str(tmp_path / "run" / "model.onnx"))
    train(own, tmp_path / "run_own", progress=False)
    own_card = json.loads((tmp_path / "run_own" / "model.json").read_text())
    assert own_card["cfg"] == "tiny.cfg" and own_card["cfg_text"] == TINY_CFG
    assert own_card["training"]["config"]["cfg"] == "tiny.cfg"
    # a shipped cfg given by name is the one used (it was ignored, not being a file): here
    # not the graph's network, so refused
    with pytest.raises(ValueError, match="anchors"):
        train(dataclasses.replace(own, cfg="helipad-tiny-3l-m.cfg"), tmp_path / "x", progress=False)
    resize_onnx(tmp_path / "run" / "model.onnx", tmp_path / "r.onnx", 96, 64)
    assert import_onnx(tmp_path / "r.onnx").width == 96
    cfg_file.write_text(TINY_CFG)
    # continuing from that run's checkpoint keeps them frozen
    again = dataclasses.replace(config, init_from=str(tmp_path / "run" / "best.pt"))
    summary = train(again, tmp_path / "run2", progress=False)
    assert summary["training"]["batch_norm"] == "frozen (from an exported model)"


# The tiny network with its 8-filter 3x3 convolution replaced by a depthwise 3x3 and a 1x1:
# a cheaper student of the same depth there, the rest as it was.
DEPTHWISE_STUDENT_CFG = TINY_CFG.replace(
    "filters=8\nsize=3\nstride=1\npad=1\nactivation=leaky\n",
    "filters=4\nsize=3\nstride=1\npad=1\ngroups=4\nactivation=leaky\n"
    "[convolutional]\nbatch_normalize=1\nfilters=8\nsize=1\nstride=1\npad=1\n"
    "activation=leaky\n",
    1,
).replace("layers=-1, 4", "layers=-1, 5")


def _teacher(tmp_path: Path, box_map: str = "scaled") -> Path:
    from companion.vision.training.card import write_card
    from companion.vision.training.export import export_onnx, model_card

    cfg_file = tmp_path / "tiny.cfg"
    cfg_file.write_text(TINY_CFG)
    torch.manual_seed(3)
    net = build_model(str(cfg_file)).eval()
    net.set_anchors([(6.25, 5.5), (11.0, 9.75), (20.5, 17.0), (33.0, 30.25)])
    onnx_path = export_onnx(net, tmp_path / "teacher.onnx")
    card = model_card(
        net,
        cfg_name=str(cfg_file),
        operating_threshold=0.5,
        onnx_path=onnx_path,
        box_map=box_map,
    )
    write_card(card, tmp_path / "teacher.json")
    return onnx_path


def test_run_from_a_layer_is_the_forward_pass() -> None:
    torch.manual_seed(0)
    model = build_model(TINY_CFG).eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        whole = model(x)
        _, trunk = model.run(x, stop=3, record=[2])
        assert set(trunk) == {2} | (model.routed & {0, 1, 2})
        heads, _ = model.run(trunk[2], start=3, outputs=trunk)
    for a, b in zip(whole, heads, strict=True):
        torch.testing.assert_close(a, b)


def test_layer_map_of_a_replaced_block() -> None:
    from companion.vision.training.distill import map_layers

    teacher, student = build_model(TINY_CFG), build_model(DEPTHWISE_STUDENT_CFG)
    m = map_layers(teacher, student)
    # conv 4, pool | conv 8 -> (depthwise 4, 1x1 8) | pool, conv, pool, conv, yolo, route,
    # upsample | route -1, 4 -> route -1, 5 (the same layers, renumbered) | conv, yolo
    assert m.trunk == 2
    assert m.copied == {i: i + (i >= 3) for i in range(13) if i != 2}
    assert m.matched == ((2, 3),)  # the block's output, 8 channels in both
    assert m.new_layers(len(student.layers)) == [2, 3]


def test_layer_map_copies_nothing_that_reads_another_layer() -> None:
    from companion.vision.training.distill import Distiller, map_layers, prepare_student

    # a convolution inserted after layer 5: the route -3 behind it now reads the new layer,
    # so it, and everything that reads it, is new, although their sections are unchanged
    inserted = TINY_CFG.replace(
        "[convolutional]\nfilters=12",
        "[convolutional]\nbatch_normalize=1\nfilters=8\nsize=3\nstride=1\npad=1\n"
        "activation=leaky\n[convolutional]\nfilters=12",
        1,
    )
    teacher, student = build_model(TINY_CFG), build_model(inserted)
    m = map_layers(teacher, student)
    assert m.copied == {i: i for i in range(6)}
    assert m.trunk == 6
    assert m.new_layers(len(student.layers)) == list(range(6, 14))
    # a change behind the first head: the trunk stops before that head, whose output the
    # loss needs from both networks
    at = TINY_CFG.rindex("filters=12\nsize=1")
    late = TINY_CFG[:at] + "filters=12\nsize=3\npad=1" + TINY_CFG[at + len("filters=12\nsize=1") :]
    teacher.eval()
    student = build_model(late)
    m = map_layers(teacher, student)
    assert m.trunk == 7 and m.new_layers(len(student.layers)) == [11]
    prepare_student(teacher, student, m)
    total, parts = Distiller(teacher, student, m).loss(torch.rand(2, 3, 64, 64))
    assert float(total.detach()) > 0 and float(parts[2]) > 0


def test_distill_loss_is_zero_for_a_copy_and_compares_decoded_boxes() -> None:
    from companion.vision.training.distill import BOX_GAIN, distill_loss

    head = YoloHead(
        layer=0, stride=8, anchors=((16.0, 16.0), (32.0, 32.0)), classes=1, xy_scale=2.0
    )
    teacher = torch.zeros(1, 12, 2, 3)
    teacher[:, [4, 10]] = -30.0  # no pad anywhere...
    teacher[0, 4, 1, 2] = 30.0  # ...but one cell of the first anchor
    total, parts = distill_loss([teacher.clone()], [teacher], [], [head])
    torch.testing.assert_close(parts, torch.zeros(3))
    assert float(total) == 0.0
    student = teacher.clone()
    student[0, 0, 1, 2] += 1.0  # that cell's x logit: 2 * (sigmoid(1) - sigmoid(0)) cells
    student[0, 6, 0, 0] += 5.0  # a box where the teacher sees none: does not count
    _, parts = distill_loss([student], [teacher], [], [head])
    expected = BOX_GAIN * (2.0 * (torch.sigmoid(torch.tensor(1.0)) - 0.5)) ** 2
    torch.testing.assert_close(parts[0], expected, rtol=1e-4, atol=1e-6)
    assert float(parts[1]) == pytest.approx(0.0, abs=1e-6)
    student[0, 4, 1, 2] = 0.0  # the pad's objectness, lost: the objectness term sees it
    assert float(distill_loss([student], [teacher], [], [head])[1][1]) > 0.1


def test_distillation_learns_the_teacher(tmp_path: Path) -> None:
    from companion.vision.training.distill import (
        Distiller,
        DistillError,
        map_layers,
        prepare_student,
    )
    from companion.vision.training.export import import_onnx

    teacher = import_onnx(_teacher(tmp_path), cfg=TINY_CFG)
    student = build_model(DEPTHWISE_STUDENT_CFG)
    m = map_layers(teacher, student)
    new = prepare_student(teacher, student, m)
    assert new == [2, 3]
    assert student.anchors == teacher.anchors
    for i, j in m.copied.items():
        for a, b in zip(
            teacher.layers[i].state_dict().values(),
            student.layers[j].state_dict().values(),
            strict=True,
        ):
            torch.testing.assert_close(a, b)
    assert not any(p.requires_grad for p in student.layers[0].parameters())
    trunk_before = [p.clone() for p in student.layers[0].parameters()]
    distiller = Distiller(teacher, student, m)
    x = torch.rand(4, 3, 64, 64)
    first = float(distiller.loss(x)[0].detach())
    parts = distiller.loss(x)[1]
    assert parts.shape == (3,) and float(parts[2]) > 0  # the block's output is compared
    opt = torch.optim.Adam([p for p in student.parameters() if p.requires_grad], lr=3e-3)
    for _ in range(60):
        loss, _ = distiller.loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(distiller.loss(x)[0].detach()) < 0.3 * first
    for a, b in zip(trunk_before, student.layers[0].parameters(), strict=True):
        torch.testing.assert_close(a, b)  # frozen
    # a student with other heads cannot learn from this teacher
    other = build_model(
        TINY_CFG.replace("filters=12", "filters=18", 1).replace("mask=2,3", "mask=1,2,3")
    )
    with pytest.raises(DistillError, match="heads"):
        prepare_student(teacher, other, m)


def test_smoke_distillation_run(tmp_path: Path) -> None:
    from companion.vision.training.train import load_checkpoint, train

    teacher = _teacher(tmp_path, box_map="scaled")
    student_cfg = tmp_path / "student.cfg"
    student_cfg.write_text(DEPTHWISE_STUDENT_CFG)
    data = _yolo_folder(tmp_path / "data", 6)
    config = _tiny_train_config(student_cfg, data, epochs=2, batch=2, distill_from=str(teacher))
    summary = train(config, tmp_path / "run", progress=False)
    layers = summary["training"]["distilled_from"]["layers"]
    assert layers == {"copied": 12, "new": [2, 3], "trunk": 2, "feature_matched": [[2, 3]]}
    assert summary["training"]["batch_norm"] == "frozen (from an exported model)"
    history = [
        json.loads(line) for line in (tmp_path / "run" / "history.jsonl").read_text().splitlines()
    ]
    assert set(history[0]["loss"]) == {"box", "obj_cls", "feature"}
    card = json.loads((tmp_path / "run" / "model.json").read_text())
    assert card["input"]["box_map"] == "scaled"  # the teacher's, whose boxes it copies
    assert card["cfg"] == "student.cfg"
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    from companion.vision.training.export import import_onnx

    ref = import_onnx(teacher, cfg=TINY_CFG)
    torch.testing.assert_close(best.layers[0].conv.weight, ref.layers[0].conv.weight)
    assert not torch.allclose(
        best.layers[3].conv.weight, build_model(DEPTHWISE_STUDENT_CFG).layers[3].conv.weight
    )
    with pytest.raises(ValueError, match="exclude"):
        dataclasses.replace(config, init_from=str(teacher))
    # a teacher that is not there, or has no card, is refused before the data is read
    with pytest.raises(ValueError, match="no such file"):
        train(dataclasses.replace(config, distill_from=str(tmp_path / "x.onnx")), tmp_path / "r")
    teacher.with_suffix(".json").rename(tmp_path / "card.json")
    with pytest.raises(ValueError, match="no model card"):
        train(config, tmp_path / "r")
    with pytest.raises(ValueError, match=r"\.onnx"):
        dataclasses.replace(config, distill_from=str(tmp_path / "run" / "best.pt"))


def test_the_depthwise_cfg_is_the_shipped_one_with_three_blocks_replaced() -> None:
    # what `--distill-from` relies on: every other layer of -m is in -m-dw, in order
    from companion.vision.training.distill import map_layers
    from companion.vision.training.model import read_cfg

    m, dw = (read_cfg(n)[1] for n in ("helipad-tiny-3l-m.cfg", "helipad-tiny-3l-m-dw.cfg"))
    teacher, student = build_model(m), build_model(dw)
    layer_map = map_layers(teacher, student)
    assert layer_map.trunk == 12
    assert len(layer_map.copied) == len(teacher.layers) - 3
    assert layer_map.matched == ((12, 13), (21, 23), (28, 31))
    depthwise = [layer.conv for layer in student.layers if getattr(layer, "conv", None) is not None]
    assert [c.in_channels for c in depthwise if c.groups > 1] == [192, 128, 80]


def test_an_exported_model_is_written_again_at_another_input_size(tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    from companion.vision.detector import HelipadDetector
    from companion.vision.training.card import write_card
    from companion.vision.training.export import import_onnx, resize_onnx

    src = _teacher(tmp_path, box_map="pixel_centres")
    before = json.loads(src.with_suffix(".json").read_text())
    before["metrics"] = {"held_out": {"x": 1}, "validation": {"y": 2}, "best_epoch": 3}
    write_card(before, src.with_suffix(".json"))
    out = tmp_path / "out" / "wide.onnx"
    card = resize_onnx(src, out, 96, 48)
    assert card == json.loads(out.with_suffix(".json").read_text())
    assert (card["input"]["width"], card["input"]["height"]) == (96, 48)
    assert card["input"]["box_map"] == "pixel_centres"
    assert card["outputs"] == before["outputs"] and card["cfg"] == before["cfg"]
    assert card["training"]["resized_from"] == {
        "model": str(src),
        "width": 64,
        "height": 64,
        "operating_threshold": 0.5,
        "code_commit": before["code_commit"],
    }
    # the figures were taken at the old size: gone; the rest of the card kept
    assert card["metrics"] == {"best_epoch": 3}
    assert card["graph"] == before["graph"]
    # the same weights: the graph computes what the source network does at the new size
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert session.get_inputs()[0].shape == [1, 3, 48, 96]
    x = np.random.default_rng(2).random((1, 3, 48, 96), dtype=np.float32)
    with torch.no_grad():
        want = [t.numpy() for t in import_onnx(src)(torch.from_numpy(x))]
    for a, b in zip(session.run(None, {"images": x}), want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    assert HelipadDetector(out).input_size_px == (96, 48)
    # a size the network cannot take is refused, and nothing is written
    with pytest.raises(ValueError, match="multiple of the largest stride 8"):
        resize_onnx(src, tmp_path / "bad.onnx", 100, 64)
    assert not (tmp_path / "bad.onnx").exists()
    # in place
    resize_onnx(out, out, 32, 32)
    assert import_onnx(out).width == 32
    again = json.loads(out.with_suffix(".json").read_text())
    assert again["training"]["resized_from"]["width"] == 96


def test_companion_train_resizes_a_model_and_chooses_its_threshold_again(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("onnxruntime")
    from companion.cli import main

    src = _teacher(tmp_path)
    data = _yolo_folder(tmp_path / "val", 4)
    out = tmp_path / "small.onnx"
    common = ["--val", str(data), "--no-real", "--synthetic-val", "0", "--pad-free-val", "0"]
    common += ["--synth-dir", str(tmp_path / "synth")]
    assert main(["train", "--resize", str(src), "--size", "48x32", *common]) == 2
    assert "--resize needs --size WIDTHxHEIGHT and --export" in capsys.readouterr().err
    both = ["--rethreshold", str(src), "--size", "48x32", "--export", str(out)]
    assert main(["train", "--resize", str(src), *both, *common]) == 2
    assert "exclude each other" in capsys.readouterr().err
    # a size the model cannot take, with validation frames to render: refused first
    odd = ["--resize", str(src), "--size", "50x32", "--export", str(out), "--val", str(data)]
    odd += ["--no-real", "--synthetic-val", "2", "--synth-dir", str(tmp_path / "synth")]
    assert main(["train", *odd]) == 2
    assert "must be a multiple of the model's largest stride 8" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists()  # refused before anything was rendered
    gone = ["--resize", str(tmp_path / "none.onnx"), "--size", "48x32", "--export", str(out)]
    assert main(["train", *gone, *common]) == 2
    assert "none.onnx: no such model" in capsys.readouterr().err
    assert not out.exists()

    args = ["train", "--resize", str(src), "--size", "48x32", "--export", str(out), *common]
    assert main(args) == 0
    threshold = json.loads(capsys.readouterr().out)["operating_threshold"]
    card = json.loads(out.with_suffix(".json").read_text())
    assert (card["input"]["width"], card["input"]["height"]) == (48, 32)
    assert card["operating_threshold"] == threshold
    assert card["metrics"]["rethreshold"]["previous_threshold"] == 0.5
    assert set(card["metrics"]["validation"]) == {"val/val"}
    assert card["training"]["resized_from"]["model"] == str(src)
    # the source is untouched
    assert json.loads(src.with_suffix(".json").read_text())["input"]["width"] == 64


@pytest.mark.parametrize("cfg", ["yolov3-tiny-3l.cfg", "helipad-tiny-3l-m.cfg"])
def test_the_channels_last_layout_of_training_computes_the_same_network(cfg: str) -> None:
    torch.manual_seed(0)
    plain = build_model(cfg, width=96, height=64).train()
    nhwc = build_model(cfg, width=96, height=64).train()
    nhwc.load_state_dict(plain.state_dict())
    nhwc.to(memory_format=torch.channels_last)
    assert next(nhwc.parameters()).is_contiguous(memory_format=torch.channels_last)
    x = torch.rand(2, 3, 64, 96)
    criterion = YoloLoss(plain.heads, LossWeights())
    targets = torch.tensor([[0, 0, 40.0, 30.0, 20.0, 16.0], [1, 0, 60.0, 20.0, 30.0, 28.0]])
    steps = []
    for net, inp in ((plain, x), (nhwc, x.contiguous(memory_format=torch.channels_last))):
        opt = torch.optim.SGD(net.parameters(), lr=0.1)
        heads = net(inp)
        assert all(h.is_contiguous() for h in heads)  # the loss's views need the usual layout
        loss, _ = criterion(heads, targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps.append((loss.detach(), [h.detach() for h in heads], net.state_dict()))
    (loss_a, heads_a, state_a), (loss_b, heads_b, state_b) = steps
    torch.testing.assert_close(loss_a, loss_b, rtol=1e-4, atol=1e-5)
    for a, b in zip(heads_a, heads_b, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    if cfg == "yolov3-tiny-3l.cfg":
        # its stride-1 maxpool pads by repeating the edge, and the two layouts' kernels send
        # the gradient of a tie to different (equally valid) inputs
        return
    for name, value in state_a.items():
        torch.testing.assert_close(value, state_b[name], rtol=1e-4, atol=1e-4, msg=name)


@pytest.mark.parametrize("channels", [4, 16])
def test_a_batch_norm_trains_channels_last_as_it_does_in_the_usual_layout(channels: int) -> None:
    from companion.vision.training.model import BatchNorm2d

    model = build_model("helipad-tiny-3l-m.cfg", width=96, height=64)
    assert isinstance(model.layers[0].bn, BatchNorm2d)  # every convolution's
    torch.manual_seed(0)
    bns = [BatchNorm2d(channels, momentum=0.03, eps=1e-4).train() for _ in range(2)]
    x = torch.randn(4, channels, 32, 48) * 3 + 5
    outs, grads = [], []
    for bn, inp in ((bns[0], x.clone()), (bns[1], x.contiguous(memory_format=torch.channels_last))):
        inp.requires_grad_(True)
        y = bn(inp)
        if inp.is_contiguous(memory_format=torch.channels_last) and channels > 1:
            assert y.is_contiguous(memory_format=torch.channels_last)  # the layout it came in
        (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
        outs.append(y.detach())
        grads.append(inp.grad)
    # 4 channels: the usual layout's kernel on the same values; 16: torch's channels-last one
    assert (channels < BatchNorm2d.CONTIGUOUS_BELOW) == (channels == 4)
    tol = {"rtol": 0.0, "atol": 0.0} if channels == 4 else {}
    torch.testing.assert_close(outs[0], outs[1], **tol)
    torch.testing.assert_close(grads[0], grads[1], **tol)
    torch.testing.assert_close(bns[0].running_mean, bns[1].running_mean, **tol)
    torch.testing.assert_close(bns[0].running_var, bns[1].running_var, **tol)
    # against float64: the channels-last statistics kernel is the inexact one on 4 channels
    ref = torch.nn.functional.batch_norm(x.double(), None, None, training=True, eps=1e-4)
    w, b = bns[1].weight.double().view(1, -1, 1, 1), bns[1].bias.double().view(1, -1, 1, 1)
    assert (outs[1].double() - (ref * w + b)).abs().max() < 1e-5


def test_training_without_a_labelled_pad_is_refused_before_anything_is_rendered(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A `--train` folder whose labels/ folder is misnamed: every frame was pad-free, and
    the run trained to find nothing and exited 0, its card counting them as pad-free."""
    from companion.cli import main
    from companion.vision.training.train import train

    data = _yolo_folder(tmp_path / "data", 3)
    (data / "labels").rename(data / "Labels")
    # the one synthetic frame of _tiny_train_args is pad-free (frame 0), so it is no help
    for rendered in ([], ["--synthetic", "0"]):
        args = [*_tiny_train_args(tmp_path), *rendered, "--train", str(data)]
        assert main([*args, "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert "the --train frames have no labelled pad (is each folder's labels/ folder" in err
        assert "(there is Labels/: the name is labels/)" in err
        assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()
    # two synthetic frames hold a pad: the run goes on (with the warning)
    args = [*_tiny_train_args(tmp_path), "--synthetic", "2", "--train", str(data)]
    assert main([*args, "--out", str(tmp_path / "run")]) == 0
    assert "(there is Labels/: the name is labels/)" in capsys.readouterr().err
    labelled = _yolo_folder(tmp_path / "val", 3, seed=1)
    cfg_file = tmp_path / "tiny.cfg"
    config = _tiny_train_config(cfg_file, data, val_dirs=(str(labelled),))
    with pytest.raises(ValueError, match="the 3 training frames have no labelled pad"):
        train(config, tmp_path / "run-lib", progress=False)
    assert not (tmp_path / "run-lib" / "history.jsonl").exists()


def test_a_bad_label_is_refused_before_anything_is_rendered(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # it was found only once the synthetic frames were drawn (some 15 minutes by default)
    from companion.cli import main

    data = _yolo_folder(tmp_path / "data", 3)
    (data / "labels" / "2.txt").write_text("0 0.5 0.5 0.2 0.2\n1 0.5 0.5 0.2 0.2\n")
    args = [*_tiny_train_args(tmp_path), "--train", str(data), "--out", str(tmp_path / "run")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"--train {data}: {data / 'labels' / '2.txt'}:2: class 1: the detector has" in err
    assert not (tmp_path / "synth").exists()


def test_validation_frames_that_are_training_frames_are_told_of(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from companion.cli import main

    data = _yolo_folder(tmp_path / "data", 3)
    copy = tmp_path / "copy"
    shutil.copytree(data, copy)
    args = [*_tiny_train_args(tmp_path), "--train", str(data), "--val", str(copy)]
    assert main([*args, "--out", str(tmp_path / "run")]) == 0
    err = capsys.readouterr().err
    assert f"3 of the --val images are --train images ({copy / 'images'}/" in err
    other = _yolo_folder(tmp_path / "other", 3, seed=1)
    args = [*_tiny_train_args(tmp_path), "--train", str(data), "--val", str(other)]
    assert main([*args, "--out", str(tmp_path / "run2")]) == 0
    assert "--val images are --train images" not in capsys.readouterr().err


def test_a_run_folder_is_not_trained_over_unless_asked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Training again into a run's folder would replace its model and card (and unlink a
    refiner linked there), and the default --out is one folder: refused, before anything is
    rendered, unless --overwrite."""
    from companion.cli import main

    data = _yolo_folder(tmp_path / "data", 3)
    other = _yolo_folder(tmp_path / "other", 3, seed=1)
    args = [*_tiny_train_args(tmp_path), "--train", str(data), "--val", str(other)]
    run = tmp_path / "run"
    assert main([*args, "--out", str(run)]) == 0
    card = (run / "model.json").read_bytes()
    capsys.readouterr()
    assert main([*args, "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert f"--out {run}: holds a run (model.onnx, model.json, summary.json, best.pt" in err
    assert "--overwrite to train over it" in err
    assert (run / "model.json").read_bytes() == card
    assert main([*args, "--out", str(run), "--overwrite"]) == 0
    capsys.readouterr()
    # a run that trains nothing has no --out to train over
    assert main(["train", "--rethreshold", str(run / "model.onnx"), "--overwrite"]) == 2
    assert "--overwrite is for a training run's --out" in capsys.readouterr().err
    # an empty folder, one of other files, or one that a run stopped in its first epoch left
    # (its history alone), is a folder like any other
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("mine")
    (tmp_path / "empty" / "history.jsonl").write_text("")
    assert main([*args, "--out", str(tmp_path / "empty")]) == 0


def test_a_run_card_written_again_takes_its_summary_along(tmp_path: Path) -> None:
    """A refiner linked, or a threshold chosen again by the runtime, rewrites a run's
    `model.json`; its `summary.json` said the old threshold and no refiner."""
    from companion.vision.training.card import write_card

    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text(
        json.dumps({"operating_threshold": 0.8, "metrics": {"a": 1}, "training": {"t": 1}})
    )
    card = {"operating_threshold": 0.4, "metrics": {"b": 2}, "box_refiner": {"model": "r.onnx"}}
    write_card(card, run / "model.json")
    assert json.loads((run / "summary.json").read_text()) == {**card, "training": {"t": 1}}
    del card["box_refiner"]
    write_card(card, run / "model.json")
    assert "box_refiner" not in json.loads((run / "summary.json").read_text())
    # another card's name, or a summary that is not JSON: the summary is left alone
    write_card({"operating_threshold": 0.1}, run / "other.json")
    assert json.loads((run / "summary.json").read_text())["operating_threshold"] == 0.4
    (run / "summary.json").write_text("{not json")
    write_card(card, run / "model.json")
    assert (run / "summary.json").read_text() == "{not json"
