"""Models: sizes, shapes, recurrence through the warp, overfitting, T/ST equivalence, streaming, reloading.

Everything runs at width 1/16 on 3x32x32 frames (sequences of 3) so the file stays within seconds on 2 cores.
"""

from __future__ import annotations

import io

import pytest
import torch

from models.base import count_parameters
from models.deeplab import DeepLabV3
from models.errors import ModelError
from models.recurrent import SSMA, ConvGRU, RecurrentSegmenter, build_model
from models.unet import UNet

RECURRENT = ["t-gru", "st-gru", "t-atte", "st-atte"]
ALL = ["unet", "deeplabv3", *RECURRENT]
K, B, N, H, W = 3, 2, 3, 32, 32
WIDTH = 1 / 16
FILL = 0.1


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: on 2 shared cores OpenMP's spinning threads slow tiny kernels down 10-30x under load."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def translate_warp(features: torch.Tensor, shift: torch.Tensor, target_depth: torch.Tensor) -> torch.Tensor:
    """A test stand-in for the registration warp: a whole-image integer translation by the shift at pixel (0, 0).

    Differentiable in ``features``, identity for zero shift, empty cells filled with 0.1 like the real warp.
    """
    out = torch.full_like(features, FILL)
    h, w = features.shape[-2:]
    for b in range(features.shape[0]):
        du = int(round(float(shift[b, 0, 0, 0]) * w / shift.shape[2]))
        dv = int(round(float(shift[b, 0, 0, 1]) * h / shift.shape[1]))
        if abs(du) >= w or abs(dv) >= h:
            continue
        out[b, :, max(dv, 0) : h + min(dv, 0), max(du, 0) : w + min(du, 0)] = features[
            b, :, max(-dv, 0) : h - max(dv, 0), max(-du, 0) : w - max(du, 0)
        ]
    return out


def make_model(name: str, seed: int = 0, **kwargs: object) -> torch.nn.Module:
    torch.manual_seed(seed)
    kwargs.setdefault("width", WIDTH)
    if name in RECURRENT:
        kwargs.setdefault("warp", translate_warp)
    return build_model(name, K, **kwargs)  # type: ignore[arg-type]


def sequence(seed: int = 0, shift_px: float = 0.0, n: int = N) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(B, n, 3, H, W, generator=g)
    shifts = torch.full((B, n - 1, H, W, 2), shift_px)
    depths = torch.ones(B, n - 1, H, W)
    return frames, shifts, depths


def run(
    model: torch.nn.Module, name: str, frames: torch.Tensor, shifts: torch.Tensor, depths: torch.Tensor
) -> torch.Tensor:
    return model(frames[:, -1]) if name in ("unet", "deeplabv3") else model(frames, shifts, depths)


# ---------------------------------------------------------------------------------------------------- sizes
def test_parameter_counts_match_the_paper() -> None:
    with torch.device("meta"):
        unet = build_model("unet", 3)
        st_atte = build_model("st-atte", 3, "field")
        deeplab = build_model("deeplabv3", 3)
    assert count_parameters(unet) == pytest.approx(34.5e6, rel=0.003)
    assert count_parameters(st_atte) == pytest.approx(42.3e6, rel=0.003)
    assert count_parameters(deeplab) == pytest.approx(39.6e6, rel=0.003)  # torchvision deeplabv3_resnet50, no aux


def test_unet_exposes_the_named_fusion_levels() -> None:
    model = UNet(K, width=WIDTH)
    seen: dict[str, tuple[int, ...]] = {}
    model(torch.rand(1, 3, H, W), hook=lambda level, f: seen.setdefault(level, tuple(f.shape)) and f)
    c = 4  # 64 / 16
    assert seen == {
        "F3": (1, 8 * c, H // 4, W // 4),
        "F2": (1, 4 * c, H // 2, W // 2),
        "F1": (1, 2 * c, H, W),
        "F0": (1, c, H, W),
    }
    assert list(seen) == ["F3", "F2", "F1", "F0"]  # decoder order


def test_default_fusion_levels_per_preset() -> None:
    def levels(name: str, preset: str) -> tuple[str, ...]:
        return make_model(name, preset=preset).levels  # type: ignore[union-attr,return-value]

    assert levels("st-gru", "field") == ("F1", "F2") and levels("st-gru", "glasshouse") == ("F0", "F1")
    assert levels("st-atte", "field") == ("F1", "F2", "F3") and levels("t-atte", "glasshouse") == ("F0", "F1", "F2")
    model = make_model("st-atte")
    assert isinstance(model, RecurrentSegmenter) and model.registered
    assert all(isinstance(c, SSMA) for c in model.cells.values())
    model = make_model("t-gru")
    assert isinstance(model, RecurrentSegmenter) and not model.registered
    assert all(isinstance(c, ConvGRU) for c in model.cells.values())


@pytest.mark.parametrize("name", ALL)
def test_output_shapes(name: str) -> None:
    model = make_model(name).eval()
    frames, shifts, depths = sequence(shift_px=2.0)
    with torch.no_grad():
        assert run(model, name, frames, shifts, depths).shape == (B, K, H, W)
        if name in RECURRENT:
            assert model(frames, shifts, depths, return_all=True).shape == (B, N, K, H, W)
            assert model(frames[:, :1]).shape == (B, K, H, W)  # a single frame needs no registration


def test_deeplab_output_strides_and_recurrent_variant() -> None:
    x = torch.rand(1, 3, H, W)
    for stride in (8, 16):
        model = DeepLabV3(K, width=WIDTH, output_stride=stride).eval()
        seen = {}
        with torch.no_grad():
            assert model(x, hook=lambda level, f, seen=seen: seen.setdefault(level, f)).shape == (1, K, H, W)
        assert seen["aspp"].shape[-2:] == (H // stride, W // stride)
    model = make_model("st-gru", backbone="deeplabv3", output_stride=8).eval()
    frames, shifts, depths = sequence()
    with torch.no_grad():
        assert model(frames, shifts, depths).shape == (B, K, H, W)


# ------------------------------------------------------------------------------------------- recurrence
@pytest.mark.parametrize("name", ["st-gru", "st-atte"])
def test_gradients_reach_previous_frames_through_the_warp(name: str) -> None:
    warped: list[torch.Tensor] = []

    def recording_warp(features: torch.Tensor, shift: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        features.retain_grad()
        warped.append(features)
        return translate_warp(features, shift, depth)

    model = make_model(name, warp=recording_warp)
    frames, shifts, depths = sequence(shift_px=2.0)
    frames.requires_grad_(True)
    model(frames, shifts, depths).square().mean().backward()
    levels = len(model.levels)  # type: ignore[arg-type]
    assert len(warped) == (N - 1) * levels  # every level's state, every frame but the first
    for features in warped:
        assert features.grad is not None and features.grad.abs().sum() > 0
    assert frames.grad is not None
    for t in range(N - 1):  # earlier frames influence the last one only through the carried state
        assert frames.grad[:, t].abs().sum() > 0


@pytest.mark.parametrize("fusion", ["gru", "atte"])
def test_t_and_st_agree_under_identity_motion_and_differ_otherwise(fusion: str) -> None:
    t_model = make_model(f"t-{fusion}").eval()
    st_model = make_model(f"st-{fusion}", seed=1).eval()
    st_model.load_state_dict(t_model.state_dict())  # same weights, the only difference is registration
    frames, shifts, depths = sequence(shift_px=0.0)
    with torch.no_grad():
        assert torch.equal(t_model(frames), st_model(frames, shifts, depths))
        moved = sequence(shift_px=8.0)
        assert not torch.allclose(t_model(frames), st_model(frames, moved[1], moved[2]))


@pytest.mark.parametrize("name", RECURRENT)
def test_streaming_equals_sequence_forward(name: str) -> None:
    model = make_model(name).eval()
    frames, shifts, depths = sequence(seed=3, shift_px=4.0, n=4)
    with torch.no_grad():
        expected = model(frames, shifts, depths, return_all=True)
        model.reset()
        for t in range(frames.shape[1]):
            registration = None if t == 0 else (shifts[:, t - 1], depths[:, t - 1])
            torch.testing.assert_close(model.step(frames[:, t], registration), expected[:, t], rtol=0, atol=1e-6)
        assert set(model.state) == set(model.levels)
        model.reset()
        torch.testing.assert_close(model.step(frames[:, 0]), expected[:, 0], rtol=0, atol=1e-6)


def test_streaming_st_without_registration_is_a_clear_error() -> None:
    model = make_model("st-atte").eval()
    frames, _, _ = sequence()
    with torch.no_grad():
        model.step(frames[:, 0])
        with pytest.raises(ModelError, match="registration"):
            model.step(frames[:, 1])
        make_model("t-atte").eval().step(frames[:, 0])


# --------------------------------------------------------------------------------------------- training
@pytest.mark.slow
@pytest.mark.parametrize("name", ALL)
def test_one_batch_overfits(name: str) -> None:
    model = make_model(name).train()
    frames, shifts, depths = sequence(seed=5, shift_px=2.0)
    g = torch.Generator().manual_seed(0)
    # random labels on 16x16 blocks (DeepLabV3's feature grid at output stride 16), learnable in a few steps
    labels = torch.randint(0, K, (B, H // 16, W // 16), generator=g).repeat_interleave(16, 1).repeat_interleave(16, 2)
    labels[:, :2] = 255  # unannotated rows count nowhere
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(40):
        optimiser.zero_grad()
        loss = torch.nn.functional.cross_entropy(run(model, name, frames, shifts, depths), labels, ignore_index=255)
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 5, f"{name}: loss {losses[0]:.3f} -> {losses[-1]:.3f}"


@pytest.mark.parametrize("name", ALL)
def test_state_dict_reload_gives_the_same_predictions(name: str) -> None:
    model = make_model(name)
    frames, shifts, depths = sequence(seed=7, shift_px=2.0)
    with torch.no_grad():
        run(model.train(), name, frames, shifts, depths)  # move BN running statistics off their defaults
        expected = run(model.eval(), name, frames, shifts, depths)
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    buffer.seek(0)
    reloaded = make_model(name, seed=123)
    reloaded.load_state_dict(torch.load(buffer, weights_only=True))
    with torch.no_grad():
        assert torch.equal(run(reloaded.eval(), name, frames, shifts, depths), expected)


# ------------------------------------------------------------------------------------------- bad inputs
def test_bad_requests_are_clear_errors() -> None:
    with pytest.raises(ModelError, match="multiples of 16"):
        UNet(K, width=WIDTH)(torch.rand(1, 3, 30, 32))
    with pytest.raises(ModelError, match="multiples of 8"):
        DeepLabV3(K, width=WIDTH, output_stride=8)(torch.rand(1, 3, 36, 32))
    with pytest.raises(ModelError, match="unknown model"):
        build_model("st-lstm", K)
    with pytest.raises(ModelError, match="offers"):
        build_model("st-gru", K, width=WIDTH, levels=("F7",))
    model = make_model("st-gru")
    frames, shifts, depths = sequence()
    with pytest.raises(ModelError, match="needs shifts"):
        model(frames)
    with pytest.raises(ModelError, match="registrations per sample"):
        model(frames, shifts[:, :1], depths[:, :1])
    with pytest.raises(ModelError, match="does not fit"):
        model(frames, shifts[:, :, :16], depths)


# ---------------------------------------------------------------------------------------- the real warp
@pytest.mark.parametrize("fusion", ["gru", "atte"])
def test_default_warp_identity_motion_matches_t_and_carries_gradients(fusion: str) -> None:
    from models.registration import compute_shift

    t_model = make_model(f"t-{fusion}", preset="glasshouse").eval()
    st_model = build_model(f"st-{fusion}", K, "glasshouse", width=WIDTH)  # default warp: models.registration
    st_model.load_state_dict(t_model.state_dict())
    st_model.eval()
    frames, _, _ = sequence()
    depth = torch.full((B * (N - 1), H, W), 0.8)
    K_cam = torch.tensor([[30.0, 0.0, 15.5], [0.0, 30.0, 15.5], [0.0, 0.0, 1.0]])
    shift, target = compute_shift(depth, torch.eye(4).expand(B * (N - 1), 4, 4), K_cam)  # a robot standing still
    shifts, depths = shift.view(B, N - 1, H, W, 2), target.view(B, N - 1, H, W)
    with torch.no_grad():
        assert torch.equal(st_model(frames, shifts, depths), t_model(frames))

    moving = torch.eye(4).repeat(B * (N - 1), 1, 1)
    moving[:, 0, 3] = 0.05  # 5 cm sideways: ~2 px at 0.8 m
    shift, target = compute_shift(depth, moving, K_cam)
    shifts, depths = shift.view(B, N - 1, H, W, 2), target.view(B, N - 1, H, W)
    with torch.no_grad():  # the shared ShiftField path equals calling the plain warp per level
        from models.registration import warp

        injected = build_model(f"st-{fusion}", K, "glasshouse", width=WIDTH, warp=warp)
        injected.load_state_dict(t_model.state_dict())
        assert torch.equal(injected.eval()(frames, shifts, depths), st_model(frames, shifts, depths))
    frames.requires_grad_(True)
    st_model.train()(frames, shifts, depths).square().mean().backward()
    assert frames.grad is not None and frames.grad[:, 0].abs().sum() > 0


# ------------------------------------------------------------------------------ the batched sequence forward
def _randomise_batchnorm(model: torch.nn.Module, seed: int) -> None:
    """Running statistics and affine parameters away from their initial values, so eval mode is not a no-op."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                c = module.num_features
                module.running_mean.copy_(0.2 * torch.randn(c, generator=g))
                module.running_var.copy_(0.5 + torch.rand(c, generator=g))
                module.weight.copy_(0.5 + torch.rand(c, generator=g))
                module.bias.copy_(0.2 * torch.randn(c, generator=g))


EQUALITY_CASES = [
    (name, preset, backbone)
    for name in RECURRENT
    for preset, backbone in (("field", "unet"), ("glasshouse", "unet"), ("field", "deeplabv3"))
]


@pytest.mark.parametrize(("name", "preset", "backbone"), EQUALITY_CASES)
def test_sequence_forward_equals_the_per_frame_forward(name: str, preset: str, backbone: str) -> None:
    """Eval mode: the batched sequence forward gives the per-frame forward's logits (last frame and return_all) and
    streaming step's, for both presets' fusion levels, GRU and attention, UNet and DeepLabV3, with the real warp."""
    torch.manual_seed(3)
    model = build_model(name, K, preset, width=WIDTH if backbone == "unet" else 1 / 8, backbone=backbone)  # type: ignore[arg-type]
    _randomise_batchnorm(model, 4)
    model.eval()
    n, h, w = 5, 64, 96
    g = torch.Generator().manual_seed(5)
    frames = torch.rand(B, n, 3, h, w, generator=g)
    shifts = 3 * torch.randn(B, n - 1, h, w, 2, generator=g)
    shifts[:, :, :6] = float("nan")  # invalid rows (no depth)
    depths = 0.5 + torch.rand(B, n - 1, h, w, generator=g)
    with torch.no_grad():
        new = model(frames, shifts, depths)
        old = model._forward_per_frame(frames, shifts, depths)
        new_all = model(frames, shifts, depths, return_all=True)
        old_all = model._forward_per_frame(frames, shifts, depths, return_all=True)
        model.reset()
        for t in range(n):
            streamed = model.step(frames[:, t], None if t == 0 else (shifts[:, t - 1], depths[:, t - 1]))
        # the earlier frames matter (the recurrence is not bypassed)
        changed = frames.clone()
        changed[:, -2] = torch.rand(B, 3, h, w, generator=g)
        other = model(changed, shifts, depths)
    assert new.shape == (B, K, h, w) and new_all.shape == (B, n, K, h, w)
    assert (new - old).abs().max() <= 1e-5
    assert (new_all - old_all).abs().max() <= 1e-5
    assert (new_all[:, -1] - new).abs().max() <= 1e-5
    assert (streamed - new).abs().max() <= 1e-5
    assert not torch.equal(other, new)


def test_sequence_forward_with_an_injected_warp_equals_the_per_frame_forward() -> None:
    model = make_model("st-atte").eval()
    frames, shifts, depths = sequence(seed=2, shift_px=3.0, n=4)
    with torch.no_grad():
        assert (model(frames, shifts, depths) - model._forward_per_frame(frames, shifts, depths)).abs().max() <= 1e-5


def test_return_all_of_a_still_model_is_a_clear_error() -> None:
    from models.trained import TrainedModelError, forward

    frames, _, _ = sequence()
    with pytest.raises(TrainedModelError, match="still-image model"):
        forward(make_model("unet"), "unet", frames, return_all=True)
    logits = forward(make_model("t-gru"), "t-gru", frames, return_all=True)
    assert logits.shape == (B, N, K, H, W)


@pytest.mark.slow
def test_training_with_batchnorm_over_all_frames_still_converges() -> None:
    """Training mode: the batched stages' BatchNorm takes its statistics over B*N frames; the loss still falls."""
    torch.manual_seed(0)
    model = build_model("st-atte", K, "field", width=WIDTH).train()
    frames, _, _ = sequence(seed=6, n=5)
    g = torch.Generator().manual_seed(1)
    shifts = torch.randn(B, 4, H, W, 2, generator=g)
    depths = 1 + torch.rand(B, 4, H, W, generator=g)
    labels = torch.randint(0, K, (B, H // 8, W // 8), generator=g).repeat_interleave(8, 1).repeat_interleave(8, 2)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(25):
        optimiser.zero_grad()
        loss = torch.nn.functional.cross_entropy(model(frames, shifts, depths), labels)
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 3, f"loss {losses[0]:.3f} -> {losses[-1]:.3f}"
