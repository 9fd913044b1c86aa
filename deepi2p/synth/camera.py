"""KITTI's camera and lidar as measured devices, not ideal ones: what turns a
rendered frame's radiance into the image a Point Grey Flea2 writes (auto
exposure on the scene with the sky blown out, a tone curve, white balance,
vignetting, lens blur, shot and read noise, a Bayer mosaic and its
demosaicing) and a lidar hit's reflectance into the HDL-64E's (a compressed
response, a floor below which returns read 0, 0.01 steps).

Used by :mod:`deepi2p.synth.render` when ``SynthConfig.realism`` is on; the
parameters follow the statistics of the shared real KITTI sample
(``benchmarks/domain_stats.py``).
"""

from __future__ import annotations

import cv2
import numpy as np

# The sky is this many times brighter than the scene's exposure can hold, so it clips to white.
SKY_GAIN = (1.3, 2.2)
# Auto exposure puts the median of the solid scene's radiance here (before the tone curve).
EXPOSURE_TARGET = 0.3
TONE = 1.35  # out = (gain * radiance) ** TONE: KITTI's images are dark with bright highlights
VIGNETTING = 0.3  # brightness lost at the image corners
READ_NOISE, SHOT_NOISE = 0.006, 0.02  # 1 sigma, of [0, 1]; shot noise scales with sqrt(signal)
REFLECTANCE_FLOOR = 0.08  # of the surface's reflectance: a quarter of KITTI's returns read 0


def sky_gain(rng: np.random.Generator) -> float:
    """The frame's sky brightness relative to the scene's."""
    return float(rng.uniform(*SKY_GAIN))


def expose(radiance: np.ndarray, solid: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``radiance (H, W, 3)`` float32 (the scene's light, sky included) -> uint8 RGB,
    exposed for the pixels where ``solid (H, W)`` is true."""
    H, W, _ = radiance.shape
    level = np.median(radiance[solid].mean(1)) if solid.any() else EXPOSURE_TARGET
    gain = EXPOSURE_TARGET / max(float(level), 1e-3) * np.exp(rng.normal(0.0, 0.2))
    white = rng.normal(1.0, 0.04, 3).astype(np.float32)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    r2 = ((u - K[0, 2]) ** 2 + (v - K[1, 2]) ** 2) / (K[0, 2] ** 2 + K[1, 2] ** 2)
    light = radiance * (np.float32(gain) * white) * (1.0 - np.float32(VIGNETTING) * r2)[..., None]
    light = cv2.GaussianBlur(light, (5, 5), float(rng.uniform(0.3, 0.8)))
    signal = np.clip(light, 0.0, 1.0)
    noise = np.sqrt(READ_NOISE**2 + SHOT_NOISE**2 * signal) * rng.standard_normal(signal.shape, dtype=np.float32)
    image = np.clip(signal + noise, 0.0, 1.0) ** np.float32(TONE)
    return demosaic(np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8))


def demosaic(image: np.ndarray) -> np.ndarray:
    """``image (H, W, 3)`` uint8 RGB sampled through an RGGB Bayer mosaic and
    demosaiced again (OpenCV's bilinear): the colour fringes of a real sensor."""
    bayer = np.empty(image.shape[:2], np.uint8)
    bayer[0::2, 0::2] = image[0::2, 0::2, 0]
    bayer[0::2, 1::2] = image[0::2, 1::2, 1]
    bayer[1::2, 0::2] = image[1::2, 0::2, 1]
    bayer[1::2, 1::2] = image[1::2, 1::2, 2]
    # OpenCV names a pattern by its second row's first two pixels: RGGB is its "BG".
    return cv2.cvtColor(bayer, cv2.COLOR_BayerBG2RGB)


def lidar_reflectance(reflectance: np.ndarray) -> np.ndarray:
    """The HDL-64E's reading of a surface's ``reflectance (n,)`` in [0, 1]: a
    compressed response, 0 below its floor, in steps of 0.01."""
    out = np.where(reflectance < REFLECTANCE_FLOOR, 0.0, np.clip(np.maximum(reflectance, 0.0) ** 0.8, 0.0, 1.0))
    return (np.round(out * 100.0) / 100.0).astype(np.float32)
