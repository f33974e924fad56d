"""RGB-D frames as the estimators and the gate need them, and the checks that decide whether a frame is usable.

A :class:`Frame` holds, for one raw frame: the Open3D tensor RGB-D image at the odometry's working
resolution, a voxel cloud with normals (ICP), the full-resolution grey and depth images the gate
samples the target at, the gate's source samples (camera points and grey values at a pixel stride), and
a sparse probe of camera points for the report's reprojection error.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from data_schema.camera import Camera
from stages.refine.config import ICP_METHODS, PHOTOMETRIC_METHODS, RefineConfig

if TYPE_CHECKING:
    import open3d as o3d
    import open3d.core as o3c

#: Pixel stride of the probe points used for the report's reprojection error.
PROBE_STRIDE = 16


@dataclass
class Frame:
    index: int
    grey: NDArray[np.float32]  # full resolution, 0..1
    depth: NDArray[np.float32]  # full resolution, metres, 0 = invalid or out of range
    gate_points: NDArray[np.float64]  # [n, 3] camera points at the gate stride
    gate_grey: NDArray[np.float32]  # [n]
    probe_points: NDArray[np.float32]  # [m, 3] camera points at PROBE_STRIDE
    valid_depth: float  # fraction of pixels with depth in range
    texture: float  # mean |grey gradient| per pixel
    problem: str | None = None  # why the frame cannot be registered, if it cannot
    rgbd: o3d.t.geometry.RGBDImage | None = None  # at the coarse working resolution (1/downscale)
    rgbd_full: o3d.t.geometry.RGBDImage | None = None  # the same at full resolution (fine stage); None at downscale 1
    depth_image: o3d.t.geometry.Image | None = None  # the full-resolution depth (information matrix)
    cloud: o3d.t.geometry.PointCloud | None = None  # with normals and colours (as ICP target)
    source_cloud: o3d.t.geometry.PointCloud | None = None  # the same, voxel-downsampled (as ICP source)


def depth_metres(depth_mm: NDArray[np.uint16], config: RefineConfig) -> NDArray[np.float32]:
    d = depth_mm.astype(np.float32) * np.float32(1e-3)
    d[(d < config.depth_min) | (d > config.depth_trunc)] = 0.0
    return remove_flying_pixels(d, config.flying_pixel_jump)


def remove_flying_pixels(depth: NDArray[np.float32], relative_jump: float) -> NDArray[np.float32]:
    """Readings next to a depth discontinuity set to 0 (no reading).

    Stereo and structured-light sensors return *mixed* ("flying") pixels on object borders, depths between
    the foreground and the background that lie on neither surface; registered by a correct motion they
    still miss the target and bias the odometry towards the edge. A pixel whose 3x3 neighbourhood spans
    more than ``relative_jump`` of its own range is on such a border (a slanted surface at 1 px spacing
    spans far less). ``relative_jump <= 0`` keeps every reading.
    """
    if relative_jump <= 0:
        return depth
    import cv2

    kernel = np.ones((3, 3), np.uint8)
    valid = depth > 0
    high = cv2.dilate(depth, kernel, borderType=cv2.BORDER_REPLICATE)
    low = cv2.erode(np.where(valid, depth, np.float32(1e9)).astype(np.float32), kernel, borderType=cv2.BORDER_REPLICATE)
    edge = valid & ((high - low) > relative_jump * depth)
    out = depth.copy()
    out[edge] = 0.0
    return out


def to_grey(rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
    """ITU-R 601 luma in 0..1 (the weights Open3D's RGBToGray uses)."""
    c = rgb.astype(np.float32) * np.float32(1 / 255)
    grey: NDArray[np.float32] = (0.299 * c[..., 0] + 0.587 * c[..., 1] + 0.114 * c[..., 2]).astype(np.float32)
    return grey


def texture_of(grey: NDArray[np.float32]) -> float:
    """Mean absolute forward difference: ~0 for a blank or saturated frame, ~0.02-0.05 for crops and soil."""
    if grey.shape[0] < 2 or grey.shape[1] < 2:
        return 0.0
    return float(0.5 * (np.abs(np.diff(grey, axis=0)).mean() + np.abs(np.diff(grey, axis=1)).mean()))


def block_reduce(
    rgb: NDArray[np.float32], depth: NDArray[np.float32], factor: int, max_spread: float, noise_at_1m: float = 0.0
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Downscale by an integer factor: colour by block mean; depth by the mean of a block's valid readings
    where those span less than ``max(max_spread, 3 noise_at_1m z^2)`` (else 0), so that no depth is invented
    across an edge while isolated holes (active-stereo dropouts) do not empty the image."""
    if factor == 1:
        return rgb, depth
    import cv2

    h, w = (depth.shape[0] // factor) * factor, (depth.shape[1] // factor) * factor
    size = (w // factor, h // factor)
    c = cv2.resize(np.ascontiguousarray(rgb[:h, :w]), size, interpolation=cv2.INTER_AREA)
    d = np.ascontiguousarray(depth[:h, :w])
    valid = (d > 0).astype(np.float32)
    mean_all = cv2.resize(d, size, interpolation=cv2.INTER_AREA)
    fraction = cv2.resize(valid, size, interpolation=cv2.INTER_AREA)
    kernel = np.ones((factor, factor), np.uint8)  # block max/min: dilate/erode anchored at the block's corner
    high = cv2.dilate(d, kernel, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)[::factor, ::factor]
    low = cv2.erode(np.where(d > 0, d, np.float32(1e9)), kernel, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)[
        ::factor, ::factor
    ]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = mean_all / fraction
        # where the sensor's noise (growing with z^2 for active stereo and structured light) exceeds the edge
        # threshold, a block may span 3 sigma of noise before it counts as an edge
        out = np.where((fraction > 0) & (high - low < np.maximum(max_spread, 3 * noise_at_1m * mean * mean)), mean, 0.0)
    return np.ascontiguousarray(c, dtype=np.float32), np.ascontiguousarray(out, dtype=np.float32)


def build_frame(
    index: int, rgb: NDArray[np.uint8], depth_mm: NDArray[np.uint16], camera: Camera, config: RefineConfig
) -> Frame:
    """Everything the estimators and the gate need of one frame; Open3D objects only when the frame is usable."""
    depth = depth_metres(depth_mm, config)
    grey = to_grey(rgb)
    valid = float((depth > 0).mean())
    texture = texture_of(grey)
    s = config.gate.stride
    v, u = np.mgrid[0 : depth.shape[0] : s, 0 : depth.shape[1] : s]
    keep = depth[v, u] > 0
    gate_points = _points(depth, camera.K, u[keep], v[keep])
    gate_grey = grey[v[keep], u[keep]]
    pv, pu = np.mgrid[0 : depth.shape[0] : PROBE_STRIDE, 0 : depth.shape[1] : PROBE_STRIDE]
    pkeep = depth[pv, pu] > 0
    probe = _points(depth, camera.K, pu[pkeep], pv[pkeep]).astype(np.float32)
    frame = Frame(index, grey, depth, gate_points, gate_grey, probe, valid, texture)
    if valid < config.checks.min_valid_depth:
        frame.problem = (
            f"frame {index} has valid depth on only {100 * valid:.1f} % of its pixels (in "
            f"[{config.depth_min}, {config.depth_trunc}] m; need {100 * config.checks.min_valid_depth:.0f} %)"
        )
    elif config.method in PHOTOMETRIC_METHODS and texture < config.checks.min_texture:
        frame.problem = (
            f"frame {index} is blank or textureless (mean grey gradient {texture:.4f} < "
            f"{config.checks.min_texture}); the {config.method} method cannot register it"
        )
    if frame.problem is None:
        _attach_open3d(frame, rgb, camera, config)
    return frame


def _points(
    depth: NDArray[np.float32], K: NDArray[np.float64], u: NDArray[np.intp], v: NDArray[np.intp]
) -> NDArray[np.float64]:
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def as_tensor(array: NDArray[Any]) -> o3c.Tensor:
    """``open3d.core.Tensor(array)``: a copy of ``array``, same dtype, on the CPU."""
    import open3d.core as o3c

    return o3c.Tensor(array)  # type: ignore[call-overload]  # open3d's stub drops the defaults dtype=None, device=None


def _attach_open3d(frame: Frame, rgb: NDArray[np.uint8], camera: Camera, config: RefineConfig) -> None:
    import open3d as o3d

    colour = rgb.astype(np.float32) * np.float32(1 / 255)
    frame.depth_image = o3d.t.geometry.Image(as_tensor(np.ascontiguousarray(frame.depth[..., None])))
    if config.method not in ICP_METHODS:
        c, d = block_reduce(colour, frame.depth, config.downscale, config.depth_edge, config.depth_noise)
        image, depth_image = o3d.t.geometry.Image(as_tensor(c)), o3d.t.geometry.Image(as_tensor(d[..., None]))
        frame.rgbd = o3d.t.geometry.RGBDImage(image, depth_image)
        if config.downscale > 1 and config.fine_iterations:
            frame.rgbd_full = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(as_tensor(colour)), frame.depth_image)
    if needs_clouds(config):
        points, normals, colours = grid_cloud(
            colour, frame.depth, camera, config.icp.block, config.depth_edge, config.depth_noise
        )
        ok = np.isfinite(normals).all(axis=-1) & (points[..., 2] > 0)
        if ok.sum() < 30:
            frame.problem = f"frame {frame.index} has too few depth points with normals for ICP ({int(ok.sum())})"
            return
        frame.cloud = _cloud(points[ok], normals[ok], colours[ok])
        if config.icp.source_voxel > 0:  # metric thinning: as dense at 2.5 m as at 0.5 m
            frame.source_cloud = frame.cloud.voxel_down_sample(config.icp.source_voxel)
        else:
            step = config.icp.source_step
            sub = ok[::step, ::step]
            frame.source_cloud = _cloud(
                points[::step, ::step][sub], normals[::step, ::step][sub], colours[::step, ::step][sub]
            )


def needs_clouds(config: RefineConfig) -> bool:
    """Point clouds serve the ICP methods, the ICP polish and the geometric second try of the gate."""
    return config.method in ICP_METHODS or config.polish or config.gate.geometric_retry


def grid_cloud(
    colour: NDArray[np.float32],
    depth: NDArray[np.float32],
    camera: Camera,
    block: int,
    max_spread: float,
    noise_at_1m: float = 0.0,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Camera points, unit normals (NaN where undefined) and colours on the block-averaged depth grid.

    Averaging ``block x block`` readings cuts the depth noise by ~``block``; normals come from the
    central differences of grid neighbours (valid only where all four exist within ``max_spread``).
    """
    c, d = block_reduce(colour, depth, block, max_spread, noise_at_1m)
    K = camera.scaled(block)
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]]
    P = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], axis=-1).astype(np.float32)
    N = np.full_like(P, np.nan)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    n = np.cross(dx, dy)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    valid = (d[1:-1, 2:] > 0) & (d[1:-1, :-2] > 0) & (d[2:, 1:-1] > 0) & (d[:-2, 1:-1] > 0) & (d[1:-1, 1:-1] > 0)
    valid &= (np.abs(dx[..., 2]) < 2 * max_spread) & (np.abs(dy[..., 2]) < 2 * max_spread) & (length[..., 0] > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        N[1:-1, 1:-1] = np.where(valid[..., None], n / length, np.nan)
    return P, N, c


def _cloud(
    points: NDArray[np.float32], normals: NDArray[np.float32], colours: NDArray[np.float32]
) -> o3d.t.geometry.PointCloud:
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud(as_tensor(np.ascontiguousarray(points, dtype=np.float32)))
    cloud.point.normals = as_tensor(np.ascontiguousarray(normals, dtype=np.float32))
    cloud.point.colors = as_tensor(np.ascontiguousarray(colours, dtype=np.float32))
    return cloud
