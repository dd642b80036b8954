"""The command line's decoder flags, generated from the decoders' declarations (``decoder.specs``, ``Param``).

One flag per declared hyperparameter over the registered decoders (``--step-size`` for ``step_size``), each
parsed by the declarations' one grammar (``decoder.params``), and ``--decoder`` with the registered names. A flag
takes what any decoder declaring it takes; once ``--decoder`` is known, ``decoder_overrides`` checks each flag
given against that decoder's own declaration and refuses, in one line, a flag the decoder does not declare.

Importing this module and building the flags load no torch (``rlbmi --help`` answers at once): the declarations
and the registry (``decoder.names``) are plain Python.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from app.cli.errors import UsageError
from decoder.names import DEFAULT_DECODER, declared_flags, decoder_names, decoder_spec
from decoder.params import CHOICE, Param, format_param_value, parse_declared

__all__ = ["add_decoder_args", "check_inert_flags", "decoder_flags", "decoder_overrides"]


def decoder_flags() -> dict[str, str]:
    """Decoder parameter -> its flag (``step_size`` -> ``--step-size``), over the registered decoders."""
    return {name: declarations[0][1].flag_name for name, declarations in declared_flags().items()}


def _flag_type(name: str, params: Sequence[Param]) -> Callable[[str], Any]:
    """A flag's argparse type: the value as a decoder declaring it takes it (``parse_declared``); argparse puts
    ``argument --flag:`` in front of the problem."""

    def parse(text: str) -> Any:
        try:
            return parse_declared(params, text)
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    parse.__name__ = name
    return parse


def _flag_help(declarations: Sequence[tuple[str, Param]]) -> str:
    """The declarations' help, the decoders that take the flag (when not all do) and their defaults."""
    helps: dict[str, list[str]] = {}
    for decoder, param in declarations:
        helps.setdefault(param.help, []).append(decoder)
    names = [decoder for decoder, _ in declarations]
    if len(helps) == 1:
        text = next(iter(helps))
        text = text if len(names) == len(decoder_names()) else f"{', '.join(names)}: {text}"
    else:
        text = "; ".join(f"{', '.join(who)}: {help}" for help, who in helps.items())
    defaults = {decoder: param.describe_default() for decoder, param in declarations}
    if len(set(defaults.values())) == 1:
        text += f" (decoder default {next(iter(defaults.values()))})"
    else:
        text += " (decoder default " + ", ".join(f"{decoder} {value}" for decoder, value in defaults.items()) + ")"
    return text.replace("%", "%%")


def _decoder_help() -> str:
    described = [
        f"{name} ({decoder_spec(name).description}{'; the default' if name == DEFAULT_DECODER else ''})"
        for name in decoder_names()
    ]
    return ", ".join(described).replace("%", "%%")


def add_decoder_args(parser: argparse.ArgumentParser) -> None:
    """Decoder flags, named as the decoders' hyperparameters; unset ones take the scenario's values."""
    group = parser.add_argument_group("decoder; unset flags take the scenario's values (the paper's Q-KTD settings)")
    group.add_argument("--decoder", choices=decoder_names(), help=_decoder_help())
    for name, declarations in declared_flags().items():
        params = [param for _, param in declarations]
        flag, help = params[0].flag_name, _flag_help(declarations)
        if all(param.kind == CHOICE for param in params):
            choices = tuple(dict.fromkeys(choice for param in params for choice in param.choices))
            group.add_argument(flag, choices=choices, help=help)
        else:
            group.add_argument(flag, type=_flag_type(name, params), metavar=name.upper(), help=help)


def decoder_overrides(args: argparse.Namespace) -> dict[str, object]:
    """The decoder flags given (and ``--decoder``), checked against the declaration of the decoder they apply to:
    a flag it does not declare, or a value it does not take, is a one-line ``UsageError``."""
    from app.experiment.scenarios import DECODER_NAME  # the presets import sim: only when a command runs

    flags = decoder_flags()
    given = {key: getattr(args, key) for key in flags if getattr(args, key, None) is not None}
    name = getattr(args, "decoder", None)
    decoder = name or DEFAULT_DECODER
    spec = decoder_spec(decoder)
    wrong = [flags[key] for key in given if key not in spec.names]
    if wrong:
        raise UsageError(f"{', '.join(wrong)} does not apply to the {decoder} decoder")
    for key, value in given.items():  # the flag took any decoder's values: this decoder's own (e.g. --normalization)
        try:
            given[key] = spec.param(key).parse(value)
        except ValueError as error:
            raise UsageError(f"{flags[key]} {format_param_value(value)}: {error} for the {decoder} decoder") from None
    return {DECODER_NAME: name, **given} if name is not None else given


def check_inert_flags(
    given: Mapping[str, object], settings: Mapping[str, object], *, epsilon_decay_epochs: int | None = None
) -> None:
    """Refuse a decoder flag that the run's other settings make do nothing (it would be silently ignored); the lab
    rule with a fixed kernel size is refused by Q-KTD itself.

    ``given``: the flags given (``decoder_overrides``); ``settings``: the decoder settings the run ends up with (the
    scenario's or protocol's, merged with the flags by ``app.experiment.scenarios.merge_decoder_settings``);
    ``epsilon_decay_epochs``: ``--epsilon-decay-epochs``."""
    from app.experiment.scenarios import inert_settings  # the presets import sim: only when a command runs

    flags = decoder_flags()
    extra = ["--epsilon-decay-epochs"] if epsilon_decay_epochs else []
    problems = inert_settings(given, settings, spell=lambda key: flags.get(key, key), extra_decays=extra)
    if problems:
        raise UsageError("; ".join(problems))
