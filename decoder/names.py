"""The decoders' registry names and the choices of their settings, importable without torch: the decoders, the
command line's parser and the study spec read them here, one list each."""

from __future__ import annotations

DECODER_NAMES = ("qktd", "linear", "mlp", "supervised")
"""Every decoder ``decoder.make_decoder`` builds: the paper's Q-KTD, linear Q, MLP Q, supervised LDA (not RL)."""
DEFAULT_DECODER = "qktd"
"""The paper's decoder, the default everywhere."""

KERNEL_SIZE_RULES = ("paper", "lab")
"""Q-KTD's rules of the adaptive kernel size (``decoder.qktd``'s module docstring)."""
TIE_BREAKING = ("lowest", "random")
"""Q-KTD: how the greedy action is chosen among equal maxima of Q."""
QKTD_NORMALIZATIONS = ("none", "minmax")
"""Q-KTD's input normalizations: none (the paper) or per-state min-max to [-1, 1] (the lab's code)."""
Z_NORMALIZATIONS = ("none", "zscore")
"""Input normalizations of the decoders with running statistics (``linear``, ``mlp``): the raw state, or the state
z-scored per unit by the running mean and standard deviation of the states learned from before it (their default)."""
NORMALIZATIONS = ("none", "minmax", "zscore")
"""Every decoder's normalizations together (the ``--normalization`` flag; which decoder takes which: above)."""
ACTIVATIONS = ("tanh", "relu")
"""The MLP decoder's hidden activations."""
