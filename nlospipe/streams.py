"""Independent, reproducible random streams of the simulator.

Every random draw comes from ``numpy.random.default_rng([seed, stream, *index])`` with a
distinct ``stream`` number per purpose, so no two purposes ever share a stream (the noise
of frequency 3 is independent of the surface jitter) and any part can be re-drawn alone
(a resumed capture re-draws exactly the frequencies it lacks).
"""

from __future__ import annotations

import numpy as np

CAPTURE_NOISE = 1       # index: frequency
CALIBRATION_NOISE = 2   # index: delay
SURFACE_SAMPLES = 3
HEIGHT_FIELD = 4
TRUTH_SAMPLES = 5
CALIBRATION_DARK = 6  # the laser-off reading of the calibration sweep


def stream(seed: int, purpose: int, *index: int) -> np.random.Generator:
    """The generator for ``purpose`` (one of the constants above) and ``index``."""
    return np.random.default_rng([int(seed), purpose, *(int(i) for i in index)])
