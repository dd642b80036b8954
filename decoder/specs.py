"""The built-in decoders' declarations (``decoder.params``): each decoder's hyperparameters, label and description.

Importable without torch: the command line's parser and the study spec read them here; each decoder's module
reads its own (``QKTD.hyperparameters = QKTD_SPEC.params``) and checks its constructor's values with it. The bounds
are what a user may ask for; the step size's 2 is where a Gaussian-kernel TD update (kappa(x, x) = 1) and the
linear decoder's normalized step diverge (``checks.STEP_SIZE_MAX``).
"""

from __future__ import annotations

from checks import STEP_SIZE_MAX
from decoder.params import CHOICE, INT, KERNEL_SIZE, LAYER_SIZES, REAL, TEXT, DecoderSpec, Param

__all__ = [
    "ACTIVATIONS",
    "BUILTIN_SPECS",
    "KERNEL_SIZE_RULES",
    "LINEAR_SPEC",
    "MLP_SPEC",
    "QKTD_NORMALIZATIONS",
    "QKTD_SPEC",
    "SUPERVISED_SPEC",
    "TIE_BREAKING",
    "Z_NORMALIZATIONS",
]

KERNEL_SIZE_RULES = ("paper", "lab")
"""Q-KTD's rules of the adaptive kernel size (``decoder.qktd``'s module docstring)."""
TIE_BREAKING = ("lowest", "random")
"""Q-KTD: how the greedy action is chosen among equal maxima of Q."""
QKTD_NORMALIZATIONS = ("none", "minmax")
"""Q-KTD's input normalizations: none (the paper) or per-state min-max to [-1, 1] (the lab's code)."""
Z_NORMALIZATIONS = ("none", "zscore")
"""Input normalizations of the decoders with running statistics (``linear``, ``mlp``): the raw state, or the state
z-scored per unit by the running mean and standard deviation of the states learned from before it (their default)."""
ACTIVATIONS = ("tanh", "relu")
"""The MLP decoder's hidden activations."""
DTYPES = ("float64", "float32")
"""The torch dtypes of the decoders that compute in torch, by name."""


def _step_size(default: float, why: str) -> Param:
    return Param(
        "step_size",
        REAL,
        default,
        "eta, the step size, in (0, 2)",
        low=0.0,
        low_open=True,
        limit=STEP_SIZE_MAX,
        limit_why=why,
    )


def _unit(name: str, default: float, help: str) -> Param:
    return Param(name, REAL, default, help, low=0.0, high=1.0)


def _seed(help: str) -> Param:
    return Param("seed", INT, None, help, low=0, flag=False)


_DISCOUNT = _unit("discount", 1.0, "gamma in [0, 1], the discount")
_TRACE_DECAY = _unit("trace_decay", 0.0, "lambda in [0, 1], the eligibility trace decay")
_EPSILON = _unit("epsilon", 0.0, "exploration rate in [0, 1]; 0 = greedy")
_DTYPE = Param("dtype", CHOICE, "float64", "torch dtype of the computations", choices=DTYPES, flag=False)
_DEVICE = Param("device", TEXT, "cpu", "torch device (cpu, or cuda where one is present)", flag=False)
_Z_NORMALIZATION = Param(
    "normalization", CHOICE, "zscore", "input: zscore (running z-score per unit) or none", choices=Z_NORMALIZATIONS
)

QKTD_SPEC = DecoderSpec(
    name="qktd",
    label="Q-KTD",
    description="Q-learning via KTD(lambda) with a Gaussian kernel",
    target="decoder.qktd:QKTD",
    params=(
        _step_size(0.5, "larger steps make Q grow without bound"),
        _DISCOUNT,
        _TRACE_DECAY,
        Param("kernel_size", KERNEL_SIZE, "adaptive", "h > 0, or 'adaptive' (the paper's rule)"),
        Param("quantization", REAL, 0.0, "QKLMS merge distance in Hz; 0 = off", low=0.0),
        _EPSILON,
        _seed("seed of the exploration generator"),
        _DTYPE,
        _DEVICE,
        Param(
            "kernel_size_rule",
            CHOICE,
            "paper",
            "adaptive kernel size: paper or lab (factor x RMS distance from the state to the dictionary)",
            choices=KERNEL_SIZE_RULES,
        ),
        Param("kernel_size_factor", REAL, 0.3, "factor of the lab rule", low=0.0, low_open=True),
        Param("tie_breaking", CHOICE, "lowest", "greedy ties: lowest or random", choices=TIE_BREAKING),
        Param(
            "epsilon_decay",
            REAL,
            1.0,
            "factor in (0, 1] applied to epsilon at each decay (1 = none)",
            low=0.0,
            high=1.0,
            low_open=True,
        ),
        Param("epsilon_decay_every", INT, 0, "decay epsilon after every N trials learned (0 = only per epoch)", low=0),
        Param(
            "normalization",
            CHOICE,
            "none",
            "input: none (the paper) or minmax (each trial's state to [-1, 1], the lab's code)",
            choices=QKTD_NORMALIZATIONS,
        ),
    ),
)

LINEAR_SPEC = DecoderSpec(
    name="linear",
    label="linear Q",
    description="Q-learning with a linear value function per action",
    target="decoder.linear:LinearQ",
    params=(
        _step_size(0.5, "the normalized step diverges at 2"),
        _DISCOUNT,
        _TRACE_DECAY,
        _Z_NORMALIZATION,
        _EPSILON,
        _seed("seed of the exploration generator"),
    ),
)

MLP_SPEC = DecoderSpec(
    name="mlp",
    label="MLP Q",
    description="Q-learning with an MLP value function (DiGiovanna et al. 2009)",
    target="decoder.mlp:MLPQ",
    params=(
        Param("hidden_sizes", LAYER_SIZES, (16,), "units per hidden layer, e.g. 16 or 32x16"),
        Param("activation", CHOICE, "tanh", "hidden activation: tanh or relu", choices=ACTIVATIONS),
        _step_size(0.05, "larger steps make Q grow without bound"),
        _DISCOUNT,
        _TRACE_DECAY,
        _Z_NORMALIZATION,
        _EPSILON,
        Param("replay_size", INT, 0, "experience replay buffer (extension; 0 = off)", low=0),
        Param("replay_batch", INT, 4, "replayed transitions per step when replay_size > 0", low=1),
        _seed("seed of the initial weights and of every draw"),
        _DTYPE,
        _DEVICE,
    ),
)

SUPERVISED_SPEC = DecoderSpec(
    name="supervised",
    label="supervised LDA (not RL)",
    description="supervised LDA refit from the true targets, NOT a reinforcement learner (the data's bound)",
    target="decoder.supervised:SupervisedLDA",
    params=(
        Param("shrinkage", REAL, 0.1, "LDA covariance shrinkage in [0, 1]", low=0.0, high=1.0),
        _seed("kept for the interface: the decoder draws nothing"),
    ),
)

BUILTIN_SPECS = (QKTD_SPEC, LINEAR_SPEC, MLP_SPEC, SUPERVISED_SPEC)
"""The built-in decoders, in the registry's order (the paper's Q-KTD first: the default)."""
