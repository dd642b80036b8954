"""The decoders by name: ``make_decoder("mlp", n_actions=2, hidden_sizes=(32,))``, and their checkpoints.

Names: "qktd" (the paper's Q-KTD, ``decoder.qktd``), "linear" (``decoder.linear``), "mlp" (``decoder.mlp``),
"supervised" (``decoder.supervised``: learns from the true target, not a reinforcement learner), and any decoder
registered with ``decoder.names.register_decoder``. Which parameters a decoder has is its declaration's
(``decoder.specs``), read without torch from ``decoder.names``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from os import PathLike
from typing import Any

import torch

from decoder.base import Decoder, read_checkpoint
from decoder.names import DEFAULT_DECODER, decoder_names, decoder_spec, load_decoder_class

__all__ = ["DECODERS", "DEFAULT_DECODER", "decoder_class", "decoder_params", "load_decoder", "make_decoder"]


class _Classes(Mapping[str, type[Decoder]]):
    """Registry name -> class, over the registry as it is now (the built-in decoders first)."""

    def __getitem__(self, name: str) -> type[Decoder]:
        if name not in decoder_names():
            raise KeyError(name)
        return load_decoder_class(name)

    def __iter__(self) -> Iterator[str]:
        return iter(decoder_names())

    def __len__(self) -> int:
        return len(decoder_names())


DECODERS: Mapping[str, type[Decoder]] = _Classes()
"""Registry name -> class, in the order of ``decoder.names.decoder_names()``."""


def decoder_class(name: str) -> type[Decoder]:
    """The class of decoder ``name``; an unknown name is a one-line ValueError."""
    return load_decoder_class(name)


def decoder_params(name: str) -> tuple[str, ...]:
    """The keyword parameters of decoder ``name``'s constructor, besides n_actions (its declaration's)."""
    return decoder_spec(name).names


def make_decoder(name: str, *, n_actions: int, **params: Any) -> Decoder:
    """A new decoder ``name`` with ``params``; an unknown name or parameter is a one-line ValueError."""
    cls = decoder_class(name)
    accepted = decoder_params(name)
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise ValueError(
            f"the {name} decoder has no parameter {', '.join(unknown)}; its parameters: {', '.join(accepted)}"
        )
    if isinstance(params.get("dtype"), str):
        params["dtype"] = getattr(torch, params["dtype"])
    return cls(n_actions=n_actions, **params)


def load_decoder(path: str | PathLike[str], *, device: str | None = None) -> Decoder:
    """Any decoder's checkpoint (a Q-KTD checkpoint has no decoder name: it is read as Q-KTD)."""
    state = read_checkpoint(path)
    name = state.get("decoder", DEFAULT_DECODER) if isinstance(state, dict) else None
    if name not in decoder_names():
        raise ValueError(f"checkpoint {path} is of an unknown decoder {name!r}")
    return decoder_class(name).load(path, device=device)
