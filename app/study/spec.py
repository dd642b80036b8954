"""A study: sources (scenarios, recordings) x a grid of settings x seeds, read from TOML or the command line.

    scenarios = ["paper-exp2", "lapses"]         # and/or recordings = ["data/session.nwb"]
    seeds = "0-99"                               # or a list of whole numbers
    [grid]                                       # any run/replay flag, by its name with underscores
    kernel_size = [1.0, 5.0, "adaptive"]
    step_size = [0.1, 0.5]

Everything is checked here, before anything runs: an unknown key, a bad value, an empty list or a grid key that
does not apply to a source is refused in one line naming the key (``SpecError``). A grid key is valid when it
is a setting of the run (``RUN_SETTINGS``: ``trials``, ``window_secs``) or one of the decoder settings of the
study's scenarios (``Scenario.decoder``, the ``rlbmi run`` flags); each condition's decoder is then built once
as a run builds it (``make_decoder``), which checks its settings together. A run is identified by its key
(source, condition, seed); the study's runs are the product sources x conditions x seeds, in that order.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.experiment.loop import make_decoder
from app.experiment.scenarios import (
    DECODER_NAME,
    PAPER_DECODER,
    SCENARIOS,
    Scenario,
    decoder_name,
    get_scenario,
    inert_settings,
)
from app.recordings import FORMATS
from checks import MAX_TRIALS
from decoder.names import declared_flags, decoder_names, decoder_spec
from decoder.params import Param, parse_declared

SCENARIO, RECORDING = "scenario", "recording"
"""``RunKey.source_kind``: a simulated scenario (closed loop) or a recorded session (replay)."""

DEFAULT_CONDITION = "default"
"""The condition of a study without a grid: the sources' own settings."""

SPEC_KEYS = ("scenarios", "recordings", "seeds", "grid")


class SpecError(ValueError):
    """A study spec that cannot run: one line naming the key."""


# ------------------------------------------------------------------ values
def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        try:
            value = float(value)  # the command line gives text
        except (TypeError, ValueError):
            raise SpecError(f"grid key {key!r}: expected a number, got {value!r}") from None
    value = float(value)
    if not math.isfinite(value):
        raise SpecError(f"grid key {key!r}: must be finite, got {value!r}")
    return value


def _positive(key: str, value: Any) -> float:
    number = _number(key, value)
    if number <= 0:
        raise SpecError(f"grid key {key!r}: must be > 0, got {value!r}")
    return number


def _whole(key: str, value: Any, *, low: int) -> int:
    """A whole number >= ``low`` (text from the command line accepted)."""
    if isinstance(value, str) and re.fullmatch(r"\+?\d+", value.strip()):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        bound = "> 0" if low == 1 else f">= {low}"
        raise SpecError(f"grid key {key!r}: must be a whole number {bound}, got {value!r}")
    return int(value)


def _whole_positive(key: str, value: Any) -> int:
    return _whole(key, value, low=1)


def _trial_count(key: str, value: Any) -> int:
    number = _whole_positive(key, value)
    if number > MAX_TRIALS:
        raise SpecError(f"grid key {key!r}: must be <= {MAX_TRIALS:,}, got {value!r}")
    return number


@dataclass(frozen=True)
class Setting:
    """A grid key: how its values are checked and which sources it applies to."""

    parse: Callable[[str, Any], Any]
    """Checks one value and returns it in canonical form (raises SpecError naming the key)."""
    applies_to: frozenset[str]
    """Source kinds it means something for (SCENARIO, RECORDING)."""
    decoder: bool
    """A decoder setting (goes into ``Scenario.decoder``) rather than a setting of the run."""
    summary: str
    """One line for the help text."""


BOTH = frozenset({SCENARIO, RECORDING})


def _declared(params: Sequence[Param]) -> Callable[[str, Any], Any]:
    """A decoder grid key's check: its declarations' (``decoder.params.parse_declared``), as its flag's."""

    def parse(key: str, value: Any) -> Any:
        try:
            return parse_declared(params, value)
        except ValueError as error:
            raise SpecError(f"grid key {key!r}: {error}") from None

    return parse


def _decoder_choice(key: str, value: Any) -> str:
    names = decoder_names()
    if value not in names:
        raise SpecError(f"grid key {key!r}: must be one of {', '.join(names)}, got {value!r}")
    return str(value)


def decoder_settings() -> dict[str, Setting]:
    """The decoder's grid keys: ``decoder`` and every hyperparameter the registered decoders declare as a flag
    (``decoder.specs``), their values checked as the ``rlbmi run`` / ``rlbmi replay`` flags check them; which
    decoder takes which, and each combination, by building the condition's decoder (``_check_decoders``)."""
    settings = {DECODER_NAME: Setting(_decoder_choice, BOTH, True, "the decoder: " + ", ".join(decoder_names()))}
    for name, declarations in declared_flags().items():
        params = [param for _, param in declarations]
        who = ", ".join(decoder for decoder, _ in declarations)
        settings[name] = Setting(_declared(params), BOTH, True, f"{who}: {params[0].help}")
    return settings


RUN_SETTINGS: dict[str, Setting] = {
    "trials": Setting(_trial_count, frozenset({SCENARIO}), False, "number of trials of a scenario"),
    "window_secs": Setting(_positive, frozenset({RECORDING}), False, "firing-rate window after the go cue (replay)"),
}
"""Settings of the run itself, beside the decoder's: ``--trials`` of ``rlbmi run``, ``--window-secs`` of replay."""


def known_settings(scenarios: Iterable[Scenario] = ()) -> dict[str, Setting]:
    """Every valid grid key: the run settings, the decoder flags and any other key of the scenarios' decoder
    settings (checked by building the decoder)."""
    keys: dict[str, Setting] = {**RUN_SETTINGS, **decoder_settings()}
    for scenario in scenarios:
        for name in scenario.decoder:
            keys.setdefault(name, Setting(lambda key, value: value, BOTH, True, "a decoder setting"))
    return keys


# ------------------------------------------------------------------ seeds
MAX_RUNS = 1_000_000
"""Most runs in one study (sources x conditions x seeds), refused before anything is written: a million runs
of a few seconds each is already days of work on a cluster, and the study's spec, tables and Ray's object store
grow with it (10^7 seeds took 3.7 GB before the first run). Split a larger study into several folders."""

MAX_SEED = 2**63 - 1
"""The largest seed: ``seed`` is a 64-bit integer column of the tables (and numpy's generators take it)."""

_RANGE = re.compile(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", re.ASCII)
_SEEDS_EXPECTED = "expected a range like '0-99' or a list of whole numbers"


def _seed(value: int) -> int:
    if value < 0:
        raise SpecError(f"seeds: must be >= 0, got {value}")
    if value > MAX_SEED:
        raise SpecError(f"seeds: must be < 2**63, got {value}")
    return value


def _seed_items(value: Any) -> Iterable[range]:
    """The seeds of ``value`` as ranges, each checked (bounds) before it is expanded."""
    if isinstance(value, str):
        for part in value.split(","):
            match = _RANGE.fullmatch(part)
            if match is None:
                raise SpecError(f"seeds: {_SEEDS_EXPECTED}, got {value!r}")
            low, high = _seed(int(match[1])), _seed(int(match[2] if match[2] is not None else match[1]))
            if high < low:
                raise SpecError(f"seeds: range {part.strip()!r} runs backwards")
            yield range(low, high + 1)
    elif isinstance(value, int) and not isinstance(value, bool):
        yield range(_seed(value), value + 1)
    elif isinstance(value, list):
        for item in value:
            if isinstance(item, bool) or not isinstance(item, int):
                raise SpecError(f"seeds: expected whole numbers, got {item!r}")
            yield range(_seed(item), item + 1)
    else:
        raise SpecError(f"seeds: {_SEEDS_EXPECTED}, got {value!r}")


def parse_seeds(value: Any, *, limit: int = MAX_RUNS) -> tuple[int, ...]:
    """ "0-99", "0-9,20,30-32", a whole number or a list of whole numbers -> the seeds, in order, distinct; each
    in [0, 2**63), at most ``limit`` of them (counted before a range is expanded), in time linear in their number."""
    seeds: list[int] = []
    seen: set[int] = set()
    for block in _seed_items(value):
        if len(seeds) + len(block) > limit:
            raise SpecError(f"seeds: more than {limit:,} seeds (a study has at most {MAX_RUNS:,} runs)")
        for seed in block:
            if seed in seen:
                raise SpecError(f"seeds: {seed} appears more than once")
            seen.add(seed)
            seeds.append(seed)
    if not seeds:
        raise SpecError("seeds: no seeds")
    return tuple(seeds)


# ------------------------------------------------------------------ runs
@dataclass(frozen=True)
class Condition:
    """One point of the grid: a value per grid key."""

    values: tuple[tuple[str, Any], ...]
    """(key, value) in the grid's key order."""

    @property
    def label(self) -> str:
        """``kernel_size=5.0 step_size=0.1`` (``default`` without a grid): the condition's name in every output."""
        if not self.values:
            return DEFAULT_CONDITION
        return " ".join(f"{key}={format_value(value)}" for key, value in self.values)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.values)


def format_value(value: Any) -> str:
    """A grid value as text: numbers as Python writes them (exact), layer sizes as 32x16, text as is."""
    if isinstance(value, tuple):
        return "x".join(str(v) for v in value)
    return repr(value) if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class RunKey:
    """What identifies a run: its source, its condition and its seed."""

    source: str
    """A scenario's name, or a recording's absolute path."""
    condition: str
    """The condition's label (``Condition.label``)."""
    seed: int

    def sort_key(self) -> tuple[str, str, int]:
        return (self.source, self.condition, self.seed)


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run (plain data, sent to Ray workers)."""

    key: RunKey
    source_kind: str
    """SCENARIO or RECORDING."""
    settings: tuple[tuple[str, Any], ...]
    """The condition's (key, value) pairs."""

    def decoder_settings(self) -> dict[str, Any]:
        """The condition's decoder settings (every grid key but the run settings)."""
        return {k: v for k, v in self.settings if k not in RUN_SETTINGS}

    def run_settings(self) -> dict[str, Any]:
        """The condition's run settings (``trials``, ``window_secs``)."""
        return {k: v for k, v in self.settings if k in RUN_SETTINGS}

    def scenario(self) -> Scenario:
        """The scenario of a SCENARIO run, with the condition's trials and decoder settings applied."""
        return get_scenario(self.key.source).with_overrides(
            n_trials=self.run_settings().get("trials"), decoder=self.decoder_settings()
        )


@dataclass(frozen=True)
class StudySpec:
    """A whole study, checked and resolved (the form written to ``DIR/study.toml``)."""

    scenarios: tuple[str, ...] = ()
    """Scenario presets (``rlbmi scenarios``)."""
    recordings: tuple[str, ...] = ()
    """Recorded sessions (NWB, NPZ, CSV), as absolute paths."""
    seeds: tuple[int, ...] = (0,)
    """Seeds of every source and condition."""
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    """(key, values) per grid key, in the spec's order; empty: one condition, the sources' own settings."""
    conditions: tuple[Condition, ...] = field(init=False, repr=False, compare=False)
    """The grid's product, first key slowest."""

    def __post_init__(self) -> None:
        if not self.scenarios and not self.recordings:
            raise SpecError("scenarios / recordings: a study needs at least one scenario or recording")
        if not self.seeds:
            raise SpecError("seeds: no seeds")
        n_runs = (
            (len(self.scenarios) + len(self.recordings)) * math.prod(len(v) for _, v in self.grid) * len(self.seeds)
        )
        if n_runs > MAX_RUNS:
            raise SpecError(
                f"the study has {n_runs:,} runs (sources x conditions x seeds), more than the {MAX_RUNS:,} a study "
                "may have: split it into several studies"
            )
        keys = [key for key, _ in self.grid]
        product = itertools.product(*(values for _, values in self.grid))
        object.__setattr__(
            self, "conditions", tuple(Condition(tuple(zip(keys, combo, strict=True))) for combo in product)
        )

    @property
    def grid_keys(self) -> tuple[str, ...]:
        return tuple(key for key, _ in self.grid)

    def sources(self) -> list[tuple[str, str]]:
        """(source, kind) in the spec's order."""
        return [(name, SCENARIO) for name in self.scenarios] + [(path, RECORDING) for path in self.recordings]

    def tasks(self) -> list[RunTask]:
        """Every run of the study: sources x conditions x seeds."""
        return [
            RunTask(RunKey(source, condition.label, seed), kind, condition.values)
            for source, kind in self.sources()
            for condition in self.conditions
            for seed in self.seeds
        ]

    @property
    def n_runs(self) -> int:
        return (len(self.scenarios) + len(self.recordings)) * len(self.conditions) * len(self.seeds)

    def to_toml(self) -> str:
        """The resolved spec as TOML (every seed listed, recordings as absolute paths)."""
        lines = [
            "# The resolved study spec (written by rlbmi study run; running it again resumes the study).",
            f"scenarios = {_toml(list(self.scenarios))}",
            f"recordings = {_toml(list(self.recordings))}",
            f"seeds = {_toml(list(self.seeds))}",
        ]
        if self.grid:
            lines += ["", "[grid]", *(f"{key} = {_toml(list(values))}" for key, values in self.grid)]
        return "\n".join(lines) + "\n"

    def as_dict(self) -> dict[str, Any]:
        return {
            "scenarios": list(self.scenarios),
            "recordings": list(self.recordings),
            "seeds": list(self.seeds),
            "grid": {key: list(values) for key, values in self.grid},
        }


def _toml(value: Any) -> str:
    # The spec holds text, whole numbers, finite floats and lists of them.
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    return json.dumps(value)


def toml_string(text: str) -> str:
    """``text`` as a TOML basic string: every character as itself but the quote, the backslash and the control
    characters TOML refuses raw, which are escaped (JSON's escapes would write a character beyond the BMP as a
    surrogate pair, which TOML refuses)."""
    return '"' + "".join(_TOML_ESCAPES.get(c) or (f"\\u{ord(c):04x}" if _toml_control(c) else c) for c in text) + '"'


_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\t": "\\t", "\r": "\\r"}


def _toml_control(char: str) -> bool:
    return ord(char) < 0x20 or ord(char) == 0x7F


# ------------------------------------------------------------------ parsing
def spec_from_mapping(data: Mapping[str, Any], *, base_dir: Path | None = None) -> StudySpec:
    """Check a spec's keys and values and resolve it; relative recording paths are taken from ``base_dir``."""
    unknown = [key for key in data if key not in SPEC_KEYS]
    if unknown:
        raise SpecError(f"unknown key {unknown[0]!r}; a study spec has: {', '.join(SPEC_KEYS)}")
    scenarios = _names(data.get("scenarios", []), "scenarios")
    for name in scenarios:
        if name not in SCENARIOS:
            raise SpecError(f"scenarios: unknown scenario {name!r}; choose from: {', '.join(SCENARIOS)}")
    recordings = tuple(_recording_path(p, base_dir) for p in _names(data.get("recordings", []), "recordings"))
    if not scenarios and not recordings:
        raise SpecError("scenarios / recordings: a study needs at least one scenario or recording")
    seeds = parse_seeds(data.get("seeds", [0]))
    grid_data = data.get("grid")
    if grid_data is None:
        grid_data = {}
    elif not isinstance(grid_data, Mapping):
        raise SpecError("grid: expected a table of key = [values]")
    elif not grid_data:
        raise SpecError("grid: the grid is empty; give at least one key = [values] or leave [grid] out")
    grid = _check_grid(grid_data, [get_scenario(name) for name in scenarios], has_recordings=bool(recordings))
    spec = StudySpec(scenarios=scenarios, recordings=recordings, seeds=seeds, grid=grid)
    _check_decoders(spec)
    return spec


def load_spec(path: Path) -> StudySpec:
    """Read a TOML spec file (see the module docstring)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(f"spec {path} does not exist") from None
    except OSError as error:
        raise SpecError(f"spec {path} cannot be read ({error.strerror})") from None
    except UnicodeDecodeError as error:
        raise SpecError(f"spec {path} is not UTF-8 text (byte {error.start}); a TOML spec is UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise SpecError(f"spec {path} is not valid TOML: {error}") from None
    return spec_from_mapping(data, base_dir=path.parent)


def parse_grid_arg(text: str) -> tuple[str, list[Any]]:
    """``--grid kernel_size=1,5,adaptive`` -> ("kernel_size", ["1", "5", "adaptive"]) (checked later)."""
    key, sep, values = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or not key:
        raise SpecError(f"--grid {text!r}: expected KEY=V1,V2,... (e.g. kernel_size=1,5,adaptive)")
    items = [v.strip() for v in values.split(",") if v.strip()]
    if not items:
        raise SpecError(f"grid key {key!r}: no values")
    return key, items


def spec_from_args(
    *, scenarios: Sequence[str], recordings: Sequence[str], seeds: str | None, grid: Sequence[str]
) -> StudySpec:
    """The command line's shorthand: ``--scenario S --seeds 0-99 --grid kernel_size=1,5,adaptive``."""
    data: dict[str, Any] = {"scenarios": list(scenarios), "recordings": list(recordings)}
    if seeds is not None:
        data["seeds"] = seeds
    table: dict[str, list[Any]] = {}
    for item in grid:
        key, values = parse_grid_arg(item)
        if key in table:
            raise SpecError(f"grid key {key!r} is given twice")
        table[key] = values
    if table:
        data["grid"] = table
    return spec_from_mapping(data, base_dir=Path.cwd())


def _names(value: Any, key: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise SpecError(f"{key}: expected a list of names")
    if len(set(value)) != len(value):
        raise SpecError(f"{key}: {next(v for v in value if value.count(v) > 1)!r} appears more than once")
    return tuple(value)


def _recording_path(text: str, base_dir: Path | None) -> str:
    path = Path(text).expanduser()
    if not path.is_absolute():
        path = (base_dir or Path.cwd()) / path
    path = path.resolve()
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:  # a name of bytes that are not UTF-8: study.toml (UTF-8) could not hold it
        raise SpecError(f"recordings: {text!r}: the path is not UTF-8 text; rename the file") from None
    if not path.is_file():
        raise SpecError(
            f"recordings: {text} does not exist" if not path.exists() else f"recordings: {text} is a folder"
        )
    if path.suffix.lower() not in FORMATS:
        raise SpecError(f"recordings: {text} has an unknown extension; expected one of {', '.join(FORMATS)}")
    return str(path)


def _check_grid(
    table: Mapping[str, Any], scenarios: Sequence[Scenario], *, has_recordings: bool
) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    settings = known_settings(scenarios or [Scenario(name="replay", summary="", purpose="", decoder=PAPER_DECODER)])
    kinds = ({SCENARIO} if scenarios else set()) | ({RECORDING} if has_recordings else set())
    grid = []
    for key, raw in table.items():
        setting = settings.get(key)
        if setting is None:
            raise SpecError(f"unknown grid key {key!r}; valid keys: {', '.join(settings)}")
        missing = kinds - setting.applies_to
        if missing:
            raise SpecError(f"grid key {key!r} does not apply to {' or '.join(sorted(missing))}s")
        values = raw if isinstance(raw, list) else [raw]
        if not values:
            raise SpecError(f"grid key {key!r}: no values")
        parsed = [setting.parse(key, value) for value in values]
        if len({format_value(v) for v in parsed}) != len(parsed):
            raise SpecError(f"grid key {key!r}: a value appears more than once")
        grid.append((key, tuple(parsed)))
    return tuple(grid)


def _check_decoders(spec: StudySpec) -> None:
    """Check each condition's values against its decoder's declarations (a grid key took any decoder's, as the
    flags do) and build its decoder once, as a run builds it (``make_decoder``; cheap, nothing runs), so a bad
    value or combination is refused now."""
    replay = Scenario(name="replay", summary="", purpose="", task="replay", decoder=dict(PAPER_DECODER))
    bases = [get_scenario(name) for name in spec.scenarios] + ([replay] if spec.recordings else [])
    for base in bases:
        for condition in spec.conditions:
            settings = {k: v for k, v in condition.values if k not in RUN_SETTINGS}
            try:
                scenario = base.with_overrides(decoder=settings)
                inert = inert_settings(settings.keys() - {DECODER_NAME}, scenario.decoder)
                if inert:  # conditions that would differ only by their label
                    raise ValueError("; ".join(inert))
                declared = decoder_spec(decoder_name(scenario.decoder))
                for key in settings.keys() & set(declared.names):
                    declared.param(key).check(settings[key])
                make_decoder(scenario, 0, base.n_targets)
            except (TypeError, ValueError) as error:
                raise SpecError(f"grid condition {condition.label!r}: {error}") from None
