"""Depth-sensor model: turns a noiseless render into what a real depth camera reports.

Applied in this order to the z-depth image (metres), all randomness from one
``np.random.Generator``:

1. **Axial noise**, zero mean, standard deviation ``sigma_z(z)``:
   stereo and structured light: ``sigma_z = z^2 * disparity_noise_px / (focal_px *
   |baseline_m|)`` (the triangulation error law: disparity d = f b / z, so dz = z^2 dd /
   (f b)); time of flight: ``sigma_z = tof_noise_floor_m + tof_noise_fraction * z``.
   The noise field mixes an independent per-pixel part and a spatially smooth part
   (Gaussian blur of width ``noise_correlation_px``, re-normalised to unit variance)
   with weight ``noise_correlation`` on the variance, like block-matching stereo's
   correlated error; the per-pixel standard deviation stays ``sigma_z`` exactly.
   With ``disparity_step_px`` > 0 (structured light) the disparity is then rounded to
   that step, so depth comes in steps of ``z^2 * step / (f |b|)``: a staircase that
   grows with the square of the distance (Primesense-class sensors).
2. **Shadows** (computed by ``render.raycast.stereo_shadow_mask``): no depth where the
   second imager (or the projector) cannot see the point.
3. **Grazing-angle dropout**: no depth with probability rising linearly from 0 at
   incidence ``grazing_start_deg`` to 1 at ``grazing_full_deg``.
4. **Flying pixels**: at a depth discontinuity (a 4-neighbour closer or farther by
   more than ``discontinuity_m``), with probability ``flying_pixel_probability`` the
   pixel reports a depth mixed uniformly between its own and that neighbour's.
   **Edge dropout** (``edge_dropout_px`` > 0, structured light, whose pattern cannot be
   decoded where its window straddles an edge): no depth within that many pixels of a
   discontinuity.
5. **Dropout holes**: blobs (a smooth random field thresholded at its quantile) that
   cover exactly ``hole_fraction`` of the image, blob scale ``hole_scale_px``.
   **Hard materials**: each object is, with probability ``material_dropout_probability``,
   dark, shiny or transparent; blobs covering a fraction drawn from
   ``material_dropout_fraction`` of its pixels report nothing.
6. **Range and quantisation**: no depth outside [``min_depth_m``, ``max_depth_m``];
   round to ``quantisation_m`` (1 mm) and store as uint16 millimetres (0 = none).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from model_export.scenes.cameras import SensorPreset

#: Output unit: one uint16 step is one millimetre.
DEPTH_UNIT_M = 0.001
UINT16_MAX = np.iinfo(np.uint16).max


@dataclass(frozen=True)
class SensorModel:
    """Parameters of the depth-sensor model (defaults: a D435 at 848x480). See module doc."""

    kind: str = "stereo"
    focal_px: float = 426.0
    baseline_m: float = 0.050
    #: Stereo matching error, RMS disparity in pixels (Intel quotes ~0.08 for D4xx).
    disparity_noise_px: float = 0.08
    #: Time-of-flight error: floor and part proportional to depth.
    tof_noise_floor_m: float = 0.0010
    tof_noise_fraction: float = 0.0010
    #: Share of the noise variance that is spatially smooth, and its blur width (px).
    noise_correlation: float = 0.5
    noise_correlation_px: float = 1.5
    grazing_start_deg: float = 72.0
    grazing_full_deg: float = 87.0
    flying_pixel_probability: float = 0.25
    discontinuity_m: float = 0.02
    hole_fraction: float = 0.01
    hole_scale_px: float = 4.0
    material_dropout_probability: float = 0.1
    material_dropout_fraction: tuple[float, float] = (0.3, 1.0)
    min_depth_m: float = 0.16
    max_depth_m: float = 3.0
    quantisation_m: float = DEPTH_UNIT_M
    #: Whether stereo shadows are applied (needs a shadow mask).
    stereo_shadows: bool = True
    #: Disparity quantisation step in pixels (0: none; structured light).
    disparity_step_px: float = 0.0
    #: No depth within this many pixels of a discontinuity (0: none; structured light).
    edge_dropout_px: int = 0

    def sigma_z_m(self, depth_m: np.ndarray) -> np.ndarray:
        """Standard deviation of the axial noise at z-depth ``depth_m`` (metres)."""
        z = np.asarray(depth_m, np.float64)
        if self.kind in TRIANGULATING_KINDS:
            return z * z * self.disparity_noise_px / (self.focal_px * abs(self.baseline_m))
        return self.tof_noise_floor_m + self.tof_noise_fraction * z

    def to_dict(self) -> dict:
        out = asdict(self)
        out["material_dropout_fraction"] = list(self.material_dropout_fraction)
        return out

    @classmethod
    def sample(cls, preset: SensorPreset, focal_px: float, rng: np.random.Generator) -> SensorModel:
        """A random sensor of the preset's kind, spanning good to poor units and scenes
        (the ``TRAINING_RANGES_*``); a structured-light preset gets its fixed model."""
        if preset.kind == "structured":
            return cls.structured_light(preset, focal_px)
        common = {"focal_px": float(focal_px),
                  **{k: float(rng.uniform(*r)) for k, r in TRAINING_RANGES_COMMON.items()}}
        if preset.kind == "stereo":
            return cls(
                kind="stereo",
                baseline_m=preset.baseline_m,
                **{k: float(rng.uniform(*r)) for k, r in TRAINING_RANGES_STEREO.items()},
                **common,
            )
        return cls(
            kind="tof",
            baseline_m=0.0,
            **{k: float(rng.uniform(*r)) for k, r in TRAINING_RANGES_TOF.items()},
            stereo_shadows=False,
            min_depth_m=0.25,
            **common,
        )

    @classmethod
    def structured_light(cls, preset: SensorPreset, focal_px: float) -> SensorModel:
        """The second sensor's model (``STRUCTURED_LIGHT``), for evaluation: every
        constant lies outside the ranges training draws from (tested)."""
        return cls(focal_px=float(focal_px), baseline_m=preset.baseline_m, **STRUCTURED_LIGHT)


#: Ranges ``SensorModel.sample`` draws each training scene's constants from (uniform),
#: in draw order: for every kind, then for stereo, then for time of flight.
TRAINING_RANGES_COMMON: dict[str, tuple[float, float]] = {
    "noise_correlation": (0.3, 0.8),
    "noise_correlation_px": (1.0, 2.5),
    "grazing_start_deg": (65.0, 78.0),
    "hole_fraction": (0.0, 0.03),
    "hole_scale_px": (2.0, 8.0),
}
TRAINING_RANGES_STEREO: dict[str, tuple[float, float]] = {
    "disparity_noise_px": (0.04, 0.12),
    "flying_pixel_probability": (0.05, 0.35),
}
TRAINING_RANGES_TOF: dict[str, tuple[float, float]] = {
    "tof_noise_floor_m": (0.0005, 0.002),
    "tof_noise_fraction": (0.0005, 0.002),
    "flying_pixel_probability": (0.3, 0.8),
}
#: Kinds whose depth comes from triangulation (error growing with depth squared).
TRIANGULATING_KINDS = ("stereo", "structured")

#: The second sensor's constants (with ``SECOND_SENSOR_PRESET``): a noisier disparity
#: (0.2 px RMS) quantised to 1/4 px, strongly correlated noise (a decoding window), no
#: depth 2 px around edges instead of flying pixels, dropout from 55 deg of incidence,
#: five times the holes in blobs of 12 px, a hard material on 30 % of the objects, and a
#: 0.45-1.25 m range. Not used by training.
STRUCTURED_LIGHT: dict = {
    "kind": "structured",
    "disparity_noise_px": 0.2,
    "disparity_step_px": 0.25,
    "noise_correlation": 0.9,
    "noise_correlation_px": 3.5,
    "grazing_start_deg": 55.0,
    "grazing_full_deg": 80.0,
    "flying_pixel_probability": 0.0,
    "edge_dropout_px": 2,
    "hole_fraction": 0.05,
    "hole_scale_px": 12.0,
    "material_dropout_probability": 0.3,
    "material_dropout_fraction": (0.5, 1.0),
    "min_depth_m": 0.45,
    "max_depth_m": 1.25,
    "stereo_shadows": True,
}


def _blur_variance(width_px: float) -> float:
    """Variance of unit white noise after ``ndimage.gaussian_filter`` of std ``width_px``:
    the squared norm of the (separable, truncated) kernel, squared for two axes."""
    impulse = np.zeros(int(8 * width_px) * 2 + 3)
    impulse[len(impulse) // 2] = 1.0
    kernel = ndimage.gaussian_filter1d(impulse, width_px, mode="constant")
    return float(np.sum(kernel**2) ** 2)


def correlated_unit_noise(
    shape: tuple[int, int], correlation: float, width_px: float, rng: np.random.Generator
) -> np.ndarray:
    """(H, W) float64 zero-mean noise of unit variance per pixel, partly smooth."""
    white = rng.standard_normal(shape)
    if correlation <= 0 or width_px <= 0:
        return white
    smooth = ndimage.gaussian_filter(rng.standard_normal(shape), width_px, mode="wrap")
    smooth /= np.sqrt(_blur_variance(width_px))
    return np.sqrt(1.0 - correlation) * white + np.sqrt(correlation) * smooth


def hole_mask(
    shape: tuple[int, int], fraction: float, scale_px: float, rng: np.random.Generator
) -> np.ndarray:
    """(H, W) bool blobs covering ``fraction`` of the image (exactly, up to ties)."""
    if fraction <= 0:
        return np.zeros(shape, dtype=bool)
    field = ndimage.gaussian_filter(rng.standard_normal(shape), scale_px, mode="wrap")
    k = int(round(fraction * field.size))
    if k <= 0:
        return np.zeros(shape, dtype=bool)
    threshold = np.partition(field.ravel(), field.size - k)[field.size - k]
    return field >= threshold


def _largest_neighbour_gap(depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) largest |depth jump| to a 4-neighbour (0 where none is valid) and that
    neighbour's depth (NaN where none)."""
    best_gap = np.zeros(depth_m.shape)
    partner = np.full(depth_m.shape, np.nan)
    padded = np.pad(depth_m, 1, constant_values=np.nan)
    h, w = depth_m.shape
    for dv, du in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        neighbour = padded[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        with np.errstate(invalid="ignore"):
            gap = np.abs(neighbour - depth_m)
            better = np.isfinite(gap) & (gap > best_gap)
        best_gap[better] = gap[better]
        partner[better] = neighbour[better]
    return best_gap, partner


def _flying_pixels(
    depth_m: np.ndarray, model: SensorModel, rng: np.random.Generator
) -> np.ndarray:
    """Depth with flying pixels mixed in at discontinuities (NaN stays NaN)."""
    out = depth_m.copy()
    best_gap, partner = _largest_neighbour_gap(depth_m)
    edge = best_gap > model.discontinuity_m
    fly = edge & (rng.random(depth_m.shape) < model.flying_pixel_probability)
    mix = rng.random(depth_m.shape)
    out[fly] = depth_m[fly] + mix[fly] * (partner[fly] - depth_m[fly])
    return out


def edge_dropout_mask(depth_m: np.ndarray, model: SensorModel) -> np.ndarray:
    """(H, W) bool: pixels within ``model.edge_dropout_px`` of a depth discontinuity."""
    if model.edge_dropout_px <= 0:
        return np.zeros(depth_m.shape, dtype=bool)
    edge = _largest_neighbour_gap(depth_m)[0] > model.discontinuity_m
    if model.edge_dropout_px > 1:
        edge = ndimage.binary_dilation(edge, iterations=model.edge_dropout_px - 1)
    return edge


def quantise_disparity(depth_m: np.ndarray, model: SensorModel) -> np.ndarray:
    """Depth (H, W) metres whose disparity f |b| / z is rounded to ``disparity_step_px``."""
    fb = model.focal_px * abs(model.baseline_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.round(fb / depth_m / model.disparity_step_px)
        return np.where(steps > 0, fb / (steps * model.disparity_step_px), np.nan)


def material_dropout_mask(
    instance_map: np.ndarray, model: SensorModel, rng: np.random.Generator
) -> np.ndarray:
    """(H, W) bool: pixels of "hard material" objects that report nothing.

    ``instance_map`` (H, W) int: object instance per pixel, negative = not an object.
    """
    mask = np.zeros(instance_map.shape, dtype=bool)
    ids = np.unique(instance_map[instance_map >= 0])
    hard = ids[rng.random(len(ids)) < model.material_dropout_probability]
    if len(hard) == 0:
        return mask
    field = ndimage.gaussian_filter(rng.standard_normal(instance_map.shape), model.hole_scale_px,
                                    mode="wrap")
    for i in hard:
        pixels = instance_map == i
        fraction = rng.uniform(*model.material_dropout_fraction)
        values = field[pixels]
        k = int(round(fraction * values.size))
        if k > 0:
            threshold = np.partition(values, values.size - k)[values.size - k]
            mask |= pixels & (field >= threshold)
    return mask


def apply_sensor_model(
    depth_m: np.ndarray,
    cos_incidence: np.ndarray,
    model: SensorModel,
    rng: np.random.Generator,
    shadow_mask: np.ndarray | None = None,
    instance_map: np.ndarray | None = None,
) -> np.ndarray:
    """Noiseless z-depth (H, W) float metres (NaN = no hit) -> sensor depth, uint16 mm.

    ``cos_incidence`` (H, W) is the cosine between viewing ray and surface normal;
    ``shadow_mask`` (H, W) bool marks stereo shadows (ignored when the model has
    ``stereo_shadows`` off); ``instance_map`` (H, W) int (object instance, < 0 = none)
    enables hard-material dropout. Returns (H, W) uint16, millimetres, 0 = no reading.
    """
    depth = np.asarray(depth_m, np.float64)
    shape = depth.shape
    valid = np.isfinite(depth)
    noise = correlated_unit_noise(shape, model.noise_correlation, model.noise_correlation_px, rng)
    noisy = np.where(valid, depth + noise * model.sigma_z_m(np.where(valid, depth, 0.0)), np.nan)
    if model.disparity_step_px > 0:
        noisy = quantise_disparity(noisy, model)
    if model.stereo_shadows and shadow_mask is not None:
        noisy[shadow_mask] = np.nan
    angle_deg = np.rad2deg(np.arccos(np.clip(cos_incidence, 0.0, 1.0)))
    span = max(model.grazing_full_deg - model.grazing_start_deg, 1e-6)
    p_grazing = np.clip((angle_deg - model.grazing_start_deg) / span, 0.0, 1.0)
    noisy[rng.random(shape) < p_grazing] = np.nan
    edges = edge_dropout_mask(noisy, model)
    noisy = _flying_pixels(noisy, model, rng)
    noisy[edges] = np.nan
    noisy[hole_mask(shape, model.hole_fraction, model.hole_scale_px, rng)] = np.nan
    if instance_map is not None:
        noisy[material_dropout_mask(instance_map, model, rng)] = np.nan
    with np.errstate(invalid="ignore"):
        in_range = (noisy >= model.min_depth_m) & (noisy <= model.max_depth_m)
    steps = np.zeros(shape, dtype=np.float64)
    steps[in_range] = np.round(noisy[in_range] / model.quantisation_m)
    mm = steps * (model.quantisation_m / DEPTH_UNIT_M)
    return np.clip(np.round(mm), 0, UINT16_MAX).astype(np.uint16)
