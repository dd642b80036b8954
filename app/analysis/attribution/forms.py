"""The verdicts of the two forms (``fits``' posteriors through the lapses' runs, ``runs``): ``mixture_forms``, both
forms of a session from one causal pass, and ``CausalMixtureAttributor``, the causal form live, one trial at a time
(the same verdicts as the batch causal form, bit for bit), with the hindsight at the session's end started from the
causal posteriors the run judged its failures with."""

from __future__ import annotations

import numpy as np

from app.analysis.attribution.fits import CausalMixture, causal_posteriors, hindsight_posteriors
from app.analysis.attribution.runs import RunsFilter, posterior_evidence, smoothed_lapses
from app.analysis.attribution.scores import Posterior
from app.analysis.attribution.verdict import TrialAttribution, verdict

__all__ = ["CausalMixtureAttributor", "mixture_forms"]


def _verdict_of(
    posterior: Posterior, row: int, trial: int, target: int, form: str, n_refs: int, p_user: float
) -> TrialAttribution:
    """The verdict of a failure: ``p_user`` its posterior with the runs (``runs``), the rest from the mixture's
    ``posterior`` (a row without enough data: too few states, undetermined at ``verdict.PRIOR_P_USER``)."""
    return verdict(
        trial,
        target,
        form,
        p_user,
        enough_data=bool(posterior.enough[row]),
        evidence=str(posterior.evidence[row]),
        pointing=float(posterior.pointing[row]),
        competitor=int(posterior.competitor[row]),
        n_references=n_refs,
    )


class CausalMixtureAttributor:
    """The mixture's causal form, live: fed one trial at a time (``CausalMixture.observe``), the verdict on a failed
    trial from the trials before it, the one ``mixture_forms`` gives it in the causal form when ``n_targets`` is the
    session's number of targets (0: those assigned so far). A failure's verdict may be asked for at its trial or
    later (``defer``): the same verdict; a deferred one is made with its block, or by ``flush``."""

    def __init__(self, *, tau: float, min_states: int, n_targets: int = 0) -> None:
        self._mixture = CausalMixture(tau=tau, min_states=min_states, n_targets=n_targets)
        self._runs = RunsFilter()
        self._waiting: list[tuple[int, int, int, bool]] = []  # per state not yet through the runs filter: its index,
        # trial number, target and whether it failed
        self.tau, self.min_states = tau, min_states
        self._targets: list[int] = []
        self._failed: list[bool] = []  # the states observed: their targets and outcomes, in order
        self._judged: dict[int, np.ndarray] = {}  # per judged failure (state index): its causal posterior row
        self.verdicts: list[TrialAttribution] = []
        """The verdict of every failure judged so far, in trial order."""
        self.n_states = 0
        """States observed so far."""

    def observe(
        self, state: np.ndarray, *, target: int, success: bool, trial: int | None = None, defer: bool = False
    ) -> TrialAttribution | None:
        """This trial's causal verdict (None when it succeeded, or when ``defer``red and not made yet: it is then in
        ``verdicts`` once its block is learnt or ``flush`` is called); then its state is learnt."""
        x = np.asarray(state, dtype=np.float64).ravel()
        if x.size == 0 or not np.isfinite(x).all():
            raise ValueError("state must have at least one unit and only finite values")
        if self._mixture.d is not None and x.size != self._mixture.d:
            raise ValueError(f"state has dimension {x.size}, earlier states have {self._mixture.d}")
        if isinstance(target, bool) or not isinstance(target, (int, np.integer)) or target < 0:
            raise ValueError(f"target must be a target index >= 0, got {target!r}")
        before, self.n_states = self.n_states, self.n_states + 1
        number = before + 1 if trial is None else int(trial)
        self._waiting.append((before, number, int(target), not success))
        self._targets.append(int(target))
        self._failed.append(not success)
        self._take(self._mixture.observe(x, int(target), bool(success), judge=not defer))
        if success or (self._waiting and self._waiting[-1][0] == before):  # a success, or a failure still waiting
            return None
        return self.verdicts[-1]  # the last state resolved: this one

    def flush(self) -> None:
        """Make the verdicts of the failures still waiting (``defer``): the pending block judged, not learnt."""
        self._take(self._mixture.waiting())

    def _take(self, resolved: Posterior | None) -> None:
        """The resolved states through the runs filter, in trial order; a failure's verdict into ``verdicts``."""
        if resolved is None:
            return
        evidence = posterior_evidence(resolved).tolist()
        for row, value in enumerate(evidence):
            index, number, target, failed = self._waiting[row]
            p_user = self._runs.observe(value, failed)
            if not failed:
                continue
            if resolved.enough[row]:  # (a row the model cannot judge yet: no posterior to start the hindsight from)
                self._judged[index] = resolved.post[row]
            self.verdicts.append(_verdict_of(resolved, row, number, target, "causal", index, p_user))
        del self._waiting[: len(evidence)]

    def hindsight(
        self, states: np.ndarray, targets: np.ndarray, success: np.ndarray, numbers: np.ndarray
    ) -> list[TrialAttribution]:
        """The hindsight verdicts of a session (checked arrays, ``mixture_forms``); when it is the session observed
        (the same targets and outcomes, in order), its EM starts from the causal posteriors its failures were judged
        with (the causal pass ``mixture_forms`` would repeat otherwise: the same rows, bit for bit)."""
        k, start = int(targets.max()) + 1, None
        failed = np.zeros(len(targets), dtype=bool)
        if np.array_equal(targets, self._targets) and np.array_equal(~success, self._failed):
            failed[list(self._judged)] = True
        if failed.any() and all(row.size == k + 2 for row in self._judged.values()):
            post = np.zeros((len(targets), k + 2))
            post[failed] = np.array([self._judged[i] for i in np.flatnonzero(failed)]).reshape(-1, k + 2)
            zeros = np.zeros_like(post)
            start = Posterior(post, zeros, zeros, targets, failed)
        forms = mixture_forms(
            states, targets, success, numbers, forms=("hindsight",), tau=self.tau, min_states=self.min_states,
            causal=start,
        )  # fmt: skip
        return forms["hindsight"]


def mixture_forms(
    states: np.ndarray, targets: np.ndarray, success: np.ndarray, numbers: np.ndarray, *, forms: tuple[str, ...],
    tau: float, min_states: int, causal: Posterior | None = None,
) -> dict[str, list[TrialAttribution]]:  # fmt: skip
    """The verdict on every failed trial of a session in each of ``forms`` (checked arrays; trial numbers
    ``numbers``): one causal pass serves the causal form and starts the hindsight EM. ``causal``: that pass's
    posteriors when the caller has them (``CausalMixtureAttributor.hindsight``: a live session's failures)."""
    k = int(targets.max()) + 1
    if causal is None:
        causal = causal_posteriors(states, targets, success, tau=tau, min_states=min_states, n_targets=k)
    failed = np.flatnonzero(~success).tolist()
    out = {}
    if "causal" in forms:
        runs = RunsFilter()  # the lapses' runs, filtered trial by trial as the live form does
        p_user = [runs.observe(float(e), not ok) for e, ok in zip(posterior_evidence(causal), success, strict=True)]
        out["causal"] = [
            _verdict_of(causal, i, int(numbers[i]), int(targets[i]), "causal", i, p_user[i]) for i in failed
        ]  # fmt: skip
    if "hindsight" in forms:
        posterior = hindsight_posteriors(states, targets, success, tau=tau, min_states=min_states, start=causal)
        smoothed = smoothed_lapses(posterior_evidence(posterior), ~success)
        out["hindsight"] = [
            _verdict_of(posterior, i, int(numbers[i]), int(targets[i]), "hindsight", len(states) - 1, smoothed[i])
            for i in failed
        ]
    return out
