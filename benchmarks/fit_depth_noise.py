"""Fit the simulator's depth-noise figures to real RGB-D frames and print real and simulated side by side.

Same estimator for both: the depth image is cut into 15x15 px patches; a plane
z = a + b u + c v is fitted to each patch whose pixels are all valid; patches that are not flat
(residual std above 2 % of the range, or a depth spread above 10 %) are dropped. From the residuals:

- residual std against range (median per 0.25 m bin) and the power law sigma = a z^p fitted to it,
  i.e. the sigma at 1 m and the growth exponent (active stereo and structured light: p = 2);
- the residual's spatial autocorrelation within a patch (lags 0..7 px, rows and columns), its lag-1
  value and its 1/e length in pixels (the plane fit removes the patch mean and slope, which pulls
  the curve down at large lags: same for real and simulated, so compare them with each other);
- the depth quantisation: the gaps between distinct depth values at 0.8-1.5 m, as a depth step at 1 m
  (a disparity step gives gaps growing as z^2).

Real: shared/data/real (Kinect v1: tum_fr1_rpy, tum_single_frame at 5000/m; 7scenes_redkitchen,
rtabmap_rgbd in mm). Simulated: field and glasshouse frames rendered at 640x480 through the
simulator's depth model (``DepthNoise()`` defaults), plus a tilted plane swept over 0.5-3 m, which has
no geometry of its own to confuse the fit. Kinect v1 and D435i are different sensors: the correlation
length in pixels and the growth with range transfer, the amplitude and the step do not (see the
``DepthNoise`` docstring).

    .venv/bin/python benchmarks/fit_depth_noise.py [--real ../shared/data/real] [--out reports/sim_vs_real_depth.png]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

PATCH = 15
LAGS = 8
BINS = np.arange(0.5, 4.01, 0.25)
DEFAULT_REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"

#: dataset -> (glob under the real folder, metres per unit)
REAL_SETS = {
    "tum_fr1_rpy": ("tum_fr1_rpy/depth/*.png", 1 / 5000),
    "tum_single_frame": ("tum_single_frame/TUM_depth.png", 1 / 5000),
    "7scenes_redkitchen": ("7scenes_redkitchen/data/*.depth.png", 1 / 1000),
    "rtabmap_rgbd": ("rtabmap_rgbd/depth/*.png", 1 / 1000),
}


@dataclass
class Fit:
    """What the estimator gets out of a set of depth frames (metres, 0 = no reading)."""

    name: str
    z: list[np.ndarray] = field(default_factory=list)  # patch mean range, per frame
    std: list[np.ndarray] = field(default_factory=list)  # patch residual std
    acf_sum: np.ndarray = field(default_factory=lambda: np.zeros((2, LAGS)))
    acf_n: int = 0
    gaps: list[np.ndarray] = field(default_factory=list)  # (z, gap) pairs of distinct depth levels
    example: np.ndarray | None = None  # residual map of the first frame, metres (NaN off the patches)
    example_sigma: float = float("nan")  # its median patch std

    def add(self, depth_m: np.ndarray, example: bool = False) -> None:
        """Fit one frame; ``example``: show this frame's residual map (default: the first frame's)."""
        res, zc, keep, grid = _patch_residuals(depth_m)
        self.z.append(zc[keep])
        self.std.append(res[keep].std(axis=(1, 2)))
        r = res[keep]
        r = r / np.maximum(r.std(axis=(1, 2), keepdims=True), 1e-9)
        for axis in (0, 1):  # 0: along rows (u), 1: along columns (v)
            for lag in range(LAGS):
                a = r[:, :, : PATCH - lag] if axis == 0 else r[:, : PATCH - lag, :]
                b = r[:, :, lag:] if axis == 0 else r[:, lag:, :]
                self.acf_sum[axis, lag] += float((a * b).mean(axis=(1, 2)).sum())
        self.acf_n += int(keep.sum())
        self.gaps.append(_level_gaps(depth_m))
        if self.example is None or example:
            self.example = _residual_map(depth_m.shape, res, keep, grid)
            self.example_sigma = float(np.median(self.std[-1])) if len(self.std[-1]) else float("nan")

    @property
    def all_z(self) -> np.ndarray:
        return np.concatenate(self.z) if self.z else np.zeros(0)

    @property
    def all_std(self) -> np.ndarray:
        return np.concatenate(self.std) if self.std else np.zeros(0)

    def curve(self, min_count: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(bin centre, median std, count) of the range bins with enough patches."""
        z, s = self.all_z, self.all_std
        idx = np.digitize(z, BINS) - 1
        centres, medians, counts = [], [], []
        for b in range(len(BINS) - 1):
            sel = idx == b
            if sel.sum() >= min_count:
                centres.append(0.5 * (BINS[b] + BINS[b + 1]))
                medians.append(float(np.median(s[sel])))
                counts.append(int(sel.sum()))
        return np.array(centres), np.array(medians), np.array(counts)

    def power_law(self) -> tuple[float, float]:
        """(sigma at 1 m in metres, exponent p) of sigma = a z^p, least squares in log-log over the bins."""
        c, m, n = self.curve()
        if len(c) < 2:
            c, m = self.all_z, self.all_std
            if len(c) == 0:
                return float("nan"), float("nan")
            return float(np.median(m / c**2)), float("nan")  # one range only: assume z^2
        p, log_a = np.polyfit(np.log(c), np.log(m), 1, w=np.sqrt(n))
        return float(np.exp(log_a)), float(p)

    def acf(self) -> np.ndarray:
        return self.acf_sum / max(self.acf_n, 1)

    def correlation(self) -> tuple[float, float]:
        """(lag-1 autocorrelation, 1/e length in px), averaged over rows and columns."""
        curve = self.acf().mean(axis=0)
        below = np.flatnonzero(curve < np.exp(-1))
        if below.size == 0:
            return float(curve[1]), float("inf")
        k = int(below[0])
        length = k - 1 + (curve[k - 1] - np.exp(-1)) / (curve[k - 1] - curve[k])
        return float(curve[1]), float(length)

    def step_at_1m_mm(self) -> float:
        """Median gap between neighbouring distinct depth levels at 0.8-1.5 m, scaled to 1 m as z^2."""
        pairs = np.concatenate(self.gaps) if self.gaps else np.zeros((0, 2))
        if len(pairs) == 0:
            return float("nan")
        return float(np.median(pairs[:, 1] / pairs[:, 0] ** 2) * 1000)


def _design() -> np.ndarray:
    v, u = np.mgrid[0:PATCH, 0:PATCH].astype(np.float64)
    A = np.column_stack([np.ones(PATCH * PATCH), u.ravel() - PATCH // 2, v.ravel() - PATCH // 2])
    return np.eye(PATCH * PATCH) - A @ np.linalg.pinv(A)  # residual maker


_RESIDUAL = _design()


def _patch_residuals(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    h, w = depth.shape
    gh, gw = h // PATCH, w // PATCH
    tiles = (
        depth[: gh * PATCH, : gw * PATCH].reshape(gh, PATCH, gw, PATCH).transpose(0, 2, 1, 3).reshape(-1, PATCH * PATCH)
    )
    tiles = tiles.astype(np.float64)
    valid = (tiles > 0).all(axis=1)
    res = tiles @ _RESIDUAL.T
    zc = tiles.mean(axis=1)
    spread = tiles.max(axis=1) - tiles.min(axis=1)
    flat = valid & (res.std(axis=1) < 0.02 * np.maximum(zc, 1e-6)) & (spread < 0.1 * np.maximum(zc, 1e-6))
    flat &= (zc >= BINS[0]) & (zc <= BINS[-1])
    return res.reshape(-1, PATCH, PATCH), zc, flat, (gh, gw)


def _residual_map(shape: tuple[int, int], res: np.ndarray, keep: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    gh, gw = grid
    out = np.where(keep[:, None, None], res, np.nan).reshape(gh, gw, PATCH, PATCH).transpose(0, 2, 1, 3)
    full = np.full(shape, np.nan)
    full[: gh * PATCH, : gw * PATCH] = out.reshape(gh * PATCH, gw * PATCH)
    return full


def _level_gaps(depth: np.ndarray) -> np.ndarray:
    levels = np.unique(depth[(depth >= 0.8) & (depth <= 1.5)])
    if len(levels) < 3:
        return np.zeros((0, 2))
    gaps = np.diff(levels)
    return np.column_stack([levels[1:], gaps])


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------


def load_real(root: Path, frames: int) -> list[Fit]:
    fits = []
    for name, (pattern, scale) in REAL_SETS.items():
        files = sorted(root.glob(pattern))
        if not files:
            continue
        fit = Fit(name)
        for f in files[:: max(len(files) // frames, 1)][:frames]:
            d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if d is None or d.ndim != 2:
                continue
            d = d.astype(np.float64) * scale
            d[d >= 65.0] = 0.0  # 65535 = no reading in some exports
            fit.add(d)
        fits.append(fit)
    return fits


def _plane_sweep(cfg: object, name: str, ranges: np.ndarray, seed: int = 0, example_at: float = 1.5) -> Fit:
    """A plane tilted 30 deg about the image x axis at each range, through the depth model: z varies
    smoothly and there are no edges, so the estimator sees nothing but the sensor."""
    from stages.simulate.motion import intrinsics
    from stages.simulate.sensors import depth_sensor

    K = intrinsics(640, 480, 69.0)
    rng = np.random.default_rng(seed)
    v = np.mgrid[0:480, 0:640][0].astype(np.float64)
    tilt = np.tan(np.radians(30)) * (v - K[1, 2]) / K[1, 1]
    fit = Fit(name)
    shown = ranges[np.argmin(np.abs(ranges - example_at))]
    for z0 in ranges:
        z = (z0 / (1 + tilt * 0.5)).astype(np.float32)
        fit.add(
            depth_sensor(z, np.full((480, 640, 3), 0.5, np.float32), cfg, rng).astype(np.float64) / 1000,
            example=bool(z0 == shown),
        )
    return fit


def fit_correlation(real: list[Fit]) -> tuple[float, float, np.ndarray]:
    """(correlated_share, correlation_px) whose plane-sweep autocorrelation (lags 1-5) is nearest the
    real data sets' mean, by grid search; and the real mean curve."""
    from stages.simulate.config import DepthNoise

    target = np.mean([f.acf().mean(axis=0) for f in real if f.acf_n > 0], axis=0)
    best = (np.inf, 0.0, 0.0)
    for share in (0.7, 0.8, 0.85, 0.9):
        for length in (3.0, 4.0, 5.0, 6.0, 8.0):
            sweep = _plane_sweep(
                DepthNoise(correlated_share=share, correlation_px=length), "grid", np.arange(0.5, 3.01, 0.5)
            )
            err = float(((sweep.acf().mean(axis=0) - target)[1:6] ** 2).sum())
            best = min(best, (err, share, length))
    return best[1], best[2], target


def simulated(frames: int) -> tuple[list[Fit], Fit]:
    """Field and glasshouse frames through the simulator's depth model, their noise-free renders (the
    geometry floor of the estimator), and a tilted-plane range sweep through the same model."""
    from stages.simulate.config import DepthNoise, SimulateConfig
    from stages.simulate.motion import camera_extrinsics, intrinsics
    from stages.simulate.recording import recording_ground_truth, recording_scene
    from stages.simulate.render import render
    from stages.simulate.sensors import depth_sensor

    cfg = DepthNoise()
    rng = np.random.default_rng(0)
    K = intrinsics(640, 480, 69.0)
    fits = []
    for preset in ("field", "glasshouse"):
        config = SimulateConfig(preset=preset, duration=4.0)
        scene, gt = recording_scene(config, 0), recording_ground_truth(config, 0)
        tf = camera_extrinsics(preset, config.preset_value("camera_height"))
        noisy, exact = Fit(f"sim {preset}"), Fit(f"sim {preset} noise-free")
        for t in np.linspace(0.3, 3.5, frames):
            frame = render(scene, gt.pose(np.array([t]))[0] @ tf["T_base_camera"], K, 640, 480)
            noisy.add(depth_sensor(frame.depth, frame.albedo, cfg, rng).astype(np.float64) / 1000)
            exact.add(frame.depth.astype(np.float64))
        fits += [noisy, exact]
    return fits, _plane_sweep(cfg, "sim plane sweep", np.arange(0.5, 3.01, 0.25))


def colour_depth_offsets_ms(root: Path) -> np.ndarray:
    """Stamp differences depth - colour of the TUM association file (Kinect v1 has no sync)."""
    path = root / "tum_fr1_rpy" / "associations.txt"
    if not path.exists():
        return np.zeros(0)
    a = np.loadtxt(path, usecols=(0, 2))
    return (a[:, 1] - a[:, 0]) * 1000


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------


def table(fits: list[Fit]) -> str:
    head = f"{'data':28s} {'patches':>7s} {'range m':>9s} {'sigma@1m mm':>11s} {'exp p':>6s} {'acf(1)':>6s} "
    f"{'1/e px':>6s} {'step@1m mm':>10s}"
    rows = [head, "-" * len(head)]
    for f in fits:
        a, p = f.power_law()
        rho1, length = f.correlation()
        z = f.all_z
        span = f"{np.percentile(z, 5):.1f}-{np.percentile(z, 95):.1f}" if len(z) else "-"
        rows.append(
            f"{f.name:28s} {len(z):7d} {span:>9s} {a * 1000:11.2f} {p:6.2f} {rho1:6.2f} {length:6.1f} "
            f"{f.step_at_1m_mm():10.2f}"
        )
    return "\n".join(rows)


def _crop(residual: np.ndarray, size: tuple[int, int] = (150, 210)) -> np.ndarray:
    """The window of ``size`` (patch-aligned) with the most flat-patch pixels: where there is most to see."""
    h, w = residual.shape
    ok = np.isfinite(residual).astype(np.float64)
    best, at = -1.0, (0, 0)
    for y in range(0, h - size[0] + 1, PATCH):
        for x in range(0, w - size[1] + 1, PATCH):
            n = ok[y : y + size[0], x : x + size[1]].sum()
            if n > best:
                best, at = n, (y, x)
    return residual[at[0] : at[0] + size[0], at[1] : at[1] + size[1]]


def plot(real: list[Fit], sim: list[Fit], sweep: Fit, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, NullFormatter, ScalarFormatter

    noisy = [f for f in sim if "noise-free" not in f.name]
    fig, axes = plt.subplots(2, 3, figsize=(15, 9), layout="constrained")

    def style(f: Fit) -> dict:
        if f is sweep:
            return {"color": "k", "marker": "^", "ls": "-", "lw": 2}
        return {"marker": "o", "ls": "-"} if f in real else {"marker": "s", "ls": "--"}

    # top row: residual maps, each in units of its own median patch std, so the texture compares
    for ax, f in zip(axes[0], [real[0], sweep, noisy[0]], strict=True):
        crop = _crop(f.example)
        sigma = f.example_sigma if np.isfinite(f.example_sigma) else 1.0
        im = ax.imshow(crop / sigma, cmap="RdBu_r", vmin=-3, vmax=3, interpolation="nearest")
        ax.set_facecolor("0.8")
        ax.set_title(f"{f.name}: residual / sigma (sigma = {sigma * 1000:.1f} mm)", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel(f"{crop.shape[1]}x{crop.shape[0]} px crop; 15x15 flat patches, grey = dropped", fontsize=8)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85, label="plane-fit residual / median patch std")

    ax = axes[1, 0]
    for f in real + noisy + [sweep]:
        c, m, _ = f.curve()
        if len(c):
            ax.plot(c, m * 1000, ms=4, label=f.name, **style(f))
    zz = np.linspace(0.45, 4.0, 50)
    a_sim, _ = sweep.power_law()
    ax.plot(zz, a_sim * 1000 * zz**2, ":", color="k", lw=1, label=f"z^2 ({a_sim * 1000:.1f} mm at 1 m)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ticks = [0.5, 0.7, 1, 1.5, 2, 3, 4]
    ax.xaxis.set_major_locator(FixedLocator(ticks))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.set_xlabel("range z, m")
    ax.set_ylabel("median residual std of the patches, mm")
    ax.set_title("residual std vs range (log-log; slope 2 = sigma ~ z^2)", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(True, which="both", alpha=0.3)

    ax = axes[1, 1]
    lags = np.arange(LAGS)
    for f in real + noisy + [sweep]:
        if f.acf_n:
            ax.plot(lags, f.acf().mean(axis=0), ms=4, label=f.name, **style(f))
    ax.axhline(np.exp(-1), color="0.5", lw=0.8, ls=":")
    ax.text(LAGS - 1, np.exp(-1) + 0.02, "1/e", ha="right", fontsize=8, color="0.4")
    ax.axhline(0, color="0.5", lw=0.8)
    ax.set_xlabel("lag, px (mean of rows and columns)")
    ax.set_ylabel("autocorrelation of the residual")
    ax.set_title(
        "spatial autocorrelation within 15x15 patches\n(the plane fit pulls every curve down at large lags)",
        fontsize=10,
    )
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)

    ax = axes[1, 2]
    from stages.simulate.config import DepthNoise

    d = DepthNoise()
    zq = np.linspace(0.8, 1.5, 50)
    ax.plot(
        zq,
        zq**2 * 1000 / (8 * 580 * 0.075),
        color="tab:blue",
        lw=4,
        alpha=0.3,
        label="Kinect v1: 1/8 px, f b = 43.5 px m",
    )
    ax.plot(
        zq,
        zq**2 * 1000 * d.disparity_step_px / d.focal_baseline,
        "k:",
        lw=1.5,
        label=f"simulator: {d.disparity_step_px:.4f} px, f b = {d.focal_baseline:.1f} px m",
    )
    for f in real + noisy[:1] + [sweep]:
        pairs = np.concatenate(f.gaps) if f.gaps else np.zeros((0, 2))
        if len(pairs) == 0:
            continue
        bins = np.arange(0.8, 1.51, 0.05)
        idx = np.digitize(pairs[:, 0], bins) - 1
        used = [b for b in range(len(bins) - 1) if (idx == b).sum() > 3]
        ax.plot(
            [0.5 * (bins[b] + bins[b + 1]) for b in used],
            [np.median(pairs[idx == b, 1]) * 1000 for b in used],
            ms=4,
            label=f"{f.name} ({f.step_at_1m_mm():.2f} mm at 1 m)",
            **style(f),
        )
    ax.set_xlabel("range z, m")
    ax.set_ylabel("gap between neighbouring depth values, mm")
    ax.set_title("depth quantisation: disparity steps, z^2\n(data published in whole mm show 1 mm stairs)", fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)
    fig.suptitle(
        "Depth noise: real Kinect v1 frames (shared/data/real) vs the simulator's D435i model, "
        "one estimator (benchmarks/fit_depth_noise.py)",
        fontsize=12,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    import io

    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=72, format="png")
    plt.close(fig)
    buffer.seek(0)  # a 256-colour palette: the noisy maps make a full-colour PNG several times larger
    Image.open(buffer).convert("RGB").quantize(256).save(out, optimize=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--real", type=Path, default=DEFAULT_REAL, help="folder with the real data sets")
    parser.add_argument("--out", type=Path, default=Path("reports/sim_vs_real_depth.png"), help="PNG to write")
    parser.add_argument("--frames", type=int, default=8, help="frames per data set (real and simulated)")
    parser.add_argument("--no-grid", action="store_true", help="skip the grid search for the correlation defaults")
    args = parser.parse_args()
    if not args.real.is_dir():
        print(
            f"fit_depth_noise: no real data at {args.real}: it holds the real RGB-D frames (shared/data/real "
            "in the project's workspace). Pass --real DIR to point at them.",
            file=sys.stderr,
        )
        return 2
    real = load_real(args.real, args.frames)
    if not real:
        print(f"fit_depth_noise: {args.real} holds none of {', '.join(REAL_SETS)}: nothing to fit.", file=sys.stderr)
        return 2
    sim, sweep = simulated(args.frames)
    print("Depth noise by one estimator: plane fits on 15x15 px flat patches (see the module docstring)\n")
    print(table(real + sim + [sweep]))
    offsets = colour_depth_offsets_ms(args.real)
    if len(offsets):
        print(
            f"\ncolour-depth stamp offset, tum_fr1_rpy associations: median {np.median(offsets):.1f} ms, "
            f"range {offsets.min():.1f}-{offsets.max():.1f} ms (Kinect v1, unsynchronised)"
        )
    from stages.simulate.config import DepthNoise

    d = DepthNoise()
    if not args.no_grid:
        share, length, target = fit_correlation(real)
        print(
            f"\nreal autocorrelation, mean of the data sets, lags 0-{LAGS - 1}: {np.array2string(target, precision=2)}"
        )
        print(
            f"best simulator match (grid over correlated_share x correlation_px): share {share}, {length} px "
            f"(defaults: {d.correlated_share}, {d.correlation_px} px)"
        )
    print(
        f"\nsimulator defaults: sigma_at_1m {d.sigma_at_1m * 1000:.2f} mm, correlated_share {d.correlated_share}, "
        f"correlation_px {d.correlation_px}, disparity step {d.disparity_step_px:.4f} px at f b = "
        f"{d.focal_baseline:.1f} px m -> {d.disparity_step_px / d.focal_baseline * 1000:.2f} mm at 1 m"
    )
    plot(real, sim, sweep, args.out)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
