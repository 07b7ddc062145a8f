"""The hidden-layer activations of the stacked trainers: tanh by numpy's SIMD kernel, and ReLU.

Why: torch's CPU ``tanh`` (the 2.13 CPU wheel) runs element by element, about 10 times slower than
numpy's vectorised ``np.tanh`` on the same float32 tensor (``python -m workbench.bench activations``),
and torch's tanh of the hidden layers took about a third of an off-policy gradient step. :func:`tanh`
computes the forward pass with ``np.tanh`` on the tensor's memory and the backward pass as torch's own
``tanh_backward`` (``grad * (1 - y^2)``). numpy's float32 tanh is within 2 units in the last place of
the exact value (torch's within 1), which is float rounding of the size that batched against single
matmuls already give; it is element-wise and the same for an element wherever it lies in the array,
so an agent's result does not depend on its group.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any, Literal

import numpy as np
import torch


class _NumpyTanh(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        y = _forward(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        out: torch.Tensor = torch.ops.aten.tanh_backward(grad, y)
        return out


_kernel: Literal["numpy", "torch"] = "numpy"


@contextlib.contextmanager
def tanh_kernel(name: Literal["numpy", "torch"]) -> Iterator[None]:
    """Within the block :func:`tanh` computes with ``name``'s kernel (the benchmark's side-by-side)."""
    global _kernel
    if name not in ("numpy", "torch"):
        raise ValueError(f"tanh kernel must be 'numpy' or 'torch', got {name!r}")
    before, _kernel = _kernel, name
    try:
        yield
    finally:
        _kernel = before


def _forward(x: torch.Tensor) -> torch.Tensor:
    values = x.detach()
    numpy_ok = values.device.type == "cpu" and values.dtype in (torch.float32, torch.float64)
    if _kernel == "torch" or not numpy_ok:
        return torch.tanh(values)
    return torch.from_numpy(np.tanh(values.contiguous().numpy()))


def tanh(x: torch.Tensor) -> torch.Tensor:
    """``tanh(x)`` with autograd (see the module docstring); without a gradient, no autograd node."""
    if x.requires_grad and torch.is_grad_enabled():
        out: torch.Tensor = _NumpyTanh.apply(x)  # type: ignore[no-untyped-call]
        return out
    return _forward(x)


def activation(name: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """The hidden-layer activation ``name`` (``"tanh"`` or ``"relu"``, SB3's ``activation_fn``)."""
    if name == "tanh":
        return tanh
    if name == "relu":
        return torch.relu
    raise ValueError(f"activation must be 'tanh' or 'relu', got {name!r}")


class Tanh(torch.nn.Module):
    """:func:`tanh` as a module, to stand in for ``torch.nn.Tanh`` (it has no parameters)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh(x)


@contextlib.contextmanager
def numpy_tanh(module: torch.nn.Module) -> Iterator[None]:
    """Within the block every ``torch.nn.Tanh`` inside ``module`` computes as :func:`tanh` (an SB3 policy
    fitted by the workbench's own loops, e.g. the DP clone); restored on exit, so its state dict, its
    saved zip and SB3's own training are unchanged."""
    swapped: list[tuple[torch.nn.Module, str, torch.nn.Module]] = []
    for parent in module.modules():
        for name, child in parent.named_children():
            if type(child) is torch.nn.Tanh:
                swapped.append((parent, name, child))
    try:
        for parent, name, _ in swapped:
            setattr(parent, name, Tanh())
        yield
    finally:
        for parent, name, child in swapped:
            setattr(parent, name, child)
