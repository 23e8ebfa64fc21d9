"""Background and alpha, in one place: what a dataset's transparent pixels mean, the targets a
method trains against, and the colour renders are composited over.

- "white" / "black": RGBA images are composited over that colour, for training targets, renders
  and scoring alike (Blender data: white);
- "random": the alpha is the truth and no colour is implied: training composites targets and
  renders over a fresh random colour per ray (so the model must learn the alpha), renders and
  scoring use black;
- "none": the images are opaque (no alpha channel, or one that is ignored): targets are the RGB
  as stored; the model learns the background itself, and leftover transmittance renders black.

A method may also randomise the background of RGBA data in training whatever the rule
(Instant-NGP does: `randomize=True`); scoring always follows the scene's rule.
"""

from __future__ import annotations

import numpy as np
import torch

BACKGROUNDS = ("white", "black", "random", "none")


def default_background(images: list[np.ndarray]) -> str:
    """"black" when any image carries alpha (no colour convention known), else "none"."""
    return "black" if any(img.shape[-1] == 4 for img in images) else "none"


def render_color(background: str) -> tuple[float, float, float]:
    """The colour renders and scored images are composited over."""
    return (1.0, 1.0, 1.0) if background == "white" else (0.0, 0.0, 0.0)


def composite_over(rgba: torch.Tensor, color: torch.Tensor, use_alpha: bool = True) -> torch.Tensor:
    """RGB of straight-alpha `rgba` (..., 4) over `color` ((3,) or (..., 3)): rgb a + color (1 - a);
    without `use_alpha` (background "none") the stored RGB."""
    if not use_alpha:
        return rgba[..., :3]
    alpha = rgba[..., 3:4]
    return rgba[..., :3] * alpha + color * (1.0 - alpha)


def composite_image(image: np.ndarray, background: str) -> np.ndarray:
    """A uint8 (H, W, 3|4) image as float32 RGB in [0, 1] under the scene's background rule."""
    img = image.astype(np.float32) / 255.0
    if img.shape[-1] != 4:
        return img
    if background == "none":
        return np.ascontiguousarray(img[..., :3])
    rgba = torch.from_numpy(img)
    return composite_over(rgba, torch.tensor(render_color(background))).numpy()


def training_colors(background: str, n: int, generator: torch.Generator, randomize: bool = False,
                    device: torch.device | str = "cpu") -> torch.Tensor:
    """Background colour per training ray (n, 3): random for "random" (or when the method
    `randomize`s RGBA data), else the render colour. The random draw uses `generator` only when
    it happens, so runs on opaque data keep their random stream."""
    if background == "random" or (randomize and background in ("white", "black")):
        return torch.rand(n, 3, generator=generator).to(device)
    return torch.tensor(render_color(background), device=device).expand(n, 3)


def training_targets(rgba: torch.Tensor, background: str, colors: torch.Tensor) -> torch.Tensor:
    """What a method trains its render (composited over `colors`) against: the pixels under the
    same rule."""
    return composite_over(rgba, colors, use_alpha=background != "none")
