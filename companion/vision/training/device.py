"""Where a training run's steps run, shared by `train` and `box_refiner`: "cpu" (the default),
or "cuda" / "cuda:N" for a GPU where torch was built with CUDA and sees one.

Only the steps move: the batches are augmented on the CPU (in the loader's processes), and
validation, the threshold and the export run the exported float32 graph in onnxruntime on
the CPU, as the model ships. Checkpoints are written with their tensors on the CPU, so that
they load on any machine. Checking a name needs no torch (the commands and the configs check
it before anything is loaded); `torch_device` then asks torch whether the device is there.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

__all__ = ["DEVICE_HELP", "DeviceError", "check_device", "describe_device", "torch_device"]

_NAME = re.compile(r"cpu|cuda(:\d+)?")

DEVICE_HELP = "cpu, cuda or cuda:N (a GPU)"


class DeviceError(ValueError):
    """A device that is not a training device's name, or that this machine does not have."""


def check_device(name: str) -> None:
    """Raises DeviceError unless `name` is "cpu", "cuda" or "cuda:N"."""
    if not _NAME.fullmatch(name):
        raise DeviceError(f"device must be {DEVICE_HELP}, got {name!r}")


def torch_device(name: str) -> torch.device:
    """The torch device `name` names, refused (DeviceError, saying why) where this machine or
    this build of torch does not have it: before hours of data are loaded, not at the first
    step."""
    import torch

    check_device(name)
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = (
                f"this torch ({torch.__version__}) was built without CUDA"
                if torch.version.cuda is None
                else f"torch (CUDA {torch.version.cuda}) sees no GPU"
            )
            raise DeviceError(f"device {name}: {why}")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise DeviceError(
                f"device {name}: torch sees {count} GPU(s), cuda:0 to cuda:{count - 1}"
            )
    return device


def describe_device(device: torch.device) -> str | None:
    """The GPU's name for a model card, or None on the CPU (the card's machine names that)."""
    import torch

    if device.type != "cuda":
        return None
    return f"{torch.cuda.get_device_name(device)} ({device}, CUDA {torch.version.cuda})"
