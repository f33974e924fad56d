"""The convergence rule on synthetic validation curves, and what evaluate and the claims do with its verdict."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models.deeplab import ATROUS_RATES, DeepLabV3, aspp_rates
from models.trained.convergence import MAX_FINAL_GAIN, assess


def _history(values: list[float], every: int = 100, monitor: str = "val/miou") -> list[dict]:
    return [{"epoch": 0, "step": every * (k + 1), "metrics": {monitor: v}} for k, v in enumerate(values)]


def test_a_curve_still_rising_is_not_converged() -> None:
    rising = [0.2 + 0.05 * k for k in range(12)]  # +5 points per validation to the end
    verdict = assess(_history(rising), "val/miou")
    assert not verdict.converged and "still rising" in verdict.reason
    assert verdict.final_gain == pytest.approx(rising[-1] - rising[7])


def test_a_plateau_is_converged() -> None:
    plateau = [0.6 * (1 - math.exp(-k / 1.5)) for k in range(15)]  # flat well before the last third
    verdict = assess(_history(plateau), "val/miou")
    assert verdict.converged and verdict.final_gain is not None and verdict.final_gain < MAX_FINAL_GAIN


def test_a_falling_curve_counts_as_converged_the_best_checkpoint_is_scored() -> None:
    overfit = [0.3, 0.5, 0.6, 0.62, 0.61, 0.59, 0.57, 0.55, 0.54]
    assert assess(_history(overfit), "val/miou").converged


def test_an_early_lucky_validation_does_not_hide_a_curve_still_rising() -> None:
    # measured shape (glasshouse UNet, validation every 40 steps): 64 at the first validation, then 41 climbing to 61
    lucky = [0.64] + [0.41 + 0.2 * (k / 16) for k in range(17)]
    verdict = assess(_history(lucky, every=40), "val/miou")
    assert not verdict.converged and "still rising" in verdict.reason


def test_too_few_validations_are_not_judged_converged() -> None:
    assert not assess(_history([0.5, 0.5, 0.5]), "val/miou").converged
    late_only = [{"step": s, "metrics": {"val/miou": 0.5}} for s in (100, 200, 300, 1000)]
    verdict = assess(late_only, "val/miou")  # a single validation in the last third
    assert not verdict.converged and "too few" in verdict.reason


def test_nan_and_other_metrics_are_ignored() -> None:
    entries = _history([0.5] * 8) + [{"step": 900, "metrics": {"val/miou": float("nan"), "val/loss": 0.1}}]
    verdict = assess(entries, "val/miou")
    assert verdict.converged and len(verdict.values) == 8


@settings(max_examples=60, deadline=None)
@given(
    level=st.floats(0.05, 0.95),
    noise=st.floats(0.0, 0.003),
    n=st.integers(6, 40),
    seed=st.integers(0, 1000),
)
def test_any_flat_curve_with_small_noise_converges_and_adding_a_late_rise_undoes_it(
    level: float, noise: float, n: int, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    flat = list(level + noise * rng.standard_normal(n))
    assert assess(_history(flat), "val/miou").converged
    rise = [v + (0.05 if k >= n - 2 else 0.0) for k, v in enumerate(flat)]  # +5 points in the last validations
    assert not assess(_history(rise), "val/miou").converged


# ------------------------------------------------------------------------------------------- DeepLabV3's ASPP


@pytest.mark.parametrize(("size", "stride"), [((64, 48), 8), ((96, 64), 8), ((128, 96), 8), ((64, 48), 16)])
def test_aspp_rates_fit_the_feature_map_at_small_sizes(size: tuple[int, int], stride: int) -> None:
    width, height = size
    side = min(width, height) // stride
    rates = aspp_rates(stride, height, width)
    assert max(rates) < max(side, 2) and min(rates) >= 1  # every branch sees the map beyond its centre tap


def test_aspp_rates_are_torchvision_s_where_the_map_is_large_enough() -> None:
    assert aspp_rates(8, 480, 640) == ATROUS_RATES[8] == (12, 24, 36)
    assert aspp_rates(16, 704, 416) == ATROUS_RATES[16]


def test_deeplab_defaults_to_output_stride_8_and_its_logit_map_is_twice_as_fine() -> None:
    import torch

    model = DeepLabV3(3, width=1 / 16, atrous_rates=aspp_rates(8, 48, 64)).eval()
    assert model.output_stride == 8 and model.atrous_rates == (2, 3, 5)
    features = model.encode(torch.rand(1, 3, 48, 64))[0]
    assert features.shape[-2:] == (6, 8)  # stride 16 gave 3x4
    with torch.no_grad():
        assert model(torch.rand(1, 3, 48, 64)).shape == (1, 3, 48, 64)


def test_a_deeplab_training_records_its_scaled_rates_as_a_deviation() -> None:
    from stages.train import TrainConfig
    from stages.train.run import deviations

    small = TrainConfig.model_validate({"experiment": "deeplabv3-random", "size": [64, 48]})
    (note,) = deviations(small)
    assert "[2, 3, 5] instead of [12, 24, 36]" in note
    assert deviations(TrainConfig.model_validate({"experiment": "deeplabv3-random", "size": [640, 480]})) == []
    assert deviations(TrainConfig.model_validate({"experiment": "unet-random", "size": [64, 48]})) == []
