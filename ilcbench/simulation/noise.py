"""Seeded disturbances, measurement noise and reset errors (Wang 2000 (36)-(37), Assumption 4').

Every draw comes from its own stream, ``SeedSequence(seed, spawn_key=(stream, trial))``, so a
spec and seed give the same numbers whatever else runs, in whatever order or process. With
``mode: fixed`` the trial index is 0 for every trial (the same draw each time).
"""

from __future__ import annotations

import numpy as np

STREAMS = {"disturbance": 0, "output": 1, "reset": 2, "rate": 3, "position": 4,
           "position_rate": 5, "position_acc": 6}


class NoiseGenerator:
    def __init__(self, noise_spec, seed: int):
        self.spec = noise_spec
        self.seed = int(seed)

    def draw(self, source: str, stream: str, trial: int | tuple, shape: tuple,
             bound: np.ndarray | None = None) -> np.ndarray:
        """A draw of ``source``'s noise (disturbance/output/reset) for ``trial``, bounded
        componentwise by the spec's bound (or ``bound``); 0.0 when the bound is 0 (adding it
        costs nothing). A probe experiment of a law (``trial = (i, p)``) has streams of its
        own, independent of every learning trial's."""
        src = getattr(self.spec, source)
        if not src.active:
            return 0.0
        bound = np.broadcast_to(np.asarray(src.bound if bound is None else bound, float),
                                shape[-1:])
        index = tuple(trial) if isinstance(trial, tuple) else (trial,)
        key = (STREAMS[stream], *(index if src.mode == "fresh" else (0,) * len(index)))
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=key))
        if src.distribution == "uniform":
            unit = rng.uniform(-1.0, 1.0, size=shape)
            return unit * bound
        return np.clip(rng.normal(0.0, 1.0, size=shape) * bound / 3.0, -bound, bound)
