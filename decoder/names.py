"""The decoders' registry, importable without torch: registry name -> declaration (``decoder.params.DecoderSpec``:
hyperparameters, label, description) and where the class is.

The built-in decoders (``decoder.specs``) are imported on first use (their modules import torch); a new decoder is
one call, ``register_decoder(name, cls, params=..., label=..., description=...)``, after which the command line
has its flags, a study its grid keys and ``decoder.make_decoder`` builds it. A study's runs happen in Ray worker
processes, which know only the built-in decoders: ``plugin_decoders()`` is what the study sends them with its
tasks, and ``install_plugins`` registers it there (``app.study.execute``, ``app.study.worker``).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from decoder.params import DecoderSpec, Param
from decoder.specs import (
    ACTIVATIONS,
    BUILTIN_SPECS,
    KERNEL_SIZE_RULES,
    QKTD_NORMALIZATIONS,
    TIE_BREAKING,
    Z_NORMALIZATIONS,
)

__all__ = [
    "ACTIVATIONS",
    "DECODER_NAMES",
    "DEFAULT_DECODER",
    "KERNEL_SIZE_RULES",
    "NORMALIZATIONS",
    "QKTD_NORMALIZATIONS",
    "TIE_BREAKING",
    "Z_NORMALIZATIONS",
    "declared_flags",
    "decoder_names",
    "decoder_spec",
    "install_plugins",
    "load_decoder_class",
    "plugin_decoders",
    "register_decoder",
    "unregister_decoder",
]

DECODER_NAMES = tuple(spec.name for spec in BUILTIN_SPECS)
"""The built-in decoders: the paper's Q-KTD, linear Q, MLP Q, supervised LDA (not RL); ``decoder_names()`` adds
the registered ones."""
DEFAULT_DECODER = "qktd"
"""The paper's decoder, the default everywhere."""
NORMALIZATIONS = tuple(dict.fromkeys((*QKTD_NORMALIZATIONS, *Z_NORMALIZATIONS)))
"""The built-in decoders' normalizations together (which decoder takes which: ``decoder.specs``)."""


@dataclass(frozen=True)
class _Entry:
    spec: DecoderSpec
    cls: type | None = None
    """A registered decoder's class; None: ``spec.target`` is imported on first use (the built-in ones)."""


_REGISTRY: dict[str, _Entry] = {spec.name: _Entry(spec) for spec in BUILTIN_SPECS}


def register_decoder(
    name: str,
    cls: type | str,
    *,
    params: Sequence[Param],
    label: str,
    description: str = "",
    replace: bool = False,
) -> DecoderSpec:
    """Register decoder ``cls`` (a ``decoder.base.Decoder`` class, or ``"module:Class"`` to import on first use)
    under ``name`` with its hyperparameters ``params`` (every constructor keyword but ``n_actions``).

    A built-in decoder cannot be replaced; another registered name only with ``replace=True``. Returns the
    declaration."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"a decoder's name must be a word like 'toy', got {name!r}")
    if name in DECODER_NAMES or (name in _REGISTRY and not replace):
        raise ValueError(f"a decoder {name!r} is already registered")
    target = cls if isinstance(cls, str) else f"{cls.__module__}:{cls.__qualname__}"
    spec = DecoderSpec(name, tuple(params), label, description or label, target)
    _REGISTRY[name] = _Entry(spec, None if isinstance(cls, str) else cls)
    return spec


def unregister_decoder(name: str) -> None:
    """Forget a registered decoder (not a built-in one)."""
    if name in DECODER_NAMES:
        raise ValueError(f"the built-in decoder {name!r} cannot be unregistered")
    _REGISTRY.pop(name, None)


def decoder_names() -> tuple[str, ...]:
    """Every registered decoder, the built-in ones first."""
    return tuple(_REGISTRY)


def decoder_spec(name: str) -> DecoderSpec:
    """The declaration of decoder ``name``; an unknown name is a one-line ValueError."""
    try:
        return _REGISTRY[name].spec
    except (KeyError, TypeError):
        raise ValueError(f"unknown decoder {name!r}; choose one of: {', '.join(_REGISTRY)}") from None


def load_decoder_class(name: str) -> type:
    """The class of decoder ``name`` (a built-in one's module is imported now: torch)."""
    entry = _REGISTRY.get(name) if isinstance(name, str) else None
    if entry is None:
        decoder_spec(name)  # raises the unknown name's message
    if entry.cls is not None:
        return entry.cls
    module, _, attribute = entry.spec.target.partition(":")
    return getattr(importlib.import_module(module), attribute)


def declared_flags() -> dict[str, list[tuple[str, Param]]]:
    """Parameter name -> [(decoder, its declaration)] over the registered decoders, for the parameters that are
    flags and grid keys (``Param.flag``), in the registry's order."""
    flags: dict[str, list[tuple[str, Param]]] = {}
    for name, entry in _REGISTRY.items():
        for param in entry.spec.params:
            if param.flag:
                flags.setdefault(param.name, []).append((name, param))
    return flags


def plugin_decoders() -> dict[str, tuple[Any, DecoderSpec]]:
    """The decoders registered beyond the built-in ones: name -> (class or ``module:Class``, declaration), what a
    process that has not registered them needs (``install_plugins``). Classes go by value where the receiving
    process cannot import their module (``app.study.execute`` arranges it for Ray's cloudpickle)."""
    return {
        name: (entry.cls if entry.cls is not None else entry.spec.target, entry.spec)
        for name, entry in _REGISTRY.items()
        if name not in DECODER_NAMES
    }


def install_plugins(plugins: Mapping[str, tuple[Any, DecoderSpec]] | None) -> None:
    """Register ``plugin_decoders()`` of another process here (a study's worker), replacing same-named ones."""
    for name, (cls, spec) in (plugins or {}).items():
        register_decoder(name, cls, params=spec.params, label=spec.label, description=spec.description, replace=True)
