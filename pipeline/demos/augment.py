"""Image augmentations for the store's optional ``n_aug`` embedding variants.

The paper trains with LIBERO's augmentations: a random translation of up to 8 pixels (replicate /
edge padding, then a random crop back to the original size) and colour jitter of 0.3 (brightness,
contrast, saturation and hue, applied in a random order per image, as torchvision's ColorJitter
does).  The store precomputes embeddings, so the augmentations are applied to the raw images before
encoding, ``n_aug`` times per frame, and one variant is sampled at training time.

Pure numpy: uint8 (N, H, W, 3) in, uint8 (N, H, W, 3) out, every random draw from the given
``np.random.Generator`` (same generator state -> same images).  The functions do not care about
image orientation; a translation or colour change means the same in either.
"""

from __future__ import annotations

import numpy as np

from pipeline.core.errors import ValidationError

#: LIBERO's augmentation strengths (``TranslationAug(translation=8)``, ``ImgColorJitterAug(0.3, ...)``).
MAX_SHIFT_PX = 8
JITTER_STRENGTH = 0.3


def _check(images: np.ndarray, who: str) -> np.ndarray:
    if not isinstance(images, np.ndarray) or images.ndim != 4 or images.shape[-1] != 3:
        shape = getattr(images, "shape", type(images).__name__)
        raise ValidationError(f"{who}: expected images of shape (N, H, W, 3); got {shape}")
    if images.dtype != np.uint8:
        raise ValidationError(f"{who}: expected uint8 images; got dtype {images.dtype}")
    return images


def random_translate(images: np.ndarray, rng: np.random.Generator, max_shift: int = MAX_SHIFT_PX) -> np.ndarray:
    """Shift each image by an integer (dy, dx) in [-max_shift, max_shift], filling with edge pixels."""
    images = _check(images, "random_translate")
    if max_shift < 0:
        raise ValueError(f"max_shift must be >= 0; got {max_shift}")
    n, h, w, _ = images.shape
    if max_shift == 0 or n == 0:
        return images.copy()
    padded = np.pad(images, ((0, 0), (max_shift, max_shift), (max_shift, max_shift), (0, 0)), mode="edge")
    offsets = rng.integers(0, 2 * max_shift + 1, size=(n, 2))  # crop corner in the padded image
    out = np.empty_like(images)
    for i, (oy, ox) in enumerate(offsets):
        out[i] = padded[i, oy : oy + h, ox : ox + w]
    return out


def _rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """float (..., 3) in [0, 1] -> HSV in [0, 1]."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    maxc = rgb.max(axis=-1)
    minc = rgb.min(axis=-1)
    delta = maxc - minc
    safe = np.where(delta > 0, delta, 1.0)
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    hue = np.where(maxc == r, bc - gc, np.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    hue = np.where(delta > 0, (hue / 6.0) % 1.0, 0.0)
    sat = np.where(maxc > 0, delta / np.where(maxc > 0, maxc, 1.0), 0.0)
    return np.stack([hue, sat, maxc], axis=-1)


def _hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    i = np.floor(h * 6.0)
    f = h * 6.0 - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    i = i.astype(np.int64) % 6
    r = np.choose(i, [v, q, p, p, t, v])
    g = np.choose(i, [t, v, v, q, p, p])
    b = np.choose(i, [p, p, t, v, v, q])
    return np.stack([r, g, b], axis=-1)


def _grey(img: np.ndarray) -> np.ndarray:
    """ITU-R 601 luma, as torchvision's rgb_to_grayscale."""
    return (0.299 * img[..., 0] + 0.587 * img[..., 1] + 0.114 * img[..., 2])[..., None]


def color_jitter(
    images: np.ndarray,
    rng: np.random.Generator,
    brightness: float = JITTER_STRENGTH,
    contrast: float = JITTER_STRENGTH,
    saturation: float = JITTER_STRENGTH,
    hue: float = JITTER_STRENGTH,
) -> np.ndarray:
    """Per image: brightness/contrast/saturation factors in [1-s, 1+s], a hue shift in [-hue, hue]
    (fraction of the colour wheel), applied in a random order."""
    images = _check(images, "color_jitter")
    if min(brightness, contrast, saturation, hue) < 0 or hue > 0.5:
        raise ValueError("jitter strengths must be >= 0 and hue <= 0.5")
    out = np.empty_like(images)
    for i in range(len(images)):
        img = images[i].astype(np.float32) / np.float32(255.0)
        factors = {
            "brightness": rng.uniform(1 - brightness, 1 + brightness),
            "contrast": rng.uniform(1 - contrast, 1 + contrast),
            "saturation": rng.uniform(1 - saturation, 1 + saturation),
            "hue": rng.uniform(-hue, hue),
        }
        for op in rng.permutation(list(factors)):
            f = factors[op]
            if op == "brightness":
                img = img * f
            elif op == "contrast":
                img = (img - _grey(img).mean()) * f + _grey(img).mean()
            elif op == "saturation":
                img = (img - _grey(img)) * f + _grey(img)
            else:
                hsv = _rgb_to_hsv(img)
                hsv[..., 0] = (hsv[..., 0] + f) % 1.0
                img = _hsv_to_rgb(hsv)
            img = np.clip(img, 0.0, 1.0)
        out[i] = np.round(img * 255.0).astype(np.uint8)
    return out


def augment_images(
    images: np.ndarray,
    rng: np.random.Generator,
    max_shift: int = MAX_SHIFT_PX,
    jitter: float = JITTER_STRENGTH,
) -> np.ndarray:
    """One augmented variant of each image: translation, then colour jitter."""
    shifted = random_translate(images, rng, max_shift)
    return color_jitter(shifted, rng, jitter, jitter, jitter, jitter)
