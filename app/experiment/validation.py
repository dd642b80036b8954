"""The attribution against the simulator's ground truth: run a scenario over seeds and score both forms."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.analysis.attribution import FORMS, TrialAttribution, attribute_forms, session_arrays
from app.analysis.attribution.verdict import verdict
from app.experiment.loop import SessionCache, run_session
from app.experiment.oracle import ORACLE_FORMS, lapse_likelihoods, oracle_posteriors, run_with_truth
from app.experiment.scenarios import Scenario
from app.experiment.scoring import AttributionScore, score_attributions

VALIDATION_SCENARIOS = ("lapses", "near-targets", "reorganization", "cortex-two-target", "cortex-center-out")
"""The scenarios the attribution is validated on (``benchmarks/attribution.py``): lapses of both kinds on the
paper's two targets, the same on two targets 40 degrees apart, half the inputs lost at trial 60, and the
cortex-like family (98 Poisson units, targets 45 degrees apart, shared gain fluctuations, lapses in runs)."""


@dataclass(frozen=True, eq=False)
class Validation:
    """The attribution against the ground truth over several seeds of one scenario."""

    scenario: str
    seeds: tuple[int, ...]
    per_seed: dict[str, tuple[AttributionScore, ...]]
    """Per form, one score per seed (in ``seeds`` order)."""
    pooled: dict[str, AttributionScore]
    """Per form, the scores of every seed pooled (counts summed)."""
    oracle: dict[str, AttributionScore] | None = None
    """Per oracle form (``app.experiment.oracle.ORACLE_FORMS``), the Bayes posterior's scores over every seed
    pooled (None unless asked for)."""

    def table(self) -> str:
        """Per seed and pooled: failures, lapse / engaged failures and each form's confusion and accuracy."""
        header = f"{'seed':>6} {'failed':>6} {'lapse':>5} {'engaged':>7} | " + " | ".join(
            f"{form}: {'TU':>3} {'FD':>3} {'TD':>3} {'FU':>3} {'und':>3} {'BA':>5}" for form in FORMS
        )
        lines = [f"attribution of failed trials vs ground-truth lapse, scenario {self.scenario}", header]

        def row(name: str, scores: Mapping[str, AttributionScore]) -> str:
            first = scores[FORMS[0]]
            cells = " | ".join(
                f"{form}: {s.true_user:>3} {s.false_decoder:>3} {s.true_decoder:>3} {s.false_user:>3} "
                f"{s.undetermined:>3} {s.balanced_accuracy:>5.3f}"
                for form, s in ((form, scores[form]) for form in FORMS)
            )
            return (
                f"{name:>6} {first.n_failures:>6} {first.n_lapse_failures:>5} {first.n_engaged_failures:>7} | {cells}"
            )

        for i, seed in enumerate(self.seeds):
            lines.append(row(str(seed), {form: self.per_seed[form][i] for form in FORMS}))
        lines.append(row("pooled", self.pooled))
        lines.append(
            "TU/FD: lapse failures called user/decoder; TD/FU: engaged failures called decoder/user; "
            "und: undetermined (too few states, or p_user near 0.5); BA: balanced accuracy of user vs lapse"
        )
        return "\n".join(lines)


def validate(
    scenario: Scenario,
    seeds: Iterable[int],
    *,
    attribute: Callable[..., dict[str, list[TrialAttribution]]] = attribute_forms,
    oracle: bool = False,
) -> Validation:
    """Run ``scenario`` for each seed and score both forms of the attribution against the lapses.

    ``attribute(states, targets, success, trials=)`` gives both forms' attributions of a session ({form: list}):
    by default the app's (``attribute_forms``); the benchmark passes another method's to compare them.
    ``oracle``: also score the Bayes posterior with the simulator's true parameters (``app.experiment.oracle``),
    the same sessions.
    """
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ValueError("validate needs at least one seed")
    if not callable(attribute):
        raise ValueError(f"attribute must be a function of a session's arrays, got {attribute!r}")
    per_seed: dict[str, list[AttributionScore]] = {form: [] for form in FORMS}
    ceiling: dict[str, list[AttributionScore]] = {form: [] for form in ORACLE_FORMS}
    with SessionCache() as cache:
        for seed in seeds:
            if oracle:
                session, truth = run_with_truth(scenario, seed, cache)
                for form, scores in ceiling.items():
                    scores.append(_oracle_score(session, truth, form))
            else:
                session = run_session(scenario, seed=seed, cache=cache)
            lapse = {r.trial: r.lapse for r in session.trials}
            states, targets, success, numbers = session_arrays(session)
            chosen = attribute(states, targets, success, trials=numbers)
            for form in FORMS:
                per_seed[form].append(score_attributions(chosen[form], lapse, form=form))
    pooled = {form: _pool(scores) for form, scores in per_seed.items()}
    best = {form: _pool(scores) for form, scores in ceiling.items()} if oracle else None
    return Validation(scenario.name, seeds, {form: tuple(s) for form, s in per_seed.items()}, pooled, best)


def _oracle_score(session: Any, truth: Any, form: str) -> AttributionScore:
    """The oracle's ``form`` posterior of every failed trial of ``session``, scored against its lapses (a trial the
    attribution has too few states for is scored too: the oracle needs none)."""
    states, targets, success, numbers = session_arrays(session)
    p_lapse = oracle_posteriors(lapse_likelihoods(states, targets, truth), truth)[form]
    scored = "causal" if form == "causal" else "hindsight"
    chosen = [
        verdict(int(numbers[i]), int(targets[i]), scored, float(p_lapse[i]), evidence="own_target")
        for i in np.flatnonzero(~success)
    ]
    return score_attributions(chosen, {r.trial: r.lapse for r in session.trials}, form=scored)


def _pool(scores: Sequence[AttributionScore]) -> AttributionScore:
    total = scores[0]
    for score in scores[1:]:
        total = total + score
    return total
