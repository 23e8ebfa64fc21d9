"""The run's random streams, seeded once: torch's, numpy's and Python's global generators and the
shared training generator the loop hands to every step (`RunRandom`).

A run is seeded where its session starts (`ngpkit.runs.start_session`, or the Trainer when it is
given no `RunRandom`). The task's initial weights are drawn inside `initial_weights()`, which puts
the streams back as they were seeded when it ends: training draws the same numbers however many
the build took, and a saved state (`state()`, plain tensors and numbers only, so a checkpoint loads
with weights_only=True) restores every stream for an exact resume.
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator

import numpy as np
import torch


def rng_state(generator: torch.Generator) -> dict:
    """Every random state the loop depends on, as tensors, numbers, lists and dicts only: numpy's
    MT19937 keys as an int64 tensor, Python's state as a list."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": int(version), "state": [int(v) for v in internal],
                   "gauss_next": None if gauss_next is None else float(gauss_next)},
    }


def set_rng_state(generator: torch.Generator, state: dict) -> None:
    """Restore what `rng_state` saved."""
    torch.set_rng_state(state["torch"])
    generator.set_state(state["generator"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))


class RunRandom:
    """The random streams of one session, seeded from `seed` on construction."""

    def __init__(self, seed: int):
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)  # the loop's shared stream (global batches)
        torch.manual_seed(self.seed)  # torch's global stream (and CUDA's): occupancy-grid updates draw from it
        np.random.seed(self.seed)
        random.seed(self.seed)

    @contextlib.contextmanager
    def initial_weights(self) -> Iterator[None]:
        """Build the task's initial weights in the block: they are drawn from the seeded streams,
        which are as seeded again once it ends."""
        state = self.state()
        try:
            yield
        finally:
            set_rng_state(self.generator, state)
            if torch.cuda.is_initialized():  # the GPUs' streams, which the state above leaves out
                torch.cuda.manual_seed_all(self.seed)

    def state(self) -> dict:
        return rng_state(self.generator)

    def load_state(self, state: dict) -> None:
        set_rng_state(self.generator, state)
