"""The per-pair estimators, all Open3D (tensor API, CPU): RGB-D odometry and ICP on voxel clouds.

Every estimator takes the source and target :class:`~stages.refine.frames.Frame` and an initial camera
motion ``T_cj_ci`` (paper Eq. 1: maps source-camera points into the target camera) and returns the
estimated ``T_cj_ci``. Failures inside Open3D (e.g. "no inlier") become :class:`EstimationFailed`.

Measured on the simulator (benchmarks/bench_refine.py): the tensor odometry has a basin wide enough for
the wheel's slip errors but a bias of ~0.5-1 mm per pair (more on the glasshouse's occluding leaves),
which a point-to-plane ICP polish (clouds from 4x4 block-averaged depth, normals from grid neighbours)
removes (~0.3-0.6 mm per pair); hence ``polish`` is on by default.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from stages.refine.config import ICP_METHODS, RefineConfig
from stages.refine.frames import Camera, Frame


class EstimationFailed(Exception):
    """Open3D could not produce an estimate for this pair (not a user error: the pair falls back)."""


class Estimator:
    def __init__(self, config: RefineConfig, camera: Camera):
        import open3d as o3d
        import open3d.core as o3c

        self._o3d = o3d
        self._o3c = o3c
        self.config = config
        od = o3d.t.pipelines.odometry
        self._method = {"hybrid": od.Method.Hybrid, "intensity": od.Method.Intensity,
                        "point_to_plane": od.Method.PointToPlane}.get(config.method)
        self._criteria = [od.OdometryConvergenceCriteria(int(n)) for n in config.iterations]
        self._loss = od.OdometryLossParams(config.depth_outlier_trunc, config.depth_huber_delta,
                                           config.intensity_huber_delta)
        self._K = o3c.Tensor(camera.scaled(config.downscale))
        reg = o3d.t.pipelines.registration
        change = config.icp.relative_change
        self._icp_criteria = reg.ICPConvergenceCriteria(change, change, config.icp.iterations)
        self._point_to_plane = reg.TransformationEstimationPointToPlane()
        self._coloured = reg.TransformationEstimationForColoredICP()

    def estimate(self, source: Frame, target: Frame, init: NDArray[np.float64]) -> NDArray[np.float64]:
        """``T_cj_ci`` of the pair, started from ``init``."""
        try:
            if self.config.method in ICP_METHODS:
                T = self._multi_scale_icp(source, target, init)
            else:
                T = self._odometry(source, target, init)
                if self.config.polish:
                    T = self._icp(source, target, T, self._point_to_plane, self.config.icp.max_correspondence)
        except RuntimeError as exc:  # Open3D's LogError: e.g. "Invalid inlier_count value 0"
            raise EstimationFailed(_first_line(exc)) from None
        if not np.isfinite(T).all():
            raise EstimationFailed("the estimate is not finite")
        return T

    def refine(self, source: Frame, target: Frame, init: NDArray[np.float64]) -> NDArray[np.float64]:
        """Only the final ICP stage, from an ``init`` already within ~a millimetre (e.g. a chain of accepted
        consecutive estimates): how the gap edges skip the coarse stages. Odometry-only methods (``polish``
        off) run in full."""
        if self.config.method not in ICP_METHODS and not self.config.polish:
            return self.estimate(source, target, init)
        estimation = self._coloured if self.config.method == "colored_icp" else self._point_to_plane
        try:
            T = self._icp(source, target, init, estimation, self.config.icp.max_correspondence)
        except RuntimeError as exc:
            raise EstimationFailed(_first_line(exc)) from None
        if not np.isfinite(T).all():
            raise EstimationFailed("the estimate is not finite")
        return T

    def geometric(self, source: Frame, target: Frame, init: NDArray[np.float64]) -> NDArray[np.float64]:
        """Coarse-to-fine point-to-plane ICP from ``init``, ignoring colour: the second try of the gate where a
        photometric estimate was rejected (glare, exposure jumps throw the intensity term into a wrong basin)."""
        try:
            T = self._multi_scale_icp(source, target, init, self._point_to_plane)
        except RuntimeError as exc:
            raise EstimationFailed(_first_line(exc)) from None
        if not np.isfinite(T).all():
            raise EstimationFailed("the estimate is not finite")
        return T

    def _odometry(self, source: Frame, target: Frame, init: NDArray[np.float64]) -> NDArray[np.float64]:
        od = self._o3d.t.pipelines.odometry
        result = od.rgbd_odometry_multi_scale(
            source.rgbd, target.rgbd, self._K, self._o3c.Tensor(init), depth_scale=1.0,
            depth_max=self.config.depth_trunc, criteria_list=self._criteria, method=self._method, params=self._loss,
        )
        return result.transformation.numpy().astype(np.float64)

    def _icp(self, source: Frame, target: Frame, init: NDArray[np.float64], estimation,  # noqa: ANN001
             distance: float) -> NDArray[np.float64]:
        reg = self._o3d.t.pipelines.registration
        result = reg.icp(source.source_cloud, target.cloud, distance, self._o3c.Tensor(init), estimation,
                         self._icp_criteria)
        if int(result.fitness * len(source.source_cloud.point.positions)) < 6:
            raise EstimationFailed("ICP found fewer than 6 correspondences")
        return result.transformation.numpy().astype(np.float64)

    def _multi_scale_icp(self, source: Frame, target: Frame, init: NDArray[np.float64],
                         estimation=None) -> NDArray[np.float64]:  # noqa: ANN001
        """Coarse-to-fine ICP (correspondences within 4x, 2x, 1x the distance) so that the wheel's slip errors lie
        inside the basin."""
        reg = self._o3d.t.pipelines.registration
        d = self.config.icp.max_correspondence
        if estimation is None:
            estimation = self._coloured if self.config.method == "colored_icp" else self._point_to_plane
        T = init
        for scale in (4.0, 2.0):
            src = source.source_cloud.voxel_down_sample(d * scale / 2)
            dst = target.cloud.voxel_down_sample(d * scale / 4)
            result = reg.icp(src, dst, d * scale, self._o3c.Tensor(T), estimation, self._icp_criteria)
            if result.fitness > 0:
                T = result.transformation.numpy().astype(np.float64)
        return self._icp(source, target, T, estimation, d)


def _first_line(exc: BaseException) -> str:
    text = str(exc).replace("\x1b[1;31m", "").replace("\x1b[0;m", "").strip()
    return text.splitlines()[0] if text else type(exc).__name__
