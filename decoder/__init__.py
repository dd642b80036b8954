"""The agent of the closed loop: the paper's Q-KTD and the other decoders, behind one interface.

``QKTD`` implements eqs. (1)-(3) of the paper with the Gaussian kernel and adaptive kernel size of its
Section IV, plus QKLMS quantization to bound the dictionary in long sessions. ``LinearQ`` (linear Q-learning),
``MLPQ`` (Q-learning with an MLP value function, after DiGiovanna et al. 2009) and ``SupervisedLDA`` (LDA refit
from the true target: a reference, not a reinforcement learner) implement the same ``Decoder`` interface
(``decoder.base``); ``make_decoder(name, n_actions=..., **params)`` builds any of them by name. Each declares its
hyperparameters once (``decoder.specs``, torch-free); ``register_decoder`` adds a decoder to the registry.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from decoder.names import DECODER_NAMES, DEFAULT_DECODER, register_decoder

if TYPE_CHECKING:
    from decoder.base import Decoder
    from decoder.linear import LinearQ
    from decoder.mlp import MLPQ
    from decoder.qktd import QKTD
    from decoder.registry import DECODERS, decoder_class, decoder_params, load_decoder, make_decoder
    from decoder.supervised import SupervisedLDA

# The decoders import torch (about a second): loaded on first use (PEP 562), so that the names above and
# ``decoder.names`` cost nothing to a caller that only needs them (the command line's parser).
_LAZY = {
    "Decoder": "decoder.base",
    "LinearQ": "decoder.linear",
    "MLPQ": "decoder.mlp",
    "QKTD": "decoder.qktd",
    "SupervisedLDA": "decoder.supervised",
    "DECODERS": "decoder.registry",
    "decoder_class": "decoder.registry",
    "decoder_params": "decoder.registry",
    "load_decoder": "decoder.registry",
    "make_decoder": "decoder.registry",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'decoder' has no attribute {name!r}")


__all__ = [
    "DECODERS",
    "DECODER_NAMES",
    "DEFAULT_DECODER",
    "MLPQ",
    "QKTD",
    "Decoder",
    "LinearQ",
    "SupervisedLDA",
    "decoder_class",
    "decoder_params",
    "load_decoder",
    "make_decoder",
    "register_decoder",
]
