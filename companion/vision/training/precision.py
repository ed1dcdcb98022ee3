"""The arithmetic a training run's forward passes use, shared by `train` and `box_refiner`.

"bf16" runs them in bfloat16 autocast (convolutions and matrix products; weights, optimiser
and losses stay float32). It pays only where the CPU has bfloat16 units. Importing it needs
no torch (the commands take their `--precision` choices from here).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, get_args

if TYPE_CHECKING:
    import torch

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[str, ...] = get_args(Precision)


def check_precision(precision: str) -> None:
    """Raises ValueError unless `precision` is one of `PRECISIONS`."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")


def has_bf16_units() -> bool:
    """Whether this CPU computes in bfloat16 natively."""
    # AVX512-BF16 (Cooper Lake, Zen 4 on) or AMX (Sapphire Rapids on): without them oneDNN
    # converts to and from float32 around every bfloat16 kernel.
    import torch

    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def autocast(precision: Precision, device_type: str = "cpu") -> torch.autocast:
    """The autocast context of `precision` on `device_type` ("cpu" or "cuda"; a no-op one for
    "fp32")."""
    import torch

    return torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision == "bf16")


def slow_bf16_warning(precision: Precision, device: torch.device) -> str | None:
    """What to warn of where `precision` is "bf16" and `device` computes it slowly: a CPU
    without bfloat16 units, or a GPU older than Ampere's (which emulates it); else None."""
    import torch

    if precision != "bf16":
        return None
    if device.type == "cuda":
        fast = torch.cuda.get_device_capability(device) >= (8, 0)
        return None if fast else f"{device} has no bfloat16 units: precision bf16 will be slow"
    return None if has_bf16_units() else SLOW_BF16_WARNING


SLOW_BF16_WARNING = "this CPU has no bfloat16 units: precision bf16 will be slower than fp32"
