"""The per-pair estimators, all Open3D (tensor API, CPU): RGB-D odometry and ICP on voxel clouds.

Every estimator takes the source and target :class:`~stages.refine.frames.Frame` and an initial camera
motion ``T_cj_ci`` (paper Eq. 1: maps source-camera points into the target camera) and returns the
estimated ``T_cj_ci``. Failures inside Open3D (e.g. "no inlier") become :class:`EstimationFailed`.

Estimation runs in two stages (``stages.refine.pairs`` picks the starts and keeps the best candidate by
the gate's image cost): ``coarse`` finds the basin at 1/downscale resolution from one start; ``fine``
continues at full resolution (Open3D's own pyramid ending at full resolution) and with the point-to-plane
ICP polish. On real Kinect frames the coarse levels alone leave several millimetres per pair and fail
outright on wide baselines ("Singular 6x6 linear system"), hence the full-resolution levels.
"""

from __future__ import annotations

from contextlib import suppress
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from data_schema.camera import Camera
from stages.refine.config import ICP_METHODS, RefineConfig
from stages.refine.frames import Frame, as_tensor

if TYPE_CHECKING:
    import open3d as o3d
    import open3d.core as o3c
    from open3d.t.pipelines.odometry import OdometryConvergenceCriteria
    from open3d.t.pipelines.registration import TransformationEstimation


class EstimationFailed(Exception):
    """Open3D could not produce an estimate for this pair (not a user error: the pair falls back)."""


class Estimator:
    def __init__(self, config: RefineConfig, camera: Camera):
        import open3d as o3d

        self._o3d = o3d
        self.config = config
        od = o3d.t.pipelines.odometry
        self._method = {
            "hybrid": od.Method.Hybrid,
            "intensity": od.Method.Intensity,
            "point_to_plane": od.Method.PointToPlane,
        }.get(config.method)
        self._criteria = [od.OdometryConvergenceCriteria(int(n)) for n in config.iterations]
        self._fine_criteria = [od.OdometryConvergenceCriteria(int(n)) for n in config.fine_iterations]
        self._loss = od.OdometryLossParams(
            config.depth_outlier_trunc, config.depth_huber_delta, config.intensity_huber_delta
        )
        self._K = as_tensor(camera.scaled(config.downscale))
        self._K_full = as_tensor(camera.K)
        reg = o3d.t.pipelines.registration
        change = config.icp.relative_change
        self._icp_criteria = reg.ICPConvergenceCriteria(change, change, config.icp.iterations)
        self._point_to_plane = reg.TransformationEstimationPointToPlane()
        self._coloured = reg.TransformationEstimationForColoredICP()

    def coarse(self, source: Frame, target: Frame, init: NDArray[np.float64]) -> NDArray[np.float64]:
        """The basin-finding stage from one start: RGB-D odometry at 1/downscale (ICP methods: coarse-to-fine ICP)."""
        try:
            if self.config.method in ICP_METHODS:
                T = self._multi_scale_icp(source, target, init)
            else:
                assert source.rgbd is not None and target.rgbd is not None, "a usable frame has its RGB-D image"
                T = self._odometry(source.rgbd, target.rgbd, self._K, init, self._criteria)
        except RuntimeError as exc:  # Open3D's LogError: e.g. "Singular 6x6 linear system detected"
            raise EstimationFailed(_first_line(exc)) from None
        return _finite(T)

    def fine(
        self, source: Frame, target: Frame, init: NDArray[np.float64], full_resolution: bool = True
    ) -> list[NDArray[np.float64]]:
        """The precision stages from the coarse result: full-resolution odometry, then the ICP polish. Returns
        every candidate that came out (the caller keeps the one that explains the images best), so that a
        stage that fails or wanders off never costs the result of the one before."""
        out: list[NDArray[np.float64]] = []
        T = init
        if (
            full_resolution
            and self.config.method not in ICP_METHODS
            and source.rgbd_full is not None
            and target.rgbd_full is not None
        ):
            try:
                T = _finite(self._odometry(source.rgbd_full, target.rgbd_full, self._K_full, init, self._fine_criteria))
                out.append(T)
            except (RuntimeError, EstimationFailed):
                T = init
        if self.config.method not in ICP_METHODS and self.config.polish and source.source_cloud is not None:
            with suppress(RuntimeError, EstimationFailed):
                out.append(
                    _finite(self._icp(source, target, T, self._point_to_plane, self.config.icp.max_correspondence))
                )
        return out

    def geometric(self, source: Frame, target: Frame, init: NDArray[np.float64]) -> NDArray[np.float64]:
        """Coarse-to-fine point-to-plane ICP from ``init``, ignoring colour: the second try of the gate where a
        photometric estimate was rejected (glare, exposure jumps throw the intensity term into a wrong basin)."""
        if source.source_cloud is None or target.cloud is None:
            raise EstimationFailed("no point clouds for the geometric try")
        try:
            T = self._multi_scale_icp(source, target, init, self._point_to_plane)
        except RuntimeError as exc:
            raise EstimationFailed(_first_line(exc)) from None
        return _finite(T)

    def information(self, source: Frame, target: Frame, T: NDArray[np.float64]) -> NDArray[np.float64]:
        """Open3D's information matrix of the depth term (``sum J^T J`` of the point-to-point residuals of every
        correspondence within the inlier distance), 6x6, ``[rotation, translation]``, for a left perturbation of
        ``T_cj_ci`` in camera j. Zero when Open3D finds no correspondence. Computed on the coarse stage's
        block-averaged depth: it is normalised per correspondence later, so the resolution changes its shape
        little and its cost 16-fold (~2 ms instead of ~26 ms at 640x480)."""
        od = self._o3d.t.pipelines.odometry
        src: o3d.t.geometry.Image | None
        dst: o3d.t.geometry.Image | None
        if source.rgbd is not None and target.rgbd is not None:
            src, dst, K = source.rgbd.depth, target.rgbd.depth, self._K
        else:
            src, dst, K = source.depth_image, target.depth_image, self._K_full
        assert src is not None and dst is not None, "a usable frame has its depth image"
        try:
            info: NDArray[np.float64] = (
                od.compute_odometry_information_matrix(
                    src,
                    dst,
                    K,
                    as_tensor(T),
                    self.config.gate.inlier_depth,
                    1.0,
                    self.config.depth_trunc,
                )
                .numpy()
                .astype(np.float64)
            )
        except RuntimeError:
            return np.zeros((6, 6))
        return info if np.isfinite(info).all() else np.zeros((6, 6))

    def _odometry(
        self,
        source: o3d.t.geometry.RGBDImage,
        target: o3d.t.geometry.RGBDImage,
        K: o3c.Tensor,
        init: NDArray[np.float64],
        criteria: list[OdometryConvergenceCriteria],
    ) -> NDArray[np.float64]:
        od = self._o3d.t.pipelines.odometry
        result = od.rgbd_odometry_multi_scale(
            source,
            target,
            K,
            as_tensor(init),
            depth_scale=1.0,
            depth_max=self.config.depth_trunc,
            criteria_list=criteria,
            method=self._method,
            params=self._loss,
        )
        return _matrix(result.transformation)

    def _icp(
        self,
        source: Frame,
        target: Frame,
        init: NDArray[np.float64],
        estimation: TransformationEstimation,
        distance: float,
    ) -> NDArray[np.float64]:
        reg = self._o3d.t.pipelines.registration
        source_cloud, target_cloud = source.source_cloud, target.cloud
        assert source_cloud is not None and target_cloud is not None, "ICP runs only on frames with point clouds"
        result = reg.icp(source_cloud, target_cloud, distance, as_tensor(init), estimation, self._icp_criteria)
        if int(result.fitness * len(source_cloud.point.positions)) < 6:
            raise EstimationFailed("ICP found fewer than 6 correspondences")
        return _matrix(result.transformation)

    def _multi_scale_icp(
        self,
        source: Frame,
        target: Frame,
        init: NDArray[np.float64],
        estimation: TransformationEstimation | None = None,
    ) -> NDArray[np.float64]:
        """Coarse-to-fine ICP (correspondences within 4x, 2x, 1x the distance) so that the wheel's slip errors lie
        inside the basin."""
        if source.source_cloud is None or target.cloud is None:
            raise EstimationFailed("no point clouds for ICP")
        reg = self._o3d.t.pipelines.registration
        d = self.config.icp.max_correspondence
        if estimation is None:
            estimation = self._coloured if self.config.method == "colored_icp" else self._point_to_plane
        T = init
        for scale in (4.0, 2.0):
            src = source.source_cloud.voxel_down_sample(d * scale / 2)
            dst = target.cloud.voxel_down_sample(d * scale / 4)
            result = reg.icp(src, dst, d * scale, as_tensor(T), estimation, self._icp_criteria)
            if result.fitness > 0:
                T = _matrix(result.transformation)
        return self._icp(source, target, T, estimation, d)


def _matrix(transformation: o3c.Tensor) -> NDArray[np.float64]:
    """An Open3D result's transformation as a float64 numpy matrix."""
    T: NDArray[np.float64] = transformation.numpy().astype(np.float64)
    return T


def _finite(T: NDArray[np.float64]) -> NDArray[np.float64]:
    if not np.isfinite(T).all():
        raise EstimationFailed("the estimate is not finite")
    return T


def _first_line(exc: BaseException) -> str:
    text = str(exc).replace("\x1b[1;31m", "").replace("\x1b[0;m", "").strip()
    return text.splitlines()[0] if text else type(exc).__name__
