"""Sensor models: from noise-free radiance and depth to what a RealSense D435i-like camera publishes.

Each nuisance is one physically motivated step with its parameter in
:class:`~stages.simulate.config.ColourNoise` / :class:`~stages.simulate.config.DepthNoise`, applied in
the order the light and the electronics meet them (scene motion during exposure, lens, gain, photon and
read noise, ADC, tone curve). Everything is vectorised numpy/OpenCV and draws its randomness only from
the ``rng`` passed in, in a fixed order, so a recording replays bit for bit from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from stages.simulate.config import ColourNoise, DepthNoise

NOMINAL_GAIN = 1.6  # radiance -> linear sensor fraction at log-exposure 0: soil mid-grey, fruit glints clip
AUTO_EXPOSURE_TAU_S = 20.0  # the camera's AE/AWB slowly pull drift back; keeps long recordings usable
_ADC_LEVELS = 4096  # 12-bit raw, then the tone curve: cheap (a LUT) and bands like a real ISP
_EDGE_JUMP_M = 0.03  # depth discontinuity that defeats stereo matching


# ----------------------------------------------------------------------------------------------
# Colour
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ColourState:
    """Slowly varying camera state: log exposure gain and per-channel log white-balance gains."""

    exposure: float = 0.0
    white_balance: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def initial(cls, cfg: ColourNoise | None = None, rng: np.random.Generator | None = None) -> ColourState:
        """Neutral state; with ``cfg`` and ``rng``, an offset as if AE/AWB had converged a bit off (about
        five seconds' worth of drift), so recordings differ in overall tone as well as over time."""
        if cfg is None or rng is None:
            return cls()
        spread = np.sqrt(5.0)
        wb = rng.standard_normal(3) * cfg.white_balance_drift * spread
        return cls(
            float(rng.standard_normal() * cfg.exposure_drift * spread), (float(wb[0]), float(wb[1]), float(wb[2]))
        )


def advance_colour_state(state: ColourState, cfg: ColourNoise, dt: float, rng: np.random.Generator) -> ColourState:
    """One step of a mean-reverting random walk (Ornstein-Uhlenbeck) over ``dt`` seconds.

    Over a frame interval it is the random walk of std ``drift * sqrt(dt)`` that the config
    describes; the weak pull towards 0 (``AUTO_EXPOSURE_TAU_S``) stands for the auto-exposure loop
    and stops minute-long recordings from drifting to black or white. Always draws four normals,
    so the rng stream does not depend on ``dt``.
    """
    noise = rng.standard_normal(4)
    dt = max(float(dt), 0.0)
    keep = np.exp(-dt / AUTO_EXPOSURE_TAU_S)
    step = np.sqrt(dt)
    exposure = state.exposure * keep + cfg.exposure_drift * step * noise[0]
    wb = np.asarray(state.white_balance) * keep + cfg.white_balance_drift * step * noise[1:]
    return replace(state, exposure=float(exposure), white_balance=(float(wb[0]), float(wb[1]), float(wb[2])))


def colour_sensor(
    radiance: np.ndarray, state: ColourState, cfg: ColourNoise, blur_px: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """Linear radiance [H, W, 3] -> published RGB uint8 [H, W, 3].

    ``blur_px`` is the image-space motion (du, dv) of the scene during the exposure, in pixels.
    Draws from ``rng`` in a fixed order: glare decision (+ its parameters), then pixel noise.
    """
    x: np.ndarray = np.ascontiguousarray(radiance, dtype=np.float32)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ValueError(f"colour_sensor expects radiance [H, W, 3], got {x.shape}")
    h, w, _ = x.shape
    x = motion_blur(x, blur_px)
    gain = (NOMINAL_GAIN * np.exp(state.exposure + np.asarray(state.white_balance))).astype(np.float32)
    if rng.random() < cfg.glare_probability:  # flare enters after the optics' falloff, before the gain
        x = x * _vignette(h, w, cfg.vignetting) + _glare(h, w, rng)
        x *= gain
    else:
        x = x * (_vignette(h, w, cfg.vignetting) * gain)
    x = _add_sensor_noise(x, cfg, rng)
    raw = np.clip(x * np.float32(_ADC_LEVELS - 1) + np.float32(0.5), 0, _ADC_LEVELS - 1).astype(np.uint16)
    published: np.ndarray = np.take(_tone_lut(), raw)
    return chroma_denoise(published, cfg.chroma_denoise_px * w / 640.0)


def chroma_denoise(rgb: np.ndarray, sigma_px: float) -> np.ndarray:
    """The camera ISP's chroma noise reduction: the colour difference channels (YCrCb's Cr, Cb) low-passed, the
    luma kept. Demosaicing already shares colour between neighbouring pixels, and every consumer camera then smooths
    chroma further, so real frames show luma grain but little colour speckle; without this step independent
    per-channel noise turns a tenth of dark soil pixels "green" by excess green (2G - R - B > 20)."""
    if sigma_px <= 0:
        return rgb
    ycc = cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb)
    for channel in (1, 2):
        ycc[..., channel] = cv2.GaussianBlur(ycc[..., channel], (0, 0), sigma_px)
    out: np.ndarray = cv2.cvtColor(ycc, cv2.COLOR_YCrCb2RGB)
    return out


def motion_blur(image: np.ndarray, blur_px: tuple[float, float]) -> np.ndarray:
    """Box blur along the motion segment, which is what an exposure integrates for a constant image
    motion (rolling-shutter skew is not modelled); a no-op under half a pixel."""
    du, dv = float(blur_px[0]), float(blur_px[1])
    if np.hypot(du, dv) < 0.5:
        return image
    return cv2.filter2D(image, -1, _line_kernel(du, dv), borderType=cv2.BORDER_REFLECT)


def _line_kernel(du: float, dv: float) -> np.ndarray:
    """Anti-aliased, normalised, centred line kernel of length hypot(du, dv) (symmetric, so
    filter2D's correlation equals convolution)."""
    length = np.hypot(du, dv)
    half = int(np.ceil(max(abs(du), abs(dv)) / 2)) + 1
    size = 2 * half + 1
    k = np.zeros((size, size), np.float64)
    steps = np.linspace(-0.5, 0.5, max(int(np.ceil(length * 8)), 2))
    px, py = half + steps * du, half + steps * dv
    x0, y0 = np.floor(px).astype(int), np.floor(py).astype(int)
    fx, fy = px - x0, py - y0
    for ox, oy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + oy, x0 + ox), wgt)
    kernel: np.ndarray = (k / k.sum()).astype(np.float32)
    return kernel


@lru_cache(maxsize=8)
def _vignette(h: int, w: int, strength: float) -> np.ndarray:
    """cos^4-law falloff 1 / (1 + a r^2)^2, with ``a`` chosen so the corners lose ``strength``.

    Stored as [H, W, 3]: multiplying by a trailing-axis broadcast is several times slower in numpy.
    """
    a = (1.0 - strength) ** -0.5 - 1.0 if strength < 1 else 1e6
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    v = (1.0 / (1.0 + a * r2) ** 2).astype(np.float32)
    v3 = np.ascontiguousarray(np.repeat(v[..., None], 3, axis=2))
    v3.setflags(write=False)
    return v3


def _glare(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A large warm-white veiling blob (sun or lamp flare, often partly off-frame) plus a uniform veil."""
    cx, cy = rng.uniform(-0.2, 1.2) * w, rng.uniform(-0.2, 1.2) * h
    sigma = rng.uniform(0.15, 0.35) * np.hypot(w, h)
    amplitude = rng.uniform(0.3, 1.0)
    veil = rng.uniform(0.02, 0.06)
    colour = np.array([1.0, 0.95, 0.85]) * np.exp(0.05 * rng.standard_normal(3))
    gx = np.exp(-0.5 * ((np.arange(w) - cx) / sigma) ** 2)
    gy = np.exp(-0.5 * ((np.arange(h) - cy) / sigma) ** 2)
    blob = (amplitude * np.outer(gy, gx) + veil).astype(np.float32)
    return blob[..., None] * colour.astype(np.float32)


def _add_sensor_noise(x: np.ndarray, cfg: ColourNoise, rng: np.random.Generator) -> np.ndarray:
    """Shot (Poisson-like, variance proportional to signal) plus read noise, in 8-bit DN units."""
    if cfg.read_noise <= 0 and cfg.shot_noise <= 0:
        return x
    # variance in (fraction of full scale)^2: (read^2 + shot * 255 x) / 255^2
    var = np.maximum(x, 0.0)
    var *= np.float32(cfg.shot_noise / 255.0)
    var += np.float32((cfg.read_noise / 255.0) ** 2)
    noise = _normal(x.shape, rng)
    noise *= np.sqrt(var)
    noisy: np.ndarray = x + noise
    return noisy


def _normal(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Standard normal float32 noise seeded from ``rng``.

    OpenCV's generator is about 3x faster than numpy's for image-sized fields, which matters at
    ~1 M samples per frame. Its state is per thread and is re-seeded from ``rng`` on every call, so
    the result depends only on ``rng`` (one draw from it per call).
    """
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    out = np.empty(shape, np.float32)
    flat = out.reshape(shape[0], -1)
    cv2.randn(flat, 0.0, 1.0)  # type: ignore[call-overload]  # OpenCV's stubs want arrays; scalars are valid
    return out


@lru_cache(maxsize=1)
def _tone_lut() -> np.ndarray:
    """12-bit linear -> 8-bit sRGB transfer curve."""
    lin = np.arange(_ADC_LEVELS) / (_ADC_LEVELS - 1)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    lut = np.clip(np.round(srgb * 255), 0, 255).astype(np.uint8)
    lut.setflags(write=False)
    return lut


# ----------------------------------------------------------------------------------------------
# Depth
# ----------------------------------------------------------------------------------------------

#: Image width the depth noise's correlation length refers to (DepthNoise.correlation_px).
_NATIVE_WIDTH = 640


def depth_sensor(depth_m: np.ndarray, albedo: np.ndarray, cfg: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """Exact z-depth [H, W] (0 = no surface) -> published uint16 millimetres, 0 = no reading.

    Active stereo measures disparity d = f b / z, so the model works in disparity: pixels on a depth
    edge first become mixed ("flying") readings between foreground and background, then a noise field
    (white plus low-pass filtered, the size of a matching window) is added to the disparity, which
    makes the depth error grow with z^2 (``sigma_at_1m`` at 1 m); the disparity is quantised to
    sub-pixel steps, and the depth rounded to millimetres. Readings are lost at depth edges
    (occlusion shadows, widened to the left like the D435's, whose right imager sees around the left
    side of near objects), on dark surfaces, at random, and outside the working range.

    Draws from ``rng``, in this order: a seed for the white field, a seed for the correlated field, one
    uniform field (which also picks the flying pixels), then one blend weight per flying pixel.
    """
    z = np.ascontiguousarray(depth_m, dtype=np.float32)
    if z.ndim != 2:
        raise ValueError(f"depth_sensor expects depth [H, W], got {z.shape}")
    if albedo.shape[:2] != z.shape:
        raise ValueError(f"albedo {albedo.shape} does not match depth {z.shape}")
    valid = z > 0
    noise = _correlated_noise(z.shape, cfg, rng)
    uniform = rng.random(z.shape, dtype=np.float32)

    shadow, near, far = _edge_shadow(z)
    p_keep = np.full(z.shape, 1.0 - cfg.random_dropout, np.float32)
    if cfg.edge_holes > 0:
        p_keep *= np.where(shadow, np.float32(1.0 - cfg.edge_holes), np.float32(1.0))
    if cfg.dark_dropout > 0:
        dark = _mean_albedo(albedo) < cfg.dark_albedo
        p_keep *= np.where(dark, np.float32(1.0 - cfg.dark_dropout), np.float32(1.0))
    kept = uniform < p_keep

    # Flying pixels: among the kept edge pixels, a share ``flying_pixels`` (u < p_keep * share, u being
    # uniform on [0, p_keep) there) reads a blend of the nearest and farthest surface around it.
    flying = shadow & kept & (near > 0) & (uniform < p_keep * np.float32(cfg.flying_pixels))
    index = np.flatnonzero(flying)
    blend = rng.random(index.size, dtype=np.float32)
    if index.size:
        z = z.copy()
        z.ravel()[index] = near.ravel()[index] + blend * (far.ravel()[index] - near.ravel()[index])

    fb = np.float32(cfg.focal_baseline)
    disparity = fb / np.where(valid, z, np.float32(1.0))
    disparity += np.float32(cfg.sigma_at_1m) * fb * noise  # sigma_z = z^2 sigma_d / (f b): sigma_at_1m at 1 m
    if cfg.disparity_step_px > 0:
        step = np.float32(cfg.disparity_step_px)
        disparity = np.rint(disparity / step) * step
    positive = disparity > 0
    noisy = fb / np.where(positive, disparity, np.float32(1.0))

    ok = valid & positive & kept & (noisy >= cfg.min_range) & (noisy <= cfg.max_range)
    mm = np.rint(noisy * np.float32(1000.0))
    return np.where(ok, np.clip(mm, 0, 65535), 0).astype(np.uint16)


def _mean_albedo(albedo: np.ndarray) -> np.ndarray:
    if albedo.ndim == 2:
        return albedo
    a = np.ascontiguousarray(albedo, np.float32)
    return cv2.transform(a, np.full((1, 3), 1.0 / 3.0, np.float32))


def _correlated_noise(shape: tuple[int, int], cfg: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance noise: ``correlated_share`` of the variance from a Gaussian-blurred white field
    (autocorrelation exp(-r^2 / L^2), L = ``correlation_px`` scaled to the image width), the rest white.

    A Gaussian blur of std s turns white noise into a field with Gaussian autocorrelation of std
    s sqrt(2), i.e. 1/e at r = 2 s; dividing by the kernel's L2 norm restores unit variance. Two
    independent draws (white, then correlated), so the two shares are exactly what the config says.
    """
    white = _normal(shape, rng)
    source = _normal(shape, rng)
    share = float(cfg.correlated_share)
    length = cfg.correlation_px * shape[1] / _NATIVE_WIDTH
    sigma = max(length / 2.0, 0.3)
    k1 = cv2.getGaussianKernel(2 * int(np.ceil(3 * sigma)) + 1, sigma).ravel()
    norm = float((k1**2).sum())  # the 2-D kernel's squared L2 norm is this squared
    blurred: np.ndarray = cv2.sepFilter2D(source, -1, k1, k1, borderType=cv2.BORDER_REFLECT)
    blurred *= np.float32(np.sqrt(share) / norm)
    white *= np.float32(np.sqrt(1.0 - share))
    white += blurred
    return white


def _edge_shadow(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels within one pixel of a > 3 cm jump (or of a pixel without surface), widened 2 px leftwards,
    with the nearest and farthest depth of each pixel's 3x3 neighbourhood (the two surfaces a
    matching window at an edge straddles)."""
    box = np.ones((3, 3), np.uint8)
    far, near = cv2.dilate(z, box), cv2.erode(z, box)
    jump = far - near > _EDGE_JUMP_M
    left = np.ones((1, 3), np.uint8)
    return cv2.dilate(jump.view(np.uint8), left, anchor=(0, 0)).astype(bool), near, far


# ----------------------------------------------------------------------------------------------
# Mechanism check: saturated glare on labelled frames
# ----------------------------------------------------------------------------------------------

SATURATED = 255  #: the value all three channels of a glare-patch pixel have


def saturated_glare(
    rgb: np.ndarray, label: np.ndarray, coverage: tuple[float, float], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Over-exposed patches on a published image: (new rgb, mask of the patch pixels).

    Several large, randomly elongated blobs (half of them centred on plant pixels, so the plants are
    hidden as often as the soil) are thresholded at the quantile that makes them cover a fraction
    drawn from ``coverage``; inside, every channel is exactly 255 (a clipped sensor has no noise),
    around it a soft bloom brightens the image without ever reaching 255 in all channels, so the
    patch is exactly the set R == G == B == 255 that the image itself shows. Draws from ``rng``: the
    coverage, the number of blobs, then six numbers per blob.
    """
    h, w = label.shape
    target = float(rng.uniform(coverage[0], coverage[1]))
    n_blobs = int(rng.integers(3, 7))
    plant = np.flatnonzero(label.ravel() > 0)
    sh, sw = max(h // 4, 8), max(w // 4, 8)  # the blobs are smooth: build them at quarter size
    yy, xx = np.mgrid[0:sh, 0:sw].astype(np.float32)
    field = np.zeros((sh, sw), np.float32)
    diagonal = float(np.hypot(sw, sh))
    for _ in range(n_blobs):
        on_plant, pick, cu, cv = rng.random(4)
        sigma = rng.uniform(0.06, 0.14) * diagonal
        aspect, angle = rng.uniform(0.5, 2.0), rng.uniform(0.0, np.pi)
        if on_plant < 0.5 and plant.size:
            centre = plant[min(int(pick * plant.size), plant.size - 1)]
            cy, cx = (centre // w) * sh / h, (centre % w) * sw / w
        else:
            cy, cx = cv * sh, cu * sw
        c, s = np.cos(angle), np.sin(angle)
        a = ((xx - cx) * c + (yy - cy) * s) / (sigma * np.sqrt(aspect))
        b = (-(xx - cx) * s + (yy - cy) * c) * np.sqrt(aspect) / sigma
        field += np.exp(-0.5 * (a * a + b * b)).astype(np.float32)
    field = cv2.resize(field, (w, h), interpolation=cv2.INTER_LINEAR)
    threshold = np.partition(field.ravel(), field.size - max(int(round(target * field.size)), 1))[
        field.size - max(int(round(target * field.size)), 1)
    ]
    mask = field >= threshold
    # bloom: up to 90 % of the way to white just outside the patch (floor keeps it below 255)
    ramp = np.clip((field - 0.6 * threshold) / max(0.4 * float(threshold), 1e-6), 0.0, 1.0) * np.float32(0.9)
    out = rgb.astype(np.float32)
    out += (np.float32(SATURATED) - out) * ramp[..., None]
    out = np.floor(out).astype(np.uint8)
    out[mask] = SATURATED
    return out, mask
