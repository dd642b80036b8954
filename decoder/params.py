"""A decoder's hyperparameters, declared once: their kinds, legal values, defaults and help (no torch here).

In the spirit of scikit-learn's ``_parameter_constraints``: each decoder declares its hyperparameters as a tuple
of ``Param`` (``decoder.specs``), and everything that reads a hyperparameter reads that table: the decoder's own
constructor checks, the command line's flags and their help (``app.cli.decoder_args``), the study's grid keys
(``app.study.spec``). One grammar per kind of value, whoever gives it:

- real: a number (text "0.5" from a flag or a grid, or a TOML / Python number);
- int: a whole number ("3" or 3);
- choice: one of the declared words;
- kernel size: a number > 0 or the word ``adaptive``;
- layer sizes: ``16`` or ``32x16`` as text (a comma would split a grid's values, ``--grid hidden_sizes=16,32x16``),
  16 or [32, 16] as TOML / Python values; canonically a tuple of ints;
- text: any string (a torch device name).

``Param.parse`` is what a user's value goes through: text or value in, canonical value out, or a ``ValueError``
whose one-line message names the problem only (the caller puts the flag or the grid key in front of it).
``Param.check`` is the constructor's: a Python value in (no text conversion), a ``ValueError`` naming the
parameter (``step_size must be > 0, got 0``).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from checks import int_problem, real_problem

__all__ = [
    "ADAPTIVE",
    "CHOICE",
    "INT",
    "KERNEL_SIZE",
    "KERNEL_SIZE_MIN",
    "KINDS",
    "LAYER_SIZES",
    "REAL",
    "TEXT",
    "DecoderSpec",
    "Param",
    "format_param_value",
    "parse_declared",
]

REAL, INT, CHOICE, KERNEL_SIZE, LAYER_SIZES, TEXT = "real", "int", "choice", "kernel size", "layer sizes", "text"
KINDS = (REAL, INT, CHOICE, KERNEL_SIZE, LAYER_SIZES, TEXT)
"""The kinds of value a hyperparameter may be (module docstring)."""

ADAPTIVE = "adaptive"
"""The kernel size that is not a number: the decoder forms it from the states (``decoder.qktd``)."""
KERNEL_SIZE_MIN = 1e-150
"""The smallest fixed kernel size: below about 1e-154, h * h underflows to 0 and 1 / (2 h^2) is undefined."""
LAYER_SIZES_FORM = "layer sizes such as 16 or 32x16"


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


@dataclass(frozen=True)
class Param:
    """One hyperparameter of a decoder: its name, kind, legal values, default and help."""

    name: str
    """The constructor's keyword, in the paper's words (``step_size``); the flag is ``--step-size``."""
    kind: str
    """One of ``KINDS``."""
    default: Any
    """The constructor's default (None: optional, e.g. ``seed``)."""
    help: str
    """One line for the flag's help, with the paper's symbol (``eta in (0, 2)``)."""
    low: float | None = None
    """Real / int: the lower bound (closed unless ``low_open``)."""
    high: float | None = None
    """Real / int: the upper bound (closed unless ``high_open``)."""
    low_open: bool = False
    high_open: bool = False
    limit: float | None = None
    """Real: values must lie below this (open), with the reason ``limit_why`` in the message: a bound beyond
    which the decoder diverges rather than one of the value's meaning (the step size's 2)."""
    limit_why: str = ""
    choices: tuple[str, ...] = ()
    """Choice: the legal words."""
    flag: bool = True
    """A command-line flag and a study grid key; False for what the run itself sets (``seed``, ``dtype``,
    ``device``)."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Param {self.name!r}: kind must be one of {KINDS}, got {self.kind!r}")
        if (self.kind == CHOICE) != bool(self.choices):
            raise ValueError(f"Param {self.name!r}: choices go with kind 'choice' (and it needs them)")

    @property
    def flag_name(self) -> str:
        """``--step-size`` for ``step_size``."""
        return "--" + self.name.replace("_", "-")

    # ------------------------------------------------------------------ reading
    def parse(self, value: Any) -> Any:
        """A user's value (a flag's or grid's text, a TOML or Python value) in canonical form; ``ValueError`` with
        the problem only, e.g. ``must be > 0, got 0`` (the caller names the flag or the key)."""
        if isinstance(value, str):
            value = self._from_text(value.strip())
        return self._checked(value)

    def check(self, value: Any) -> Any:
        """A constructor's value in canonical form; ``ValueError`` naming the parameter (no text conversion)."""
        try:
            return self._checked(value)
        except ValueError as error:
            problem = str(error)
            joined = f"{self.name} {problem}" if problem.startswith("must") else f"{self.name}: {problem}"
            raise ValueError(joined) from None

    def _from_text(self, text: str) -> Any:
        if self.kind == KERNEL_SIZE and text != ADAPTIVE:
            try:
                number = float(text)
            except ValueError:
                number = math.nan
            if not (math.isfinite(number) and number > 0):  # the text as typed in the message
                raise ValueError(f"must be a number > 0 or {ADAPTIVE!r}, got {text!r}")
            return number
        if self.kind == REAL:
            try:
                return float(text)
            except ValueError:
                raise ValueError(f"expected a number, got {text!r}") from None
        if self.kind == INT:
            try:
                return int(text)
            except ValueError:
                raise ValueError(f"expected a whole number, got {text!r}") from None
        if self.kind == LAYER_SIZES:
            parts = text.split("x")
            if not all(part.strip().isdigit() for part in parts):
                raise ValueError(f"expected {LAYER_SIZES_FORM}, got {text!r}")
            return [int(part) for part in parts]
        return text

    def _checked(self, value: Any) -> Any:
        if value is None and self.default is None:
            return None
        problem: str | None
        if self.kind == REAL:
            problem = self._real_problem(value)
            return _or_raise(problem, float(value) if problem is None else None)
        if self.kind == INT:
            bounds = {"low": self.low, "high": self.high, "low_open": self.low_open, "high_open": self.high_open}
            problem = int_problem(value, **bounds)
            return _or_raise(problem, int(value) if problem is None else None)
        if self.kind == CHOICE:
            problem = None if value in self.choices else f"must be one of {self.choices}, got {value!r}"
            return _or_raise(problem, value)
        if self.kind == KERNEL_SIZE:
            return _kernel_size(value)
        if self.kind == LAYER_SIZES:
            return _layer_sizes(value)
        return _or_raise(None if isinstance(value, str) else f"must be text, got {value!r}", value)

    def _real_problem(self, value: Any) -> str | None:
        bounds = {"low": self.low, "high": self.high, "low_open": self.low_open, "high_open": self.high_open}
        problem = real_problem(value, **bounds)
        if problem is None and self.limit is not None and float(value) >= self.limit:
            low = "" if self.low is None else f"{'(' if self.low_open else '['}{self.low:g}, "
            interval = f"in {low}{self.limit:g})" if low else f"< {self.limit:g}"
            problem = f"must be {interval}: {self.limit_why}, got {float(value):g}"
        return problem

    def describe_default(self) -> str:
        """The default as a flag would take it (``0.5``, ``adaptive``, ``16``, ``32x16``)."""
        return format_param_value(self.default)


def _or_raise(problem: str | None, value: Any) -> Any:
    if problem is not None:
        raise ValueError(problem)
    return value


def _kernel_size(value: Any) -> float | str:
    if value == ADAPTIVE:
        return ADAPTIVE
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"must be a number > 0 or {ADAPTIVE!r}, got {value!r}")
    if value < KERNEL_SIZE_MIN:
        raise ValueError(f"must be >= {KERNEL_SIZE_MIN:g} (its square underflows), got {value:g}")
    return float(value)


def _layer_sizes(value: Any) -> tuple[int, ...]:
    if _is_int(value):
        value = [value]
    if (
        isinstance(value, str)
        or not isinstance(value, Sequence)
        or not value
        or not all(_is_int(v) and v > 0 for v in value)
    ):
        raise ValueError(f"expected {LAYER_SIZES_FORM} (in TOML also [32, 16]), got {value!r}")
    return tuple(int(v) for v in value)


def parse_declared(params: Sequence[Param], value: Any) -> Any:
    """``value`` as the first of several declarations of one name (several decoders') takes it; when none does, a
    ``ValueError`` with the first one's problem (the command line's flags and the study's grid keys read a value so
    before the decoder is known; ``decoder_spec(name).param(key).parse`` checks it against that decoder's after)."""
    problems = []
    for param in params:
        try:
            return param.parse(value)
        except ValueError as error:
            problems.append(str(error))
    raise ValueError(problems[0] if problems else "no decoder declares this parameter")


def format_param_value(value: Any) -> str:
    """A value as the command line and the grid's labels write it: layer sizes as 32x16, numbers as Python."""
    if isinstance(value, tuple | list):
        return "x".join(str(v) for v in value)
    return repr(value) if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class DecoderSpec:
    """A decoder's declaration: its registry name, hyperparameters, the words outputs use, where its class is."""

    name: str
    """The registry's name (``qktd``), the ``--decoder`` choice and the grid's ``decoder`` value."""
    params: tuple[Param, ...]
    """Every keyword of the constructor but ``n_actions``, in its order."""
    label: str
    """What tables and summary lines call it (``Q-KTD``)."""
    description: str
    """What the recording's description says it is (``Q-learning via KTD(lambda) with a Gaussian kernel``)."""
    target: str = ""
    """``module:Class`` of a decoder imported on first use (the built-in ones: their modules import torch)."""

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        if len(set(names)) != len(names) or "n_actions" in names:
            raise ValueError(f"decoder {self.name!r}: its parameters must be distinct and not n_actions")

    @property
    def names(self) -> tuple[str, ...]:
        """The parameters' names, in the constructor's order."""
        return tuple(p.name for p in self.params)

    def param(self, name: str) -> Param:
        """The declaration of ``name``; ``KeyError`` if the decoder has none."""
        for param in self.params:
            if param.name == name:
                return param
        raise KeyError(name)

    def defaults(self) -> dict[str, Any]:
        """The constructor's defaults, by name."""
        return {p.name: p.default for p in self.params}
