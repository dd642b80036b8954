from app.analysis.attribution.reference import *  # noqa: F403
from app.analysis.attribution.reference import (  # noqa
    DENSE_MAX_UNITS,
    MIN_STATES_PER_TARGET,
    REFERENCE_WINDOW_TRIALS,
    TIME_CONSTANT_TRIALS,
    session_arrays,
    shrunk_precision,
)
from app.analysis.attribution.scoring import *  # noqa: F403
from app.analysis.attribution.verdict import *  # noqa: F403
