"""Independent random streams of one session seed (numpy only: a headless plan or a reader can use it)."""

from __future__ import annotations

import numpy as np

__all__ = ["RECORDING_STREAM", "derived_seed"]

RECORDING_STREAM = 99
"""The stream that names a session's recording (its recording id)."""


def derived_seed(seed: int, stream: int) -> int:
    """A seed for one stream of a session, independent of the others (numpy SeedSequence)."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0])
