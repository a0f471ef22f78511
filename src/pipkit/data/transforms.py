"""Image transforms for the camera inputs: resize (with the matching intrinsics),
photometric jitter and ImageNet normalization. Images are ``(H, W, 3)`` RGB numpy arrays
until :func:`to_chw_normalized` turns them into ``(3, H, W)`` float32 tensors' data.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

IMAGENET_MEAN_RGB = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD_RGB = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def resize_image(img: np.ndarray, size_hw: tuple[int, int]) -> tuple[np.ndarray, float, float]:
    """Resize ``(h, w, 3)`` to ``(H, W, 3)``; returns the image and the x, y scale factors.

    INTER_AREA when shrinking (no aliasing), INTER_LINEAR when enlarging.
    """
    h, w = img.shape[:2]
    out_h, out_w = int(size_hw[0]), int(size_hw[1])
    sx, sy = out_w / w, out_h / h
    if (out_h, out_w) != (h, w):
        interp = cv2.INTER_AREA if sx * sy < 1.0 else cv2.INTER_LINEAR
        img = cv2.resize(img, (out_w, out_h), interpolation=interp)
    return img, sx, sy


def scale_intrinsics(intrinsics: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics ``(3, 3)`` of an image resized by ``sx`` (width) and ``sy`` (height)."""
    out = np.array(intrinsics, dtype=np.float64, copy=True)
    out[0] *= sx
    out[1] *= sy
    return out


def img_from_ego(intrinsics: np.ndarray, cam_from_ego: np.ndarray) -> np.ndarray:
    """``(4, 4)`` projection ``K @ cam_from_ego``: ego (x, y, z, 1) -> (u*d, v*d, d, 1)."""
    view = np.eye(4, dtype=np.float64)
    view[:3, :3] = intrinsics
    return view @ cam_from_ego


def to_chw_normalized(img_rgb: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` RGB (uint8 0..255 or float 0..1) -> ``(3, H, W)`` ImageNet-normalized float32."""
    img = img_rgb.astype(np.float32)
    if img_rgb.dtype == np.uint8:
        img *= 1.0 / 255.0
    img = (img - IMAGENET_MEAN_RGB) / IMAGENET_STD_RGB
    return np.ascontiguousarray(img.transpose(2, 0, 1))


@dataclass(frozen=True)
class PhotometricJitter:
    """Random brightness, contrast, saturation and hue change of one RGB image.

    Each factor is drawn uniformly from ``[1 - x, 1 + x]`` (hue: a shift of up to ``hue``
    of a full turn), applied in that order; the result is clipped to [0, 1].
    """

    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.05

    def __call__(self, img_rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``(H, W, 3)`` uint8 or float RGB -> ``(H, W, 3)`` float32 RGB in [0, 1]."""
        img = img_rgb.astype(np.float32)
        if img_rgb.dtype == np.uint8:
            img *= 1.0 / 255.0
        img = img * rng.uniform(1 - self.brightness, 1 + self.brightness)
        gray_mean = float(_gray(img).mean())
        img = gray_mean + (img - gray_mean) * rng.uniform(1 - self.contrast, 1 + self.contrast)
        gray = _gray(img)[..., None]
        img = gray + (img - gray) * rng.uniform(1 - self.saturation, 1 + self.saturation)
        img = np.clip(img, 0.0, 1.0)
        shift_deg = 360.0 * rng.uniform(-self.hue, self.hue)
        if shift_deg:
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float32: H in [0, 360)
            hsv[..., 0] = (hsv[..., 0] + shift_deg) % 360.0
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        return np.clip(img, 0.0, 1.0).astype(np.float32)


def _gray(img: np.ndarray) -> np.ndarray:
    return img[..., 0] * 0.299 + img[..., 1] * 0.587 + img[..., 2] * 0.114
