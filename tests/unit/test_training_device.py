"""Where training runs (`--device`): the names, the refusals, and what the CUDA runtime is
asked. No GPU is here: its runtime's answers are faked at the lowest layer (the
`torch.cuda` queries); the steps themselves run on the CPU in test_training.py."""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from companion.vision.training import device as dev  # noqa: E402
from companion.vision.training import precision  # noqa: E402
from companion.vision.training.device import DeviceError  # noqa: E402

NO_CUDA = not torch.cuda.is_available()


@pytest.mark.parametrize("name", ["cpu", "cuda", "cuda:0", "cuda:12"])
def test_training_device_names_are_accepted(name: str) -> None:
    dev.check_device(name)


@pytest.mark.parametrize("name", ["gpu", "CUDA", "cuda:", "cuda:-1", "cuda:0:1", "cpu:0", "mps"])
def test_other_device_names_are_refused(name: str) -> None:
    with pytest.raises(DeviceError, match=r"device must be cpu, cuda or cuda:N \(a GPU\)"):
        dev.check_device(name)


def test_the_training_configs_refuse_a_bad_device() -> None:
    from companion.vision.training.box_refiner import RefinerConfig
    from companion.vision.training.train import TrainConfig

    with pytest.raises(DeviceError, match="got 'gpu'"):
        TrainConfig(device="gpu")
    with pytest.raises(DeviceError, match="got 'cuda:x'"):
        RefinerConfig(train=(), out_dir="x", device="cuda:x")


@pytest.mark.skipif(not NO_CUDA, reason="this machine has a GPU")
def test_cuda_is_refused_where_torch_has_none(monkeypatch: pytest.MonkeyPatch) -> None:
    if torch.version.cuda is None:
        with pytest.raises(DeviceError, match=r"device cuda: this torch \(.*\) was built without"):
            dev.torch_device("cuda")
    monkeypatch.setattr(torch.version, "cuda", "12.8")  # a CUDA build on a machine with no GPU
    with pytest.raises(DeviceError, match=r"device cuda:0: torch \(CUDA 12.8\) sees no GPU"):
        dev.torch_device("cuda:0")
    assert dev.torch_device("cpu") == torch.device("cpu")


def _two_gpus(monkeypatch: pytest.MonkeyPatch, capability: tuple[int, int] = (9, 0)) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda d=None: "NVIDIA H100 80GB HBM3")
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda d=None: capability)
    monkeypatch.setattr(torch.version, "cuda", "13.0")


def test_a_gpu_the_runtime_lists_is_taken_and_one_it_does_not_is_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _two_gpus(monkeypatch)
    assert dev.torch_device("cuda") == torch.device("cuda")
    assert dev.torch_device("cuda:1") == torch.device("cuda:1")
    seen = r"device cuda:2: torch sees 2 GPU\(s\), cuda:0 to cuda:1"
    with pytest.raises(DeviceError, match=seen):
        dev.torch_device("cuda:2")


def test_the_card_names_the_gpu_the_steps_ran_on(monkeypatch: pytest.MonkeyPatch) -> None:
    from companion.vision.training.train import _machine

    assert dev.describe_device(torch.device("cpu")) is None
    assert "steps on" not in _machine(2, torch.device("cpu"))
    _two_gpus(monkeypatch)
    gpu = dev.describe_device(torch.device("cuda:1"))
    assert gpu == "NVIDIA H100 80GB HBM3 (cuda:1, CUDA 13.0)"
    assert _machine(2, torch.device("cuda:1")).endswith(f"2 torch threads; steps on {gpu}")


def test_slow_bfloat16_is_warned_of_on_the_device_that_runs_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cpu, gpu = torch.device("cpu"), torch.device("cuda:0")
    assert precision.slow_bf16_warning("fp32", cpu) is None
    monkeypatch.setattr(precision, "has_bf16_units", lambda: False)
    assert precision.slow_bf16_warning("bf16", cpu) == precision.SLOW_BF16_WARNING
    monkeypatch.setattr(precision, "has_bf16_units", lambda: True)
    assert precision.slow_bf16_warning("bf16", cpu) is None
    _two_gpus(monkeypatch, capability=(7, 5))  # Turing: no bfloat16 units
    assert precision.slow_bf16_warning("bf16", gpu) == (
        "cuda:0 has no bfloat16 units: precision bf16 will be slow"
    )
    assert precision.slow_bf16_warning("fp32", gpu) is None
    _two_gpus(monkeypatch, capability=(8, 0))  # Ampere
    assert precision.slow_bf16_warning("bf16", gpu) is None


def test_autocast_is_that_of_the_device() -> None:
    with precision.autocast("bf16", "cpu"):
        assert torch.is_autocast_enabled("cpu")
    assert not torch.is_autocast_enabled("cpu")
    with precision.autocast("fp32", "cpu"):
        assert not torch.is_autocast_enabled("cpu")
    with pytest.warns(UserWarning, match="CUDA is not available") if NO_CUDA else nullcontext():
        on_gpu = precision.autocast("bf16", "cuda")  # (built here; entered only on a GPU)
    assert on_gpu.device == "cuda" and on_gpu.fast_dtype == torch.bfloat16


def test_the_distillation_loss_stays_on_its_inputs_device() -> None:
    # the meta device computes shapes only, and refuses a tensor of another device as a GPU
    # does: the sums once started on the CPU, and a run without feature terms stacked a CPU
    # zero with the GPU's terms
    from companion.vision.training.distill import distill_loss
    from companion.vision.training.model import YoloHead

    head = YoloHead(layer=0, stride=8, anchors=((16.0, 16.0), (32.0, 32.0)), classes=1)
    t = torch.zeros(1, 12, 2, 3, device="meta")
    total, parts = distill_loss([t.clone()], [t], [], [head])
    assert total.device.type == "meta" and parts.device.type == "meta"
    assert parts.shape == (3,)


@pytest.mark.skipif(not NO_CUDA, reason="this machine has a GPU")
@pytest.mark.parametrize("command", ["train", "train-refiner"])
def test_the_training_commands_refuse_a_gpu_this_machine_lacks_before_rendering(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli import main

    args = [command, "--device", "cuda", "--no-real", "--synth-dir", str(tmp_path / "synth")]
    args += ["--out", str(tmp_path / "run"), "--synthetic", "1", "--synthetic-val", "1"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "device cuda: " in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", ["train", "train-refiner"])
def test_the_training_commands_refuse_a_device_name_as_usage(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli import main

    with pytest.raises(SystemExit) as stop:
        main([command, "--device", "gpu", "--out", str(tmp_path / "run")])
    assert stop.value.code == 2
    assert "argument --device: device must be cpu, cuda or cuda:N" in capsys.readouterr().err
