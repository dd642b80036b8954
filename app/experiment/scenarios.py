"""Scenario presets: a task, a simulated subject and the decoder's settings, each with its purpose.

The decoder settings of the paper scenarios are the paper's (Section IV: eta = 0.5, gamma = 1, lambda = 0,
adaptive kernel size, no normalization). Only the *subject* is calibrated to reproduce the paper's outcomes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from checks import check_choice, check_int, require
from decoder.names import DEFAULT_DECODER, decoder_spec
from sim import CoadaptationConfig, DriftConfig, LapseConfig, PopulationConfig, ReorganizationConfig, SubjectConfig

TWO_TARGET_TASK = "two-target"
"""``Scenario.task`` of the paper's task: single-step trials, two targets (A left, B right)."""
CENTER_OUT_TASK = "center-out"
"""``Scenario.task`` of multi-step center-out reaching to N targets on a circle."""
REPLAY_TASK = "replay"
"""``Scenario.task`` of a replay: single-step trials from a file, no environment and no arm."""
TASKS = (TWO_TARGET_TASK, CENTER_OUT_TASK, REPLAY_TASK)

PAPER_DECODER: dict[str, Any] = {
    "step_size": 0.5,
    "discount": 1.0,
    "trace_decay": 0.0,
    "kernel_size": "adaptive",
    "quantization": 0.0,
    "epsilon": 0.0,
}
"""The paper's Q-KTD settings (Section IV), the scenarios' default decoder."""

DECODER_NAME = "decoder"
"""The key of ``Scenario.decoder`` that names the decoder (``decoder.DECODERS``); absent = Q-KTD."""
TASK_SETTINGS = ("discount", "trace_decay", "epsilon")
"""Decoder settings that describe the task rather than one decoder (gamma, lambda, exploration): kept when
``with_overrides`` switches to another decoder that has them; the others (kernel size, step size...) are dropped."""


def decoder_name(settings: Mapping[str, Any]) -> str:
    """The decoder a settings dict names (Q-KTD when it names none)."""
    return str(settings.get(DECODER_NAME, DEFAULT_DECODER))


def merge_decoder_settings(base: Mapping[str, Any], overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """Decoder settings ``base`` (a scenario's) with ``overrides`` (flags, a grid's condition) on top: the one merge
    of decoder settings, for every decoder and command.

    ``overrides`` may name another decoder (``{"decoder": "mlp", ...}``): ``base``'s settings of its own decoder
    are then dropped except the task's (``TASK_SETTINGS``) that the new decoder declares (``decoder.specs``), so
    the result is what the named decoder takes; an unknown decoder name is a ValueError.
    """
    if not overrides:
        return dict(base)
    name = decoder_name({**base, **overrides})
    if name != decoder_name(base):
        accepted = decoder_spec(name).names  # raises on an unknown name
        base = {k: v for k, v in base.items() if k in TASK_SETTINGS and k in accepted}
    return {**base, **overrides}


def inert_settings(
    given: Iterable[str],
    settings: Mapping[str, Any],
    *,
    spell: Callable[[str], str] = str,
    extra_decays: Sequence[str] = (),
) -> list[str]:
    """The problems (one phrase each) of decoder settings ``given`` that the run's other ``settings`` (merged, as
    ``merge_decoder_settings`` gives them) make do nothing: ``kernel_size_factor`` without the lab rule, an
    epsilon decay with epsilon 0. The one rule for the flags (``app.cli.decoder_args.check_inert_flags``) and a
    study's conditions (``app.study.spec``); ``spell`` names a setting as its caller's user wrote it (a flag, a
    grid key); ``extra_decays``: other decays given, already spelled (``--epsilon-decay-epochs``)."""
    given = set(given)
    problems = []
    if "kernel_size_factor" in given and settings.get("kernel_size_rule", "paper") != "lab":
        problems.append(f"{spell('kernel_size_factor')} scales the lab rule only: add {spell('kernel_size_rule')} lab")
    decays = [spell(key) for key in ("epsilon_decay", "epsilon_decay_every") if key in given] + list(extra_decays)
    if decays and not settings.get("epsilon", 0.0):
        verb = "decays" if len(decays) == 1 else "decay"
        problems.append(f"{', '.join(decays)} {verb} epsilon, which is 0 here (greedy): add {spell('epsilon')}")
    return problems


@dataclass(frozen=True)
class Scenario:
    """One preset."""

    name: str
    """Command-line name."""
    summary: str
    """One line for ``rlbmi scenarios``."""
    purpose: str
    """What the scenario is for and what to look at (shown in the recording's description)."""
    task: str = TWO_TARGET_TASK
    """"two-target" (single-step trials, the paper's task), "center-out" (multi-step, N targets) or "replay"."""
    n_trials: int = 20
    """Trials in the session."""
    target_counts: tuple[int, ...] | None = None
    """Trials per target (two-target: (A, B)); shuffled with the seed. None: balanced over n_trials."""
    n_targets: int = 2
    """Targets (2 for the two-target task; N on a circle for center-out)."""
    max_steps: int = 12
    """Center-out only: step limit of a trial."""
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    """The simulated subject."""
    decoder: dict[str, Any] = field(default_factory=lambda: dict(PAPER_DECODER))
    """The decoder: "decoder" names it (``decoder.DECODERS``; absent = "qktd"), the other keys are the keyword
    arguments of its constructor (besides n_actions). The paper scenarios hold the paper's Q-KTD settings."""

    def __post_init__(self) -> None:
        check_choice("task", self.task, TASKS)
        check_int("n_trials", self.n_trials, low=0, low_open=True)
        check_int("n_targets", self.n_targets, low=2)
        check_int("max_steps", self.max_steps, low=1)
        if self.target_counts is not None:
            counts = tuple(check_int("target_counts", n, low=0) for n in self.target_counts)
            per_target = f"one count per target ({self.n_targets} targets)"
            require(len(counts) == self.n_targets, "target_counts", counts, per_target)
            total = f"counts that sum to n_trials ({self.n_trials})"
            require(sum(counts) == self.n_trials, "target_counts", counts, total)
        require(isinstance(self.subject, SubjectConfig), "subject", type(self.subject).__name__, "a SubjectConfig")

    def with_overrides(self, *, n_trials: int | None = None, decoder: dict[str, Any] | None = None) -> Scenario:
        """A copy with a different length and/or decoder settings (a length change drops fixed target counts).

        ``decoder`` is merged into the scenario's settings by ``merge_decoder_settings`` (it may name another
        decoder; an unknown decoder name is a ValueError).
        """
        changes: dict[str, Any] = {}
        if n_trials is not None and n_trials != self.n_trials:
            check_int("trials", n_trials, low=0, low_open=True)
            changes.update(n_trials=n_trials, target_counts=None)
        if decoder:
            changes["decoder"] = merge_decoder_settings(self.decoder, decoder)
        return dataclasses.replace(self, **changes) if changes else self


# The paper's subject: a trained marmoset, well tuned (its two classes are separable in Fig. 3), who co-adapts.
_PAPER_POPULATION = PopulationConfig(
    n_neurons=14, baseline_rate_hz=10.0, modulation_depth_hz=14.0, untuned_share=0.25, fano_factor=1.3
)

# Cortex-like recordings (issue 22): 98 sorted units of heterogeneous Poisson cosine tuning (random preferred
# directions and depths, low baselines, a third untuned), a gain shared by the population that fluctuates from trial
# to trial, targets 45 degrees apart and lapses in runs (of 3 trials on average), half toward another target, half
# disengaged toward a direction at least 45 degrees from every target.
_CORTEX_POPULATION = PopulationConfig(
    n_neurons=98,
    baseline_rate_hz=4.0,
    baseline_spread_hz=3.0,
    modulation_depth_hz=5.0,
    depth_spread_hz=3.0,
    untuned_share=0.3,
    fano_factor=1.0,
    shared_gain_sd=0.2,
)
_CORTEX_LAPSES = LapseConfig(
    rate=0.15,
    mean_run_trials=3.0,
    wrong_target_share=0.5,
    engaged_from_start=3,
    disengaged_tuned=True,
    disengaged_margin_rad=math.radians(45.0),
)
CORTEX_SCENARIOS = ("cortex-two-target", "cortex-center-out")
"""The cortex-like family: the attribution's hard case (``app.experiment.validation``)."""

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            name="paper-exp1",
            summary="the paper's experiment 1: 20 trials (10 A, 10 B), an engaged subject (paper: 90% success)",
            purpose=(
                "Experiment 1 of the paper (Fig. 2 left, Fig. 3 a-c): the decoder learns a state-to-action map "
                "from scratch; only the first trial of each target should fail."
            ),
            n_trials=20,
            target_counts=(10, 10),
            subject=SubjectConfig(population=_PAPER_POPULATION, lapses=LapseConfig(rate=0.0)),
        ),
        Scenario(
            name="paper-exp2",
            summary="the paper's experiment 2: 53 trials (27 A, 26 B), a subject who gets distracted (paper: 77%)",
            purpose=(
                "Experiment 2 of the paper (Fig. 2 right, Fig. 3 d-f): most failures come on trials where the "
                "subject is distracted (the ground-truth lapse), whose states lie near the other target's."
            ),
            n_trials=53,
            target_counts=(27, 26),
            subject=SubjectConfig(
                population=_PAPER_POPULATION,
                lapses=LapseConfig(rate=0.2, mean_run_trials=2.0, wrong_target_share=0.7, engaged_from_start=3),
            ),
        ),
        Scenario(
            name="reorganization",
            summary="120 trials; half the neurons drop out at trial 60 (Pohlmeyer et al. 2014); the decoder re-adapts",
            purpose=(
                "A perturbation of the inputs as in Pohlmeyer et al. 2014: at trial 60 half of the channels go "
                "silent and others swap tuning; watch success dip and the Q contours re-form."
            ),
            n_trials=120,
            subject=SubjectConfig(
                population=_PAPER_POPULATION,
                lapses=LapseConfig(rate=0.05, mean_run_trials=1.5, engaged_from_start=3),
                reorganization=ReorganizationConfig(at_trial=60, drop_share=0.5, permute_share=0.2),
            ),
        ),
        Scenario(
            name="lapses",
            summary="100 trials, ~15% lapses in runs of ~2 (wrong-target, baseline): who failed, subject or decoder?",
            purpose=(
                "Ground truth for the attribution of failures (app.analysis.attribution): about 15% of trials are "
                "lapses "
                "(half tuned to the other target, half untuned baseline), in runs of about 2; the first failures "
                "are the decoder's, while it learns. Compare the attribution column with the lapse column."
            ),
            n_trials=100,
            subject=SubjectConfig(
                population=_PAPER_POPULATION,
                lapses=LapseConfig(rate=0.15, mean_run_trials=2.0, wrong_target_share=0.5, engaged_from_start=3),
            ),
        ),
        Scenario(
            name="near-targets",
            summary="100 trials, two targets 40 degrees apart (overlapping tuned populations), lapses as in lapses",
            purpose=(
                "Attribution on close targets: the subject's tuning puts A and B 40 degrees apart (as in recordings "
                "of neighbouring reach directions), so their tuned populations overlap; ~15% of trials are lapses "
                "in runs of ~2, half tuned to the other target, half disengaged toward a direction at least 45 "
                "degrees from both. Compare the attribution column with the lapse column."
            ),
            n_trials=100,
            subject=SubjectConfig(
                population=dataclasses.replace(
                    _PAPER_POPULATION,
                    n_neurons=98,
                    target_angles_rad=(math.radians(110.0), math.radians(70.0)),
                ),
                lapses=LapseConfig(
                    rate=0.15,
                    mean_run_trials=2.0,
                    wrong_target_share=0.5,
                    engaged_from_start=3,
                    disengaged_tuned=True,
                    disengaged_margin_rad=math.radians(45.0),
                ),
            ),
        ),
        Scenario(
            name="cortex-two-target",
            summary="200 trials, 98 cortex-like Poisson units, two targets 45 degrees apart, lapses in runs of ~3",
            purpose=(
                "The attribution's hard case on the paper's task: heterogeneous Poisson cosine tuning (low baselines, "
                "a third untuned, a shared gain that fluctuates per trial), targets 45 degrees apart and ~15% lapses "
                "clustered in runs of ~3 (half toward the other target, half disengaged elsewhere)."
            ),
            n_trials=200,
            subject=SubjectConfig(
                population=dataclasses.replace(
                    _CORTEX_POPULATION, target_angles_rad=(math.radians(112.5), math.radians(67.5))
                ),
                lapses=_CORTEX_LAPSES,
            ),
        ),
        Scenario(
            name="cortex-center-out",
            summary="300 trials, 8-target center-out (45 degrees apart), 98 cortex-like units, clustered lapses",
            purpose=(
                "The attribution's hard case on center-out reaching: 8 targets 45 degrees apart, the cortex-like "
                "population of cortex-two-target, ~15% lapses in runs of ~3 (half toward another target, half the "
                "untuned baseline); the state judged is a trial's first."
            ),
            task="center-out",
            n_trials=300,
            n_targets=8,
            max_steps=12,
            # 8 targets leave no direction 45 degrees from all: a disengaged state is the untuned baseline here.
            subject=SubjectConfig(
                population=_CORTEX_POPULATION, lapses=dataclasses.replace(_CORTEX_LAPSES, disengaged_tuned=False)
            ),
            decoder={**PAPER_DECODER, "discount": 0.9, "trace_decay": 0.5, "epsilon": 0.05},
        ),
        Scenario(
            name="center-out-4",
            summary="multi-step center-out reaching to 4 targets; KTD with gamma < 1 and lambda > 0",
            purpose=(
                "The general case of eq. (2): each trial takes several steps, TD errors bootstrap on the next "
                "state (gamma = 0.9) and eligibility traces (lambda = 0.5) spread them over the trial."
            ),
            task="center-out",
            n_trials=150,
            n_targets=4,
            max_steps=12,
            subject=SubjectConfig(
                population=_PAPER_POPULATION,
                coadaptation=CoadaptationConfig(initial_gain=0.8),
                lapses=LapseConfig(rate=0.05, mean_run_trials=1.5, engaged_from_start=3),
            ),
            decoder={**PAPER_DECODER, "discount": 0.9, "trace_decay": 0.5, "epsilon": 0.05},
        ),
        Scenario(
            name="long-session",
            summary="10,000 trials with QKLMS quantization (14 Hz): a bounded dictionary over a long, drifting session",
            purpose=(
                "Scale: ten thousand trials of a subject who drifts and lapses now and then. Quantization (QKLMS, "
                "merge distance 14 Hz) keeps the dictionary bounded; heavy frames are logged every k-th trial."
            ),
            n_trials=10_000,
            subject=SubjectConfig(
                population=_PAPER_POPULATION,
                lapses=LapseConfig(rate=0.1, mean_run_trials=2.0, engaged_from_start=3),
                drift=DriftConfig(sd_hz_per_trial=0.05, reversion_trials=1000.0),
            ),
            decoder={**PAPER_DECODER, "quantization": 14.0},
        ),
    )
}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}") from None
