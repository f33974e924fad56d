"""Feature-map registration of paper §III-A/B: shift matrices Δ and the z-buffered warp, in torch.

This is the one implementation of the registration: the ``register`` stage precomputes Δ with it
(CPU or GPU) and a network calls it on the fly. It is device-agnostic (every tensor is created on the
device of its inputs), batched and vectorised (no Python loop over pixels or batch items, no
GPU->CPU synchronisation), and does no I/O.

Conventions (docs/architecture.md): pixel centres at integer coordinates, so an image of width W covers
``u`` in ``(-0.5, W - 0.5)``; ``T_cj_ci`` maps points of camera i into camera j; depth is z along the
optical axis, in metres. Shifts are ``[B, H, W, 2]`` = (du, dv) as the store and the paper index
them (:func:`compute_shift` returns a view of channel-first planes, which is what the resize reads).

The two steps:

* :func:`compute_shift` — back-project every pixel ``q`` of ``depth_i``, move it by ``T_cj_ci``,
  project it: ``Δ(q) = π(T_cj_ci π⁻¹(q, d_q)) − q`` and ``z_j``, its depth in camera j (paper Eq. 2-3).
  A pixel is invalid (Δ = NaN, z_j = 0) when it has no depth, lands behind camera j or outside image j.
* :func:`warp` — registers a feature map ``[B, C, h, w]`` of frame i into frame j with the
  full-resolution Δ: Δ is resized to ``h×w`` and scaled (Eq. 4), each source cell's feature vector is
  sent to the cell its shifted centre falls in, the source nearest to camera j wins where several
  land together (the z-buffer), and cells nothing lands in get ``fill`` (0.1, as the authors).

Why each choice:

* **Validity-aware resize.** Eq. 4 resizes Δ bilinearly. Invalid pixels carry no shift; blending a
  placeholder (0 or NaN) into valid neighbours would drag their shift towards zero or poison them.
  The resize is therefore a *normalised* bilinear interpolation: validity is interpolated alongside
  and each cell's value is the weighted mean of its valid taps only. A cell is valid when any of its
  taps is (the feature exists everywhere, only its motion must be estimated). At the full
  resolution the resize is skipped, so Δ is used bit for bit. ``align_corners=False`` is the pixel
  convention in which Eq. 4's scaling by ``w/W`` is exact (a shift of δ full-resolution pixels is
  δ·w/W low-resolution pixels), and it is what the authors used.
* **Destination by rounding.** The shifted centre ``q + Δ'`` falls in the cell whose centre is
  nearest, ``floor(x + 0.5)``; this matches the ``(-0.5, W - 0.5)`` image extent of :func:`compute_shift`.
  The authors truncate (``int()``), which moves every feature up to a cell to the top-left (half a
  cell on average); ``rounding="trunc"`` reproduces that for comparison.
* **Deterministic z-buffer.** Each landing source gets one int64 key: the IEEE-754 bits of its
  (positive, float32) ``z_j`` in the high word — for positive floats the bit pattern orders like the
  value — and its source index in the low word. ``scatter_reduce("amin")`` keeps the smallest key per
  destination: the nearest source, ties broken by the smallest source index. ``min`` is exact and
  order-independent, so the result is the same on any device, thread count or run, unlike the
  authors' duplicate-index assignment, whose winner is undefined on the GPU. Sources whose depth in
  j is unknown (only possible for a static pair, see below) rank behind every known depth.
* **Empty cells 0.1.** As the paper (§III-A) and the authors' code: a small non-zero value keeps
  gradients of later layers well-scaled where nothing was registered.
* **Zero motion is an exact identity.** When the camera did not move (``|T_cj_ci − I| <=
  static_tolerance``) every pixel stays where it is whatever its depth, including pixels without a
  reading, so :func:`compute_shift` returns Δ = 0 everywhere and the warp copies the map bit for bit.
  The authors' code wipes the prior in that case. Static pairs are common: a robot that stands still,
  and sequences clamped at the start of a recording, which repeat a frame.
* **Differentiable in the features.** The warp is a ``gather`` of the winning source per cell; its
  gradient flows into the source features (each source reaches at most one cell, so no gradients are
  summed out of order). Δ itself is data, not a learned quantity: no gradient flows into it.

Speed on the CPU: masked writes (``masked_fill``, ``where``) cost 10-20x a plain arithmetic pass in
this torch build, so :func:`compute_shift` masks by arithmetic (adding 0/valid, i.e. 0 or NaN) and
needs ~20 full-image passes; one 640x480 pair at a time keeps its temporaries in the cache and is
about twice as fast per pair as batches of 8 (benchmarks/bench_register.py). On a GPU, batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from models.errors import RegistrationError

Rounding = Literal["round", "trunc"]

#: Value of registered cells that no source feature landed in (paper §III-A; the authors' code: 0.1).
EMPTY_FILL = 0.1
#: ``|T_cj_ci - I|`` (max abs entry, metres / radians-like) at or below which a pair counts as static.
#: Pose products of a frame with itself differ from I by ~1e-16; a real motion of 1e-9 m moves a point
#: at 0.3 m by ~1e-6 px, so nothing is lost by treating it as none.
STATIC_TOLERANCE = 1e-9
#: Tolerance of the rigidity check: ``|R^T R - I|``, ``|det R - 1|`` and the bottom row.
RIGID_TOLERANCE = 1e-6

_NO_KEY = torch.iinfo(torch.int64).max
_LOW_WORD = 0xFFFFFFFF


# ----------------------------------------------------------------------------------------- camera motion


def relative_camera_motion(T_base_camera: Tensor, T_odom_base_i: Tensor, T_odom_base_j: Tensor) -> Tensor:
    """Paper Eq. 1, batched: ``T_cj_ci = inv(T_base_camera) @ inv(T_odom_base_j) @ T_odom_base_i @ T_base_camera``.

    Inverses of rigid transforms are exact (rotation transposed). Compute it in float64 and cast the
    result: poses far from the odometry origin lose millimetres in float32 before the difference is taken.
    """
    dtype = torch.promote_types(torch.promote_types(T_base_camera.dtype, T_odom_base_i.dtype), T_odom_base_j.dtype)
    E, Ti, Tj = (x.to(dtype) for x in (T_base_camera, T_odom_base_i, T_odom_base_j))
    return _rigid_inverse(E) @ _rigid_inverse(Tj) @ Ti @ E


def _rigid_inverse(T: Tensor) -> Tensor:
    R_t = T[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -(R_t @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def check_rigid(T: Tensor, what: str = "pose", tolerance: float = RIGID_TOLERANCE) -> None:
    """Raise :class:`RegistrationError` unless every ``T[..., 4, 4]`` is a finite rigid transform.

    This synchronises with the device (it looks at values), so the stage calls it once per batch of
    poses before any work; a network would not call it per layer.
    """
    if T.shape[-2:] != (4, 4):
        raise RegistrationError(f"{what} must be [..., 4, 4] homogeneous transforms, got shape {tuple(T.shape)}.")
    flat = T.reshape(-1, 4, 4).double()
    finite = torch.isfinite(flat).all(dim=(1, 2))
    R = flat[:, :3, :3]
    eye = torch.eye(3, dtype=flat.dtype, device=flat.device)
    orth = (R.transpose(1, 2) @ R - eye).abs().amax(dim=(1, 2))
    det = torch.where(
        finite,
        torch.linalg.det(torch.where(finite[:, None, None], R, eye)),
        torch.zeros((), dtype=flat.dtype, device=flat.device),
    )
    bottom = (flat[:, 3] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=flat.dtype, device=flat.device)).abs().amax(dim=1)
    ok = finite & (orth <= tolerance) & ((det - 1).abs() <= tolerance) & (bottom <= tolerance)
    if bool(ok.all()):
        return
    k = int((~ok).nonzero()[0, 0])
    if not bool(finite[k]):
        reason = "it holds NaN or infinite values"
    elif float(bottom[k]) > tolerance:
        reason = f"its bottom row is {flat[k, 3].tolist()}, not [0, 0, 0, 1]"
    else:
        reason = f"its rotation is not orthonormal (|R^T R - I| = {float(orth[k]):.2e}, det R = {float(det[k]):.6f})"
    raise RegistrationError(f"{what} #{k} is not a rigid transform: {reason}.")


# --------------------------------------------------------------------------------------------- shift Δ


def compute_shift(
    depth: Tensor,
    T_cj_ci: Tensor,
    K: Tensor,
    *,
    static_tolerance: float = STATIC_TOLERANCE,
) -> tuple[Tensor, Tensor]:
    """Shift matrices Δ and target depths for a batch of frame pairs (paper Eq. 2-3).

    ``depth``: ``[B, H, W]`` (or ``[H, W]``) source depth in metres; ``<= 0`` or non-finite = no reading.
    ``T_cj_ci``: ``[B, 4, 4]`` (or ``[4, 4]``) camera motion i -> j. ``K``: ``[3, 3]`` or ``[B, 3, 3]``
    pinhole intrinsics of both frames (one camera).

    Returns ``shift [B, H, W, 2]`` = (du, dv) in pixels, NaN where invalid, and ``target_depth
    [B, H, W]`` = z_j in metres, 0 where invalid (or, for a static pair, where depth_i has no reading).
    Computed in the floating dtype of ``depth`` (float32 at least).
    """
    if depth.ndim == 2:
        depth = depth[None]
    if T_cj_ci.ndim == 2:
        T_cj_ci = T_cj_ci[None]
    if depth.ndim != 3:
        raise RegistrationError(f"depth must be [B, H, W] (or [H, W]) in metres, got shape {tuple(depth.shape)}.")
    B, H, W = depth.shape
    if T_cj_ci.shape != (B, 4, 4) and T_cj_ci.shape != (1, 4, 4):
        raise RegistrationError(
            f"T_cj_ci must be [{B}, 4, 4] for {B} depth image(s), got shape {tuple(T_cj_ci.shape)}."
        )
    if K.shape not in ((3, 3), (B, 3, 3), (1, 3, 3)):
        raise RegistrationError(f"K must be [3, 3] or [{B}, 3, 3], got shape {tuple(K.shape)}.")
    dtype = torch.promote_types(depth.dtype, torch.float32) if depth.is_floating_point() else torch.float32
    device = depth.device
    # No reading (0, NaN, inf) -> 0, so that every later value is finite or fails a comparison.
    d = torch.nan_to_num(depth.to(dtype), nan=0.0, posinf=0.0, neginf=0.0)
    T = T_cj_ci.to(device=device, dtype=dtype).expand(B, 4, 4)
    Kb = K.to(device=device, dtype=dtype).reshape(-1, 3, 3).expand(B, 3, 3)
    fx, fy = Kb[:, 0, 0].view(B, 1, 1), Kb[:, 1, 1].view(B, 1, 1)
    cx, cy = Kb[:, 0, 2].view(B, 1, 1), Kb[:, 1, 2].view(B, 1, 1)

    # Speed: ~20 full-size passes, all plain arithmetic or comparisons. Masked writes (masked_fill,
    # where) cost 10-20x an arithmetic pass on the CPU, so invalid pixels are made NaN by adding
    # 0/valid (0 or NaN) instead. Per-row and per-column terms are [B, H, 1] / [B, 1, W] and cheap.
    u = torch.arange(W, device=device, dtype=dtype).view(1, 1, W)
    v = torch.arange(H, device=device, dtype=dtype).view(1, H, 1)
    x_ray = (u - cx) / fx  # [B, 1, W]: X/Z of each column
    y_ray = (v - cy) / fy  # [B, H, 1]: Y/Z of each row
    R, t = T[:, :3, :3], T[:, :3, 3]

    def moved(k: int, gain: Tensor | float = 1.0) -> Tensor:
        """gain * k-th coordinate of T (d * ray), ray = (x, y, 1): gain * (d * (R_k . ray) + t_k)."""
        row = (gain * R[:, k, 1]).view(B, 1, 1) * y_ray + (gain * R[:, k, 2]).view(B, 1, 1)  # [B, H, 1]
        along = torch.addcmul(row, (gain * R[:, k, 0]).view(B, 1, 1), x_ray)  # [B, H, W]
        return torch.addcmul((gain * t[:, k]).view(B, 1, 1), d, along)

    Z = moved(2)
    inv_z = torch.reciprocal(Z)
    u_j = torch.addcmul(cx, moved(0, fx.view(B)), inv_z)
    v_j = torch.addcmul(cy, moved(1, fy.view(B)), inv_z)
    # Valid: a reading, in front of camera j, inside image j, i.e. u_j in (-0.5, W - 0.5) (the cells
    # that rounding reaches). NaN and inf fail these comparisons.
    valid = torch.minimum(d, Z) > 0
    valid &= u_j > -0.5
    valid &= u_j < W - 0.5
    valid &= v_j > -0.5
    valid &= v_j < H - 0.5
    valid_f = valid.to(dtype)
    nan_where_invalid = torch.div(torch.zeros((), dtype=dtype, device=device), valid_f)  # 0 or 0/0 = NaN
    planes = torch.empty((B, 2, H, W), dtype=dtype, device=device)
    torch.sub(u_j.add_(nan_where_invalid), u, out=planes[:, 0])
    torch.sub(v_j.add_(nan_where_invalid), v, out=planes[:, 1])
    target_depth = Z.mul_(valid_f)  # Z is finite (d is): 0 where invalid

    # A camera that did not move: every pixel stays put, with or without a depth reading (exact identity).
    static = (T - torch.eye(4, dtype=dtype, device=device)).abs().amax(dim=(1, 2)) <= static_tolerance
    if device.type != "cpu" or bool(static.any()):  # on the CPU the test is free; on a GPU, avoid the sync
        s = static.view(B, 1, 1)
        planes = torch.where(s[:, None], 0.0, planes)
        target_depth = torch.where(s, d, target_depth)  # d is 0 where there is no reading
    # [B, H, W, 2] as the store and the paper index it; a view of channel-first planes, which is what
    # the resize of the warp reads.
    return planes.permute(0, 2, 3, 1), target_depth


# ------------------------------------------------------------------------------------------------ warp


def resize_shift(shift: Tensor, target_depth: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Δ and z_j for a feature map of ``size = (h, w)``: paper Eq. 4, without letting invalid pixels in.

    Normalised bilinear interpolation (``align_corners=False``): each output cell is the weighted mean
    of its *valid* taps; it is invalid (NaN / 0) only when none of its taps is. Shifts are then scaled by
    ``(w/W, h/H)``. At ``size == (H, W)`` the inputs come back unchanged.
    """
    _check_shift(shift, target_depth)
    B, H, W, _ = shift.shape
    h, w = int(size[0]), int(size[1])
    if (h, w) == (H, W):
        return shift, target_depth
    if h < 1 or w < 1:
        raise RegistrationError(f"cannot resize a shift matrix to {h}x{w}.")
    dtype = torch.promote_types(shift.dtype, torch.float32)
    device = shift.device
    # Planes: du·m, dv·m, m, z·k, k with m = Δ valid, k = z_j known. Arithmetic masking, as in compute_shift.
    planes = torch.empty((B, 5, H, W), dtype=dtype, device=device)
    du, dv = shift[..., 0].to(dtype), shift[..., 1].to(dtype)
    valid = du == du  # False for NaN
    valid &= dv == dv
    torch.nan_to_num(du, nan=0.0, posinf=0.0, neginf=0.0, out=planes[:, 0])
    torch.nan_to_num(dv, nan=0.0, posinf=0.0, neginf=0.0, out=planes[:, 1])
    planes[:, 2] = valid
    planes[:, 0] *= planes[:, 2]
    planes[:, 1] *= planes[:, 2]
    torch.nan_to_num(target_depth.to(dtype), nan=0.0, posinf=0.0, neginf=0.0, out=planes[:, 3])
    planes[:, 3] *= planes[:, 2]
    torch.gt(planes[:, 3], 0, out=planes[:, 4])
    small = F.interpolate(planes, size=(h, w), mode="bilinear", align_corners=False)  # small: no speed concerns
    weight, zweight = small[:, 2:3], small[:, 4]
    ok = weight > 0
    # Eq. 4: normalise by the valid weight, then scale (du, dv) by (w/W, h/H)
    scale = torch.tensor([w / W, h / H], dtype=dtype, device=device).view(1, 2, 1, 1)
    resized = (small[:, :2] / torch.where(ok, weight, 1.0) * scale).masked_fill_(~ok, float("nan"))
    zok = ok[:, 0] & (zweight > 0)
    depth = (small[:, 3] / torch.where(zok, zweight, 1.0)).masked_fill_(~zok, 0.0)
    return resized.permute(0, 2, 3, 1), depth


def splat_index(shift: Tensor, target_depth: Tensor, rounding: Rounding = "round") -> tuple[Tensor, Tensor]:
    """For every destination cell, the source cell that wins it: ``(winner [B, h*w] int64, hit [B, h*w] bool)``.

    ``shift``/``target_depth`` must already be at the feature map's size (see :func:`resize_shift`).
    ``winner`` is 0 where ``hit`` is False. Depends only on Δ, so one call serves every feature map
    of that size (several channels groups, hidden states, labels).
    """
    _check_shift(shift, target_depth)
    if rounding not in ("round", "trunc"):
        raise RegistrationError(f"rounding must be 'round' or 'trunc', got {rounding!r}.")
    B, h, w, _ = shift.shape
    if h * w >= 2**31:
        raise RegistrationError(f"a {h}x{w} map has too many cells for the z-buffer key (at most 2^31).")
    device = shift.device
    s = shift.float()
    x = torch.arange(w, device=device, dtype=torch.float32).view(1, 1, w) + s[..., 0]
    y = torch.arange(h, device=device, dtype=torch.float32).view(1, h, 1) + s[..., 1]
    if rounding == "round":
        cx, cy = torch.floor(x + 0.5), torch.floor(y + 0.5)
    else:
        cx, cy = torch.trunc(x), torch.trunc(y)
    # NaN (invalid) fails every comparison; sources that land nowhere go to one spare bucket past the
    # end, which keeps the scatter free of boolean indexing (a GPU->CPU sync).
    lands = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    dest = cy.nan_to_num(0.0).long() * w + cx.nan_to_num(0.0).long()
    dest += torch.arange(B, device=device).view(B, 1, 1) * (h * w)
    dest.masked_fill_(~lands, B * h * w)

    # z-buffer key: positive float32 bits order like their values; unknown depth ranks last (+inf).
    z = target_depth.float()
    z = torch.where(z > 0, z, float("inf"))
    source = torch.arange(h * w, device=device, dtype=torch.int64).view(1, h, w)
    key = (z.view(torch.int32).to(torch.int64) << 32) | source
    keys = torch.full((B * h * w + 1,), _NO_KEY, dtype=torch.int64, device=device)
    keys.scatter_reduce_(0, dest.reshape(-1), key.reshape(-1), reduce="amin", include_self=True)
    keys = keys[:-1].view(B, h * w)
    hit = keys != _NO_KEY
    winner = (keys & _LOW_WORD).masked_fill_(~hit, 0)
    return winner, hit


def warp_with_index(features: Tensor, winner: Tensor, hit: Tensor, fill: float = EMPTY_FILL) -> Tensor:
    """Apply a :func:`splat_index` result to ``features [B, C, h, w]``: gather the winners, fill the rest."""
    B, C, h, w = features.shape
    if winner.shape != (B, h * w) or hit.shape != (B, h * w):
        raise RegistrationError(f"splat index {tuple(winner.shape)} does not fit features {tuple(features.shape)}.")
    flat = features.reshape(B, C, h * w)
    moved = torch.gather(flat, 2, winner[:, None, :].expand(B, C, h * w))
    # `where`, not moved * hit + fill: that would be faster on the CPU, but an empty cell would then
    # read 0 * (some source feature), NaN when that feature is NaN/inf (e.g. warping a depth map).
    fill_value = torch.full((), fill, dtype=features.dtype, device=features.device)
    return torch.where(hit[:, None, :], moved, fill_value).view(B, C, h, w)


def warp(
    features: Tensor,
    shift: Tensor,
    target_depth: Tensor,
    *,
    rounding: Rounding = "round",
    fill: float = EMPTY_FILL,
) -> Tensor:
    """Register ``features [B, C, h, w]`` of frame i into frame j with a Δ of any resolution.

    ``shift [B, H, W, 2]`` and ``target_depth [B, H, W]`` come from :func:`compute_shift` (or the
    registration cache). See the module docstring for the resize, rounding, z-buffer and fill rules.
    """
    if features.ndim != 4:
        raise RegistrationError(f"features must be [B, C, h, w], got shape {tuple(features.shape)}.")
    _check_shift(shift, target_depth)
    if shift.shape[0] != features.shape[0]:
        raise RegistrationError(f"{shift.shape[0]} shift matrices for a batch of {features.shape[0]} feature maps.")
    h, w = features.shape[-2:]
    small_shift, small_depth = resize_shift(shift, target_depth, (int(h), int(w)))
    winner, hit = splat_index(small_shift, small_depth, rounding)
    return warp_with_index(features, winner, hit, fill)


def _check_shift(shift: Tensor, target_depth: Tensor) -> None:
    if shift.ndim != 4 or shift.shape[-1] != 2:
        raise RegistrationError(f"shift must be [B, H, W, 2] (du, dv), got shape {tuple(shift.shape)}.")
    if target_depth.shape != shift.shape[:-1]:
        raise RegistrationError(f"target_depth {tuple(target_depth.shape)} does not match shift {tuple(shift.shape)}.")


# ------------------------------------------------------------------------------------- for networks


@dataclass
class ShiftField:
    """One batch of full-resolution Δ, resized and splatted at most once per feature-map size.

    A network computes (or loads) Δ once per frame pair and registers feature maps at several decoder
    levels with it; this keeps the per-size work (resize, z-buffer) from being repeated per map.
    """

    shift: Tensor
    target_depth: Tensor
    rounding: Rounding = "round"
    _index: dict[tuple[int, int], tuple[Tensor, Tensor]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        _check_shift(self.shift, self.target_depth)

    @classmethod
    def from_depth(cls, depth: Tensor, T_cj_ci: Tensor, K: Tensor, rounding: Rounding = "round") -> ShiftField:
        return cls(*compute_shift(depth, T_cj_ci, K), rounding=rounding)

    def index(self, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        key = (int(size[0]), int(size[1]))
        if key not in self._index:
            self._index[key] = splat_index(*resize_shift(self.shift, self.target_depth, key), self.rounding)
        return self._index[key]

    def warp(self, features: Tensor, fill: float = EMPTY_FILL) -> Tensor:
        if features.ndim != 4 or features.shape[0] != self.shift.shape[0]:
            raise RegistrationError(
                f"features {tuple(features.shape)} do not fit a batch of {self.shift.shape[0]} shift matrices."
            )
        h, w = features.shape[-2:]
        return warp_with_index(features, *self.index((int(h), int(w))), fill)


class FeatureWarp(torch.nn.Module):
    """:func:`warp` as a module (no parameters), for use inside a network's ``forward``."""

    def __init__(self, rounding: Rounding = "round", fill: float = EMPTY_FILL):
        super().__init__()
        if rounding not in ("round", "trunc"):
            raise RegistrationError(f"rounding must be 'round' or 'trunc', got {rounding!r}.")
        self.rounding: Rounding = rounding
        self.fill = float(fill)

    def forward(self, features: Tensor, shift: Tensor, target_depth: Tensor) -> Tensor:
        return warp(features, shift, target_depth, rounding=self.rounding, fill=self.fill)

    def extra_repr(self) -> str:
        return f"rounding={self.rounding!r}, fill={self.fill}"
