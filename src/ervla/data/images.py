"""Images of training samples: the one resize of each image and the seeded augmentation around it.

Each image is resampled once on its way to the vision tower. The size it is resampled to is the model's
(the backbone adapter's `image_size`: the processor's `max_image_pixels` cap, then the family's own grid),
so the data pipeline does not know it: a training sample carries its images as decoded plus, per view, the
draws of its augmentation (`ImageAugment`); the processor applies them together with the resize
(`ImageAugment.apply`), and an image without augmentation is resized alone (`resize_image`).

    crop        a random crop of `crop_scale` of each side of the decoded image, resampled to the model's
                size in the same pass (bilinear, as the crop was resized back before)
    photometric brightness, contrast, saturation, hue at the model's size, after the resize

Every draw comes from the numpy Generator handed to `draw_augment`, 6 per view whatever the image, so a
seed fixes the sample and the rng stream never depends on an image's size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageEnhance

DRAWS = 6  # uniforms per view: crop x0, y0, brightness, contrast, saturation, hue
BICUBIC, BILINEAR = Image.Resampling.BICUBIC, Image.Resampling.BILINEAR


@dataclass(frozen=True)
class AugmentConfig:
    """Image augmentation of training samples (the paper: random crop, photometric distortion). The resize
    is the model's (`ProcessorConfig.max_image_pixels`), not a field here."""

    crop_scale: float = 0.95  # random crop of this fraction of each side, resized to the model's size
    brightness: float = 0.2  # brightness factor drawn from [1 - b, 1 + b]
    contrast: float = 0.2  # contrast factor drawn from [1 - c, 1 + c]
    saturation: float = 0.2  # saturation factor drawn from [1 - s, 1 + s]
    hue: float = 0.05  # hue shift drawn from [-h, h] turns of the colour wheel
    enabled: bool = True  # False: the resize only (what evaluation and validation see)

    def __post_init__(self) -> None:
        if not 0.0 < self.crop_scale <= 1.0:
            raise ValueError(f"augment.crop_scale={self.crop_scale}; use a fraction in (0, 1] (paper: 0.95)")
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"augment.{name}={getattr(self, name)}; use a value in [0, 1)")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"augment.hue={self.hue}; use a value in [0, 0.5]")


def fit_max_pixels(height: int, width: int, max_pixels: int | None) -> tuple[int, int]:
    """(H, W) -> (H', W') with H' W' <= max_pixels, aspect kept, never larger (None: unchanged)."""
    if max_pixels is None or width * height <= max_pixels:
        return height, width
    s = math.sqrt(max_pixels / (width * height))
    return max(1, int(height * s)), max(1, int(width * s))


def resize_image(image: np.ndarray, size: tuple[int, int], resample: int = BICUBIC) -> np.ndarray:
    """(H, W, 3) uint8 -> (H', W', 3) uint8 at size (H', W'): one resample with the PIL filter `resample`,
    none at the same size."""
    image = np.asarray(image)
    if tuple(image.shape[:2]) == tuple(size):
        return image
    return np.asarray(Image.fromarray(image).resize((size[1], size[0]), resample))


def resize_to_max_pixels(img: Image.Image, max_pixels: int | None) -> Image.Image:
    """A PIL image downscaled (never upscaled) so that W * H <= max_pixels, aspect kept (None: unchanged)."""
    h, w = fit_max_pixels(img.size[1], img.size[0], max_pixels)
    return img if (w, h) == img.size else img.resize((w, h), BICUBIC)


@dataclass(frozen=True)
class ImageAugment:
    """One view's augmentation: its config and its draws, applied with the resize by the processor."""

    cfg: AugmentConfig  # crop and photometric ranges
    draws: tuple[float, ...]  # DRAWS uniforms in [0, 1): crop x0, y0, brightness, contrast, saturation, hue

    def apply(self, image: np.ndarray, size: tuple[int, int], resample: int = BICUBIC) -> np.ndarray:
        """(H, W, 3) uint8 -> (H', W', 3) uint8 at size (H', W'): crop and resize in one resample, then the
        photometric distortion; without a crop, the resize alone with `resample`. An image already at `size`
        is cropped and resampled back exactly as before the resize moved to the processor (bit-identical)."""
        cfg, u = self.cfg, self.draws
        img = Image.fromarray(np.asarray(image, dtype=np.uint8))
        w, h = img.size
        if cfg.crop_scale < 1.0:
            cw, ch = max(1, round(w * cfg.crop_scale)), max(1, round(h * cfg.crop_scale))
            x0, y0 = int(u[0] * (w - cw + 1)), int(u[1] * (h - ch + 1))
            img = img.crop((x0, y0, x0 + cw, y0 + ch)).resize((size[1], size[0]), BILINEAR)
        elif (h, w) != tuple(size):
            img = img.resize((size[1], size[0]), resample)
        img = ImageEnhance.Brightness(img).enhance(1.0 + cfg.brightness * (2 * u[2] - 1))
        img = ImageEnhance.Contrast(img).enhance(1.0 + cfg.contrast * (2 * u[3] - 1))
        img = ImageEnhance.Color(img).enhance(1.0 + cfg.saturation * (2 * u[4] - 1))
        shift = cfg.hue * (2 * u[5] - 1)
        if shift:
            hsv = np.asarray(img.convert("HSV")).copy()
            hsv[..., 0] = (hsv[..., 0].astype(np.int16) + round(shift * 255)) % 256
            img = Image.fromarray(hsv, "HSV").convert("RGB")
        return np.asarray(img)


def draw_augment(cfg: AugmentConfig, rng: np.random.Generator | None) -> ImageAugment | None:
    """One view's draws (DRAWS values from rng), or None where augmentation is off or no rng is given."""
    if not cfg.enabled or rng is None:
        return None
    return ImageAugment(cfg, tuple(float(x) for x in rng.random(DRAWS)))


def augment_image(
    image: np.ndarray,
    cfg: AugmentConfig,
    rng: np.random.Generator | None,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 -> (H', W', 3) uint8 at size (None: its own): draw and apply in one call, for code
    that holds the image and the model's size at once."""
    size = tuple(np.asarray(image).shape[:2]) if size is None else size
    aug = draw_augment(cfg, rng)
    return resize_image(image, size) if aug is None else aug.apply(image, size)
