"""The training speed switches of params.yaml ``train``: ``precision``, ``channels_last`` and ``compile``.

Each is checked or applied before the first batch, so that a precision the device cannot run is a clear error at
the start, and a ``torch.compile`` that cannot work here (inductor on the CPU needs a C++ compiler) is one notice,
after which the run goes on in eager mode. Measured effects on this machine: docs/measured.md.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from stages.train.errors import TrainError

#: Lightning precision strings each device runs (the CPU's autocast is bfloat16 only).
CPU_PRECISIONS = ("32-true", "bf16-mixed")
CUDA_PRECISIONS = ("32-true", "16-mixed", "bf16-mixed")


def supported_precisions(on_gpu: bool) -> tuple[str, ...]:
    """The precisions of :data:`CUDA_PRECISIONS` the visible GPU runs (bf16 needs Ampere or newer), or the CPU's."""
    if not on_gpu:
        return CPU_PRECISIONS
    if torch.cuda.is_available() and not torch.cuda.is_bf16_supported():
        return ("32-true", "16-mixed")
    return CUDA_PRECISIONS


def check_precision(precision: str, on_gpu: bool) -> None:
    """A :class:`TrainError` naming the device and the precisions it runs when it cannot run ``precision``."""
    choices = supported_precisions(on_gpu)
    if precision in choices:
        return
    device = torch.cuda.get_device_name() if on_gpu and torch.cuda.is_available() else "cpu"
    why = (
        "float16 autocast is a CUDA feature (the CPU's autocast is bfloat16)"
        if precision == "16-mixed" and not on_gpu
        else "the device does not run it"
    )
    raise TrainError(
        f"train.precision {precision!r} cannot run on {device}: {why}. Choose one of {', '.join(choices)} "
        "(params.yaml train.precision, or --precision)."
    )


def _probe_compile() -> None:
    """Compile and run a tiny function: raises where inductor cannot work (no C++ compiler, unsupported platform)."""
    import torch._dynamo

    fn = torch.compile(lambda x: torch.relu(x) * 2 + 1, dynamic=False)
    fn(torch.ones(4))
    torch._dynamo.reset()


def apply_speed_options(
    model: nn.Module,
    channels_last: bool,
    compile: bool,
    notice: Callable[[str], None],
    probe: Callable[[], None] = _probe_compile,
) -> bool:
    """``channels_last`` memory format and ``torch.compile`` (in place: the state dict keeps its keys) on ``model``.

    Returns whether the model was compiled: where compiling fails (``probe`` raises), ``notice`` is told once and
    the model stays eager.
    """
    if channels_last:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    if not compile:
        return False
    try:
        probe()
    except Exception as exc:  # inductor raises several types (no compiler: a CppCompileError or a RuntimeError)
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        notice(
            f"train.compile: torch.compile cannot work here ({type(exc).__name__}: {first}); "
            "training in eager mode (inductor on the CPU needs a C++ compiler, e.g. apt-get install g++)"
        )
        return False
    model.compile()
    return True
