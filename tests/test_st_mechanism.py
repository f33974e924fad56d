"""An ST model fed a real, non-identity registration differs from its T twin (same weights), and what it carries is
exactly the hand-registered state.

Scene: a fronto-parallel plane 1 m in front of the camera; the camera moves 4 cm sideways between the two frames,
so with fx = 100 px every point moves exactly 4 px to the right (Δ = (4, 0) from ``models.registration``). At the
fusion levels of the field preset (full resolution, 1/2, 1/4) that is a shift of 4, 2 and 1 cells: integer, so the
hand-registered state (the map shifted by hand, 0.1 where nothing lands) must match bit for bit.
"""

from __future__ import annotations

import torch

from models.recurrent import PRIOR_FILL, build_model
from models.registration import compute_shift

H, W = 48, 64
FX = 100.0
MOVE = 0.04  # m: 4 px at 1 m


def _twins() -> tuple[torch.nn.Module, torch.nn.Module]:
    torch.manual_seed(0)
    st = build_model("st-atte", 3, "field", width=0.0625)
    t = build_model("t-atte", 3, "field", width=0.0625)
    t.load_state_dict(st.state_dict())
    return st.eval(), t.eval()


def _registration() -> tuple[torch.Tensor, torch.Tensor]:
    depth = torch.ones(1, H, W)
    K = torch.tensor([[FX, 0.0, (W - 1) / 2], [0.0, FX, (H - 1) / 2], [0.0, 0.0, 1.0]])
    T_cj_ci = torch.eye(4)
    T_cj_ci[0, 3] = MOVE  # a point of camera i is 4 cm further along x in camera j
    shift, target_depth = compute_shift(depth, T_cj_ci, K)
    return shift, target_depth


def _hand_registered(state: torch.Tensor, cells: int) -> torch.Tensor:
    out = torch.full_like(state, PRIOR_FILL)
    out[..., cells:] = state[..., :-cells]
    return out


def test_the_synthetic_motion_is_a_4_pixel_shift() -> None:
    shift, depth = _registration()
    valid = ~torch.isnan(shift[..., 0])
    assert torch.allclose(shift[valid], torch.tensor([4.0, 0.0]).expand(int(valid.sum()), 2), atol=1e-4)
    assert bool(valid[0, :, : W - 4].all()) and not bool(
        valid[0, :, W - 4 :].any()
    )  # the last 4 columns leave the image
    assert torch.allclose(depth[valid], torch.ones(()))


def test_st_with_a_real_shift_differs_from_its_t_twin_and_carries_the_hand_registered_state() -> None:
    st, t = _twins()
    shift, depth = _registration()
    torch.manual_seed(1)
    frames = torch.rand(1, 2, 3, H, W)
    with torch.inference_mode():
        st_logits = st(frames, shift[:, None], depth[:, None])
        t_logits = t(frames)
        assert (st_logits - t_logits).abs().max() > 1e-3, "the registration changed nothing: ST behaves like T"

        # streaming: the state of frame 0, registered by the model, equals the same state shifted by hand
        st.reset()
        st.step(frames[:, 0])
        state = st.state
        assert state is not None and set(state) == {"F1", "F2", "F3"}
        registered = st._register(state, shift, depth)
        for level, h in state.items():
            cells = 4 * h.shape[-1] // W  # 4 px at full resolution -> 4, 2, 1 cells
            assert torch.equal(registered[level], _hand_registered(h, cells)), level

        # ... and ST's output on frame 1 is the T twin's output with that hand-registered prior
        second = st.step(frames[:, 1], (shift, depth))
        hand = {level: _hand_registered(h, 4 * h.shape[-1] // W) for level, h in state.items()}
        by_hand, _ = t._frame(frames[:, 1], hand, None)
        assert torch.equal(second, by_hand)
        assert torch.allclose(second, st_logits, atol=1e-5)  # streaming = sequence forward


def test_st_with_identity_registration_is_exactly_its_t_twin() -> None:
    """The ablation's premise: Δ = 0 everywhere (valid) makes the ST network compute what T computes."""
    st, t = _twins()
    torch.manual_seed(2)
    frames = torch.rand(2, 4, 3, H, W)
    shift = torch.zeros(2, 3, H, W, 2)
    depth = torch.zeros(2, 3, H, W)  # unknown depth: every cell receives only its own source anyway
    with torch.inference_mode():
        assert torch.equal(st(frames, shift, depth), t(frames))
