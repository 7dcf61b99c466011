"""On-the-fly photometric augmentation (albumentations 2.x) of preprocessed uint8 frames.

Source thesis section 6.6.4 / 7.2 (imgaug): colour temperature, brightness multiply and add, contrast,
Gaussian blur, additive Gaussian noise, coarse salt-and-pepper and coarse dropout; no flips and no other
geometric change -- a mirrored road swaps LEFT and RIGHT, and a shifted horizon changes the steering label.
The thesis keeps dropout / noise / salt-and-pepper as the "fixed" road-focusing group and varies colour and
brightness for weather robustness; here each is drawn independently with its own probability.

``thesis`` is ``default`` plus the thesis's rain (figure 6-11: imgaug's Rain, here albumentations'
RandomRain: slanted streaks, slight blur and darkening), drawn with probability 0.2.

Frames are augmented after crop + resize (88x200), in RGB.
"""
from typing import Any, Dict, Tuple

import numpy as np

from inference.errors import UserError

STRENGTHS = ("none", "light", "default", "thesis")
RAIN_P = 0.2  # the thesis shows rain as one of five augmented variants of a scenario (6.6.4)


def _coarse_salt_and_pepper_cls():
    import albumentations as A
    import cv2

    class CoarseSaltAndPepper(A.ImageOnlyTransform):
        """imgaug's CoarseSaltAndPepper: salt/pepper drawn on a coarse grid, then upscaled (blocky specks).

        albumentations 2.x has only the per-pixel ``SaltAndPepper``; the coarse variant imitates dirt and
        glare blobs on the lens better, which is why the thesis used it.
        """

        def __init__(self, amount: Tuple[float, float] = (0.01, 0.05), size_px: Tuple[int, int] = (2, 8),
                     p: float = 0.5):
            super().__init__(p=p)
            self.amount = tuple(amount)
            self.size_px = tuple(size_px)

        def get_params_dependent_on_data(self, params: Dict[str, Any], data: Dict[str, Any]) -> Dict[str, Any]:
            h, w = params["shape"][:2]
            cell = self.py_random.randint(int(self.size_px[0]), int(self.size_px[1]))
            gh, gw = max(1, h // cell), max(1, w // cell)
            amount = self.py_random.uniform(*self.amount)
            u = self.random_generator.random((gh, gw))
            salt = self.random_generator.random((gh, gw)) < 0.5
            grid = np.full((gh, gw), 127, np.uint8)  # 127 = untouched
            grid[(u < amount) & salt] = 255
            grid[(u < amount) & ~salt] = 0
            return {"grid": cv2.resize(grid, (w, h), interpolation=cv2.INTER_NEAREST)}

        def apply(self, img: np.ndarray, grid: np.ndarray = None, **params: Any) -> np.ndarray:
            out = img.copy()
            out[grid == 255] = 255
            out[grid == 0] = 0
            return out

        def get_transform_init_args_names(self) -> Tuple[str, ...]:
            return ("amount", "size_px")

    return CoarseSaltAndPepper


def build_augmenter(strength: str = "default", seed: int = 0):
    """An albumentations Compose for HxWx3 uint8 RGB, or None for ``strength == "none"``.

    Ranges are the imgaug ones of the thesis (ChangeColorTemperature 1000-11000 K is narrowed to the
    3000-10000 K that PlanckianJitter's blackbody mode covers without colour casts no camera produces;
    Multiply 0.7-1.3; Add +-0.15; contrast +-0.3; blur sigma <= 1.2; noise std <= 5% of full scale).
    """
    if strength not in STRENGTHS:
        raise UserError("unknown augmentation %r: use one of %s" % (strength, ", ".join(STRENGTHS)))
    if strength == "none":
        return None
    import albumentations as A

    k = 0.5 if strength == "light" else 1.0
    coarse_sp = _coarse_salt_and_pepper_cls()
    transforms = [
        A.PlanckianJitter(mode="blackbody", temperature_limit=(3000, 10000), p=0.5 * k),
        A.MultiplicativeNoise(multiplier=(1 - 0.3 * k, 1 + 0.3 * k), per_channel=False, elementwise=False, p=0.5),
        A.RandomBrightnessContrast(brightness_limit=0.15 * k, contrast_limit=0.0, p=0.5),
        A.RandomBrightnessContrast(brightness_limit=0.0, contrast_limit=0.3 * k, p=0.3),
        A.GaussianBlur(blur_limit=(3, 5), sigma_limit=(0.2, 1.2), p=0.2 * k),
        A.GaussNoise(std_range=(0.01, 0.05 * k), p=0.2 * k),
        coarse_sp(amount=(0.005, 0.03 * k), size_px=(2, 6), p=0.15 * k),
        A.CoarseDropout(num_holes_range=(1, 4), hole_height_range=(0.05, 0.25), hole_width_range=(0.05, 0.2),
                        fill=0, p=0.2 * k),
    ]
    if strength == "thesis":
        # drop_length scales with the 88-row input (imgaug's Rain drops are a few pixels long at this size).
        transforms.append(A.RandomRain(slant_range=(-10, 10), drop_length=8, drop_width=1, drop_color=(200, 200, 200),
                                       blur_value=3, brightness_coefficient=0.8, rain_type="default", p=RAIN_P))
    return A.Compose(transforms, seed=seed)


def augment(augmenter, image_rgb_u8: np.ndarray) -> np.ndarray:
    """Apply ``augmenter`` (or nothing when None) to one HxWx3 uint8 image; returns uint8 of the same shape."""
    if augmenter is None:
        return image_rgb_u8
    out = augmenter(image=image_rgb_u8)["image"]
    return np.ascontiguousarray(out, dtype=np.uint8)
