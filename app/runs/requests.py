"""What a command (or the Python API, ``app.api``) asks of a session, checked once for both.

The command line and ``app.api`` take the same settings under two spellings: a flag (``--step-size``) and a
keyword argument (``step_size``). Every check here raises ``ValueError`` with one line naming the setting as the
caller spells it (``spell``: setting name -> what the caller calls it); the command line turns it into a usage
error (exit 2), the API lets it through. The checks themselves are the decoders' declarations (``decoder.names``),
the scenarios' merge (``app.experiment.scenarios``) and the epoch plan's (``app.experiment.epochs``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from decoder.names import DEFAULT_DECODER, decoder_spec
from decoder.params import format_param_value

if TYPE_CHECKING:
    from app.recordings import ReadOptions

__all__ = [
    "FORMAT_OPTIONS",
    "MAX_GRID",
    "MIN_GRID",
    "check_epoch_work",
    "check_inert_settings",
    "check_read_settings",
    "decoder_settings",
    "epoch_plan",
    "read_settings",
]

Spell = Callable[[str], str]

MIN_GRID, MAX_GRID = 2, 4096
"""The Q images' grid nodes per axis (``--grid-size``, ``grid_size``)."""


FORMAT_OPTIONS: dict[str, tuple[str, ...]] = {
    "window_secs": ("nwb",),
    "go_cue_column": ("nwb",),
    "target_column": ("nwb", "csv"),
    "outcome_column": ("nwb", "csv"),
    "states_variable": ("mat",),
    "targets_variable": ("mat",),
    "outcomes_variable": ("mat",),
    "trials_variable": ("mat",),
    "window_ms": ("mat",),
}
"""Each recording-format option (``app.recordings``: ``NWBOptions``, ``TableOptions``, ``MATOptions``) and the
formats it applies to: given with a file of another format, it is refused (an option silently ignored would look
like a setting that was used). Their defaults are the options' own (None here)."""


def _same(name: str) -> str:
    return name


def check_read_settings(given: Mapping[str, Any], source: Path | None, *, spell: Spell = _same) -> None:
    """Refuse (``ValueError``, one line naming the option) a format option given (not None) with a file it does not
    apply to (``FORMAT_OPTIONS``), or with no recording at all (``source`` None)."""
    from app.recordings import FORMATS

    kind = None if source is None else FORMATS.get(Path(source).suffix.lower())
    if source is not None and kind is None:
        return  # an unknown extension: the reader refuses the file itself
    for name, formats in FORMAT_OPTIONS.items():
        if given.get(name) is None or kind in formats:
            continue
        if kind is None:
            raise ValueError(f"{spell(name)} reads a recording file; none is given")
        raise ValueError(
            f"{spell(name)} applies to {' and '.join(f.upper() for f in formats)} files, not {source} ({kind})"
        )


def read_settings(given: Mapping[str, Any]) -> ReadOptions:
    """The ``ReadOptions`` of the format options ``given`` (each format gets those that apply to it; one not given,
    or None, keeps the option's default)."""
    from app.recordings import MATOptions, NWBOptions, ReadOptions, TableOptions

    def pick(*names: str) -> dict[str, Any]:
        return {name: given[name] for name in names if given.get(name) is not None}

    return ReadOptions(
        nwb=NWBOptions(**pick("window_secs", "go_cue_column", "target_column", "outcome_column")),
        table=TableOptions(**pick("target_column", "outcome_column")),
        mat=MATOptions(
            **pick("states_variable", "targets_variable", "outcomes_variable", "trials_variable", "window_ms")
        ),
    )


def decoder_settings(given: Mapping[str, Any], *, decoder: str | None, spell: Spell = _same) -> dict[str, Any]:
    """The decoder settings ``given`` (name -> value, unset ones left out), checked against the declaration of
    ``decoder`` (None: the default, Q-KTD) and put in canonical form; with ``decoder`` when it was named.

    A setting the decoder does not declare, or a value it does not take, is a ``ValueError`` naming it."""
    from app.experiment.scenarios import DECODER_NAME  # the presets import sim: only when a session is built

    name = decoder or DEFAULT_DECODER
    spec = decoder_spec(name)
    wrong = [spell(key) for key in given if key not in spec.names]
    if wrong:
        raise ValueError(f"{', '.join(wrong)} does not apply to the {name} decoder")
    checked: dict[str, Any] = {}
    for key, value in given.items():
        try:
            checked[key] = spec.param(key).parse(value)
        except ValueError as error:
            raise ValueError(f"{spell(key)} {format_param_value(value)}: {error} for the {name} decoder") from None
    return {DECODER_NAME: decoder, **checked} if decoder is not None else checked


def check_inert_settings(
    given: Mapping[str, Any],
    settings: Mapping[str, Any],
    *,
    spell: Spell = _same,
    epsilon_decay_epochs: int | None = None,
    decay_name: str = "epsilon_decay_epochs",
) -> None:
    """Refuse a decoder setting that the run's other settings make do nothing (it would be silently ignored).

    ``given``: the settings given (``decoder_settings``); ``settings``: those the run ends up with (merged by
    ``app.experiment.scenarios.merge_decoder_settings``); ``epsilon_decay_epochs``: the lab protocol's decay,
    spelled ``decay_name``."""
    from app.experiment.scenarios import inert_settings

    extra = [decay_name] if epsilon_decay_epochs else []
    problems = inert_settings(given, settings, spell=spell, extra_decays=extra)
    if problems:
        raise ValueError("; ".join(problems))


def epoch_plan(
    recording: Any,
    given: Mapping[str, Any],
    *,
    seed: int,
    protocol: str = "paper",
    epochs: int | None = None,
    runs: int | None = None,
    test_fraction: float | None = None,
    order: str | None = None,
    attribution: str = "none",
    epsilon_decay_epochs: int | None = None,
    spell: Spell = _same,
) -> tuple[Any, dict[str, Any]]:
    """The epoch plan of a replay of ``recording`` and its decoder settings: the protocol's, overridden by the
    settings ``given`` (``decoder_settings``); a bad combination is a ``ValueError`` here, before any work.

    Another decoder than Q-KTD replays over epochs, runs and a held-out test alike, without the lab protocol."""
    from app.experiment.epochs import PROTOCOLS, EpochPlan
    from app.experiment.loop import make_decoder
    from app.experiment.replay import replay_scenario
    from app.experiment.scenarios import DECODER_NAME, merge_decoder_settings

    chosen = PROTOCOLS[protocol]
    n_targets = len(recording.target_labels)
    name = given.get(DECODER_NAME, DEFAULT_DECODER)
    if name != DEFAULT_DECODER:
        if protocol != "paper" or epsilon_decay_epochs:
            raise ValueError(
                f"{spell('protocol')} and {spell('epsilon_decay_epochs')} are Q-KTD's (the lab's code), "
                f"not the {name} decoder's"
            )
        try:
            make_decoder(replay_scenario(recording, decoder=dict(given)), seed, n_targets)
        except TypeError as error:
            raise ValueError(str(error)) from None
        plan = EpochPlan(
            epochs=epochs or 1,
            runs=runs or 1,
            test_fraction=test_fraction or 0.0,
            seed=seed,
            order=order or "auto",
            attribution=attribution,
        )
        return plan, dict(given)
    overrides = merge_decoder_settings(chosen.decoder, dict(given))
    scenario = replay_scenario(recording, decoder=overrides)  # the run's settings: the paper's, merged
    check_inert_settings(
        given,
        scenario.decoder,
        spell=spell,
        epsilon_decay_epochs=epsilon_decay_epochs,
        decay_name=spell("epsilon_decay_epochs"),
    )
    make_decoder(scenario, seed, n_targets)  # a bad combination fails here, in one line
    plan = EpochPlan(
        epochs=epochs or chosen.epochs,
        runs=runs or chosen.runs,
        test_fraction=test_fraction or 0.0,
        seed=seed,
        order=order or chosen.order,
        epsilon_decay_epochs=epsilon_decay_epochs if epsilon_decay_epochs is not None else chosen.epsilon_decay_epochs,
        rewards=chosen.rewards(n_targets),
        attribution=attribution,
    )
    return plan, overrides


def check_epoch_work(plan: Any, n_trials: int, *, spell: Spell = _same) -> None:
    """Refuse, before any work, a replay that would learn more trials than a run may (``checks.MAX_TRIALS``)."""
    from checks import MAX_TRIALS

    total = plan.runs * plan.epochs * n_trials
    if total > MAX_TRIALS:
        raise ValueError(
            f"{spell('epochs')} {plan.epochs} x {spell('runs')} {plan.runs} x {n_trials} trials is {total:,} trials "
            f"to learn: at most {MAX_TRIALS:,} (as {spell('trials')})"
        )
