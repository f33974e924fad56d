"""The speed switches of ``train``: precision checks, channels_last, torch.compile's fallback (no stores needed)."""

from __future__ import annotations

import pytest
import torch

from models.recurrent import build_model
from stages.train import TrainError
from stages.train.speed import apply_speed_options, check_precision


def test_a_precision_the_cpu_cannot_run_names_the_device_and_the_choices() -> None:
    with pytest.raises(TrainError, match=r"'16-mixed' cannot run on cpu.*32-true, bf16-mixed"):
        check_precision("16-mixed", on_gpu=False)
    check_precision("bf16-mixed", on_gpu=False)
    check_precision("32-true", on_gpu=False)


def test_compile_that_cannot_work_is_one_notice_and_eager_mode() -> None:
    model = build_model("t-gru", 3, width=1 / 16)
    notices: list[str] = []

    def no_compiler() -> None:
        raise RuntimeError("Compiler: cc is not found.\nmore lines")

    assert not apply_speed_options(model, channels_last=False, compile=True, notice=notices.append, probe=no_compiler)
    assert len(notices) == 1 and "eager mode" in notices[0] and "cc is not found" in notices[0]
    assert model(torch.rand(1, 2, 3, 32, 32)).shape == (1, 3, 32, 32)  # still runs, uncompiled


def test_channels_last_gives_the_same_logits() -> None:
    torch.manual_seed(0)
    model = build_model("st-atte", 3, width=1 / 16).eval()
    frames = torch.rand(2, 3, 3, 32, 48)
    shifts, depths = torch.full((2, 2, 32, 48, 2), 1.5), torch.ones(2, 2, 32, 48)
    with torch.no_grad():
        before = model(frames, shifts, depths)
        assert not apply_speed_options(model, channels_last=True, compile=False, notice=print)
        after = model(frames, shifts, depths)
    assert model.backbone.encoder[0][0].weight.is_contiguous(memory_format=torch.channels_last)
    assert (after - before).abs().max() <= 1e-5
