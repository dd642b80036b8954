"""How often the attribution of failures (app.analysis.attribution) is right, against the simulator's ground truth.

    python benchmarks/attribution.py [--scenario ...] [--seeds 20] [--first-seed 10] [--method reference mixture]
                                     [--figures DIR] [--compare] [--oracle]

Prints, per scenario, method and form, the failed trials, how many were lapses (the subject's: ``user``) and
engaged (the decoder's), the confusion counts and balanced accuracy of ``user`` against the lapse, the expected
calibration error of ``p_user`` (10 bins) and the Brier score, and writes a reliability diagram per scenario and
method (``--figures``, PNG: matplotlib Figure on an Agg canvas). Targets (issue 22, seeds 10-29, not tuned on):
ECE <= 0.05 everywhere; the cortex family >= 0.95 hindsight / >= 0.90 causal balanced accuracy; no loss against
the reference on ``lapses``, ``near-targets`` and ``reorganization``. The reference is the method the app used before
the mixture, kept with the tests (``tests/reference_attribution.py``); ``--compare`` also scores the batch form its
incremental form replaced (``reference_attribute_failures``). ``--oracle`` also scores, on the same sessions,
the Bayes posterior of a lapse with the simulator's true parameters (``app.experiment.oracle``: per trial, and
with the lapses' runs in hindsight and causally): the ceiling of any method.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

# Run as a script, this folder is sys.path[0] and benchmarks/app.py would hide the app package; the reference method
# lives with the tests (tests/reference_attribution.py).
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.append(str(Path(__file__).resolve().parents[1] / "tests"))
import numpy as np  # noqa: E402
import reference_attribution as reference  # noqa: E402

from app.analysis.attribution import FORMS, attribute_failures, attribute_forms, session_arrays  # noqa: E402
from app.experiment.scenarios import SCENARIOS  # noqa: E402
from app.experiment.scoring import AttributionScore, reliability_figure  # noqa: E402
from app.experiment.threads import apply_thread_policy  # noqa: E402
from app.experiment.validation import VALIDATION_SCENARIOS, validate  # noqa: E402

METHODS = {"reference": reference.attribute_forms, "mixture": attribute_forms}
"""Each method's both-forms attribution of a session: the tests' reference (the app's method before the mixture)
and the app's."""

_BINS = (0.5, 0.7, 0.9, 0.99, 1.0)


def reliability(score: AttributionScore) -> list[str]:
    """Per confidence bin: failures, mean confidence and the share attributed right."""
    called_user = score.p_user > 0.5
    confidence = np.where(called_user, score.p_user, 1.0 - score.p_user)
    right = called_user == score.lapse
    lines = []
    for low, high in itertools.pairwise(_BINS):
        chosen = (confidence >= low) & ((confidence < high) if high < 1.0 else (confidence <= high))
        if chosen.any():
            lines.append(
                f"  confidence [{low:.2f}, {high:.2f}{']' if high == 1.0 else ')'}: {int(chosen.sum()):>4} failures, "
                f"mean confidence {confidence[chosen].mean():.3f}, right {right[chosen].mean():.3f}"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", nargs="+", default=list(VALIDATION_SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=10)
    parser.add_argument("--method", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--figures", type=Path, default=None, help="folder for the reliability diagrams (PNG)")
    parser.add_argument("--compare", action="store_true", help="also score the batch form (the reference)")
    parser.add_argument(
        "--oracle", action="store_true", help="also score the Bayes posterior with the true parameters (the ceiling)"
    )
    parser.add_argument(
        "--changes", "--compare-methods", action="store_true", help="only the table of verdicts the mixture changes"
    )
    args = parser.parse_args()
    apply_thread_policy(n_units=1, n_centers=1)
    if args.changes:
        print(changes_table(args.scenario, range(args.first_seed, args.first_seed + args.seeds)))
        return
    summary = []
    for name in args.scenario:
        for method in args.method:
            summary.append(report(name, method, args))
    print(f"\nseeds {args.first_seed}-{args.first_seed + args.seeds - 1}: balanced accuracy (ECE), hindsight / causal:")
    for line in summary:
        print("  " + line)


def changes_table(names: list[str], seeds: range) -> str:
    """Per scenario and form: the failures whose verdict the mixture changes from the reference's, split by who is
    right after the change, by the lapse kind (ground truth) and by the mixture's evidence; ``long-session`` on the
    first seed only (10,000 trials)."""
    from collections import Counter

    from app.experiment.loop import SessionCache, run_session

    rows = [
        "| scenario | form | failures | changed | now right | now wrong | changed by lapse kind | mixture's evidence |"
    ]
    rows.append("|---|---|---|---|---|---|---|---|")
    with SessionCache() as cache:
        for name in names:
            chosen = seeds[:1] if SCENARIOS[name].n_trials > 1000 else seeds
            totals = {form: Counter() for form in FORMS}
            kinds = {form: Counter() for form in FORMS}
            evidence = {form: Counter() for form in FORMS}
            for seed in chosen:
                session = run_session(SCENARIOS[name], seed=seed, cache=cache)
                states, targets, success, numbers = session_arrays(session)
                truth = {r.trial: r.lapse_kind for r in session.trials}
                for form in FORMS:
                    old, new = (
                        attribute(states, targets, success, form=form, trials=numbers)
                        for attribute in (reference.attribute_failures, attribute_failures)
                    )
                    for a, b in zip(old, new, strict=True):
                        totals[form]["failures"] += 1
                        if a.is_user == b.is_user:
                            continue
                        lapse = truth[b.trial] != "none"
                        totals[form]["changed"] += 1
                        totals[form]["right" if b.is_user == lapse else "wrong"] += 1
                        kinds[form][truth[b.trial]] += 1
                        evidence[form][b.evidence] += 1
            for form in FORMS:
                t = totals[form]
                rows.append(
                    f"| {name} ({len(chosen)} seeds) | {form} | {t['failures']} | {t['changed']} | {t['right']} | "
                    f"{t['wrong']} | {', '.join(f'{k} {v}' for k, v in sorted(kinds[form].items()))} | "
                    f"{', '.join(f'{k} {v}' for k, v in sorted(evidence[form].items()))} |"
                )
    return "\n".join(rows)


def batch_forms(states, targets, success, *, trials) -> dict:
    """Both forms of the reference's batch form (``reference_attribute_failures``), the one its incremental form
    replaced."""
    return {
        form: reference.reference_attribute_failures(states, targets, success, form=form, trials=trials)
        for form in FORMS
    }


def report(name: str, method: str, args: argparse.Namespace) -> str:
    """Print one scenario's validation by ``method``, write its reliability diagram; return its one-line summary."""
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    start = time.perf_counter()
    result = validate(SCENARIOS[name], seeds, attribute=METHODS[method], oracle=args.oracle)
    elapsed = time.perf_counter() - start
    print(f"method {method}: " + result.table())
    for form in FORMS:
        score = result.pooled[form]
        print(
            f"\n{form}: balanced accuracy {score.balanced_accuracy:.3f} (sensitivity {score.sensitivity:.3f}, "
            f"specificity {score.specificity:.3f}), ECE {score.ece:.3f}, Brier {score.brier:.4f}; "
            f"{score.n_lapse_failures} lapse failures, {score.n_engaged_failures} engaged failures, "
            f"{score.undetermined} undetermined"
        )
        print("\n".join(reliability(score)))
    print(f"\n{elapsed:.1f} s for {args.seeds} seeds (sessions and attribution)\n")
    if args.figures is not None:
        args.figures.mkdir(parents=True, exist_ok=True)
        curves = {form: (result.pooled[form].p_user, result.pooled[form].lapse) for form in FORMS}
        figure = reliability_figure(curves, title=f"{name}, {method}, seeds {seeds.start}-{seeds.stop - 1}")
        figure.savefig(args.figures / f"reliability-{name}-{method}.png", dpi=100)
    line = f"{name:<18} {method:<9}: " + " / ".join(
        f"{result.pooled[form].balanced_accuracy:.3f} ({result.pooled[form].ece:.3f})" for form in FORMS
    )
    if result.oracle is not None:
        line += "; oracle " + ", ".join(
            f"{form} {score.balanced_accuracy:.3f} ({score.ece:.3f})" for form, score in result.oracle.items()
        )
    if args.compare:
        batch = validate(SCENARIOS[name], seeds, attribute=batch_forms)
        line += " (batch form: " + " / ".join(f"{batch.pooled[form].balanced_accuracy:.3f}" for form in FORMS) + ")"
    return line


if __name__ == "__main__":
    main()
