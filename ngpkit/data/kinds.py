"""What kind of scene a capture is, from its cameras (not from its file format).

- "forward-facing": the viewing axes nearly agree (their spread, `axes_disagreement`, is below
  `ngpkit.cameras.poses.PARALLEL_AXES`, about 14 degrees): an LLFF-style capture;
- "object": the cameras surround a subject shown on a known background: the images carry alpha
  (or the reader knows, as for Blender renders);
- "unbounded": the cameras surround a subject in real surroundings (opaque images: a 360 capture,
  an object on a table).

poses_bounds.npy holds both forward-facing captures (LLFF) and 360 ones (mip-NeRF 360, DTU), so
readers leave the kind to `detect_kind` unless their format fixes it.
"""

from __future__ import annotations

import numpy as np

from ngpkit.cameras.poses import PARALLEL_AXES, axes_disagreement


def detect_kind(c2w: np.ndarray, has_alpha: bool) -> str:
    """The scene kind of cameras c2w (N, 4, 4) whose images do or do not carry alpha."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if len(c2w) >= 2 and axes_disagreement(c2w) < PARALLEL_AXES:
        return "forward-facing"
    return "object" if has_alpha else "unbounded"
