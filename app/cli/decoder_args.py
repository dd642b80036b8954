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
from decoder.params import CHOICE, Param, parse_declared

__all__ = ["add_decoder_args", "check_inert_flags", "decoder_flags", "decoder_overrides", "flag_spelling"]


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


def flag_spelling(key: str) -> str:
    """A setting as the command line spells it: its flag (``step_size`` -> ``--step-size``)."""
    return decoder_flags().get(key) or "--" + key.replace("_", "-")


def decoder_overrides(args: argparse.Namespace) -> dict[str, object]:
    """The decoder flags given (and ``--decoder``), checked against the declaration of the decoder they apply to
    (``app.runs.requests.decoder_settings``, as the Python API checks its arguments): a flag it does not declare,
    or a value it does not take, is a one-line ``UsageError``."""
    from app.runs.requests import decoder_settings

    flags = decoder_flags()
    given = {key: getattr(args, key) for key in flags if getattr(args, key, None) is not None}
    try:
        return decoder_settings(given, decoder=getattr(args, "decoder", None), spell=flag_spelling)
    except ValueError as error:
        raise UsageError(str(error)) from None


def check_inert_flags(
    given: Mapping[str, object], settings: Mapping[str, object], *, epsilon_decay_epochs: int | None = None
) -> None:
    """Refuse a decoder flag that the run's other settings make do nothing (it would be silently ignored); the lab
    rule with a fixed kernel size is refused by Q-KTD itself (``app.runs.requests.check_inert_settings``).

    ``given``: the flags given (``decoder_overrides``); ``settings``: the decoder settings the run ends up with (the
    scenario's or protocol's, merged with the flags by ``app.experiment.scenarios.merge_decoder_settings``);
    ``epsilon_decay_epochs``: ``--epsilon-decay-epochs``."""
    from app.runs.requests import check_inert_settings

    try:
        check_inert_settings(
            given,
            settings,
            spell=flag_spelling,
            epsilon_decay_epochs=epsilon_decay_epochs,
            decay_name="--epsilon-decay-epochs",
        )
    except ValueError as error:
        raise UsageError(str(error)) from None
