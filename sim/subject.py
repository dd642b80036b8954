"""The simulated subject: a recorded population of cosine-tuned Poisson units that co-adapts, lapses and drifts.

Model, per channel i and trial t (all rates in Hz)::

    rate_i(t, theta) = active_i * max(0, baseline_i(t) + gain(t) * depth_i * cos(theta - preferred_i))
    count_i ~ Poisson(rate_i * window_secs)            (fano_factor == 1)
    count_i ~ Poisson(Gamma(shape=mu/(F-1), scale=F-1)) (fano_factor F > 1: mean mu, variance F*mu)
    state_i = min(count_i / window_secs, max_rate_hz)

``theta`` is the direction the subject intends (the assigned target's direction, or on a "wrong_target" lapse
another target's direction; on a "baseline" lapse the tuning term is absent, or with
``LapseConfig.disengaged_tuned`` it is a direction away from every target). A target's direction for the tuning is
the task's unless ``PopulationConfig.target_angles_rad`` gives others (close ones make the targets' tuned
populations overlap: the ``near-targets`` scenario). ``depth_i = 0`` for untuned channels
and ``active_i = 0`` for silent (not yet appeared, or dropped) channels. ``gain`` is the co-adaptation gain,
``baseline_i(t)`` drifts slowly (an Ornstein-Uhlenbeck process), a two-state Markov chain decides lapses, and a
reorganization can drop, permute or add channels at one chosen trial (after [Pohlmeyer2014]). The state's
dimension is always ``n_neurons``. Bracketed keys ([Pohlmeyer2014]) are entries of docs/references.md.

Randomness: the generator given to :class:`Subject` is split (``Generator.spawn``) into independent streams for
the tuning (and reorganization), the lapses, the drift and the spikes, and the lapse stream draws the same numbers
per trial whether or not a lapse is forced, so changing one part of a scenario leaves the others' draws alone.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from checks import check_share, require

__all__ = [
    "LAPSE_KINDS",
    "CoadaptationConfig",
    "DriftConfig",
    "LapseConfig",
    "LapseKind",
    "PopulationConfig",
    "Reorganization",
    "ReorganizationConfig",
    "Subject",
    "SubjectConfig",
    "SubjectTrial",
]

LapseKind = Literal["none", "wrong_target", "baseline"]
LAPSE_KINDS: tuple[str, ...] = ("none", "wrong_target", "baseline")
"""Lapse kinds: engaged ("none"), state tuned to a wrong target ("wrong_target"), untuned baseline ("baseline")."""


# The workbench's one set of checks and messages (``checks``, a dependency-free package).
_require = require
_share = check_share


@dataclass(frozen=True)
class PopulationConfig:
    """The recorded population and its spike statistics."""

    n_neurons: int = 14
    """Number of recorded channels (sorted units) = the state's dimension, >= 1. Default 14: the seed paper's
    "14 neurons ... from 10 electrodes" (Section IV)."""
    baseline_rate_hz: float = 10.0
    """Mean baseline (untuned) firing rate across channels, Hz, >= 0. Default 10 Hz: the cosine-tuned Poisson
    units of public BMI simulation work ([simulation anchors]), an M1-like rate [Georgopoulos1982]."""
    baseline_spread_hz: float = 3.0
    """Across-channel standard deviation of the baselines, Hz, >= 0; each channel's baseline is drawn once per
    subject from a gamma distribution with mean baseline_rate_hz and this SD (0 = all equal). Default 3 Hz:
    a heterogeneous population; our choice, not from a paper."""
    modulation_depth_hz: float = 14.0
    """Mean cosine modulation depth of tuned channels at co-adaptation gain 1, Hz, >= 0. Default 14 Hz: the
    public BMI simulation anchor ([simulation anchors]) for cosine tuning [Georgopoulos1982]."""
    depth_spread_hz: float = 4.0
    """Across-channel standard deviation of the depths of tuned channels, Hz, >= 0 (gamma distribution; 0 = all
    equal). Default 4 Hz: our choice, so that channels differ in how informative they are."""
    untuned_share: float = 0.25
    """Share of active channels with no directional tuning (depth 0), in [0, 1]; the count is
    round(untuned_share * active channels). Default 0.25: the mixed tuned/untuned populations of public BMI
    simulations ([simulation anchors])."""
    silent_share: float = 0.0
    """Share of channels that record nothing at the session's start (an electrode with no unit yet), in [0, 1];
    they may start firing at a reorganization (ReorganizationConfig.appear_share). Default 0. Doubling the
    inputs as in [Pohlmeyer2014] is silent_share=0.5 with appear_share=0.5."""
    fano_factor: float = 1.0
    """Fano factor (variance / mean) of each channel's spike count, >= 1. 1 = Poisson; > 1 = gamma-Poisson
    (negative binomial) over-dispersion, as in the modulated Poisson model of Goris, Movshon & Simoncelli 2014;
    cortical Fano factors are about 1-2 [Churchland2010]. Default 1 (Poisson)."""
    max_rate_hz: float = 500.0
    """Ceiling of the state (the observation space's high), Hz, > 0; rates above it are clipped. Default 500 Hz,
    about the limit a 2 ms refractory period allows; no realistic setting reaches it."""
    shared_gain_sd: float = 0.0
    """Standard deviation of the log of a gain shared by every channel, drawn anew for each decode window (mean 1:
    exp(sd N(0, 1) - sd^2 / 2)), >= 0: the population-wide excitability fluctuations of cortex (the modulated
    Poisson model of Goris, Movshon & Simoncelli 2014, whose gain is shared across neurons). Default 0 (none)."""
    target_angles_rad: tuple[float, ...] | None = None
    """The direction (rad) the tuning associates with each target, in target order, where a state is tuned to a
    target (the two-target task's window; center-out tunes to the direction from the hand to the target and
    ignores it); None (default): the task's own target directions. Directions a few tens of degrees apart make
    the targets' tuned populations overlap, as in recordings whose reach directions are 40 degrees apart."""

    def __post_init__(self) -> None:
        _require(
            isinstance(self.n_neurons, (int, np.integer)) and self.n_neurons >= 1, "n_neurons", self.n_neurons, ">= 1"
        )
        for name in ("baseline_rate_hz", "baseline_spread_hz", "modulation_depth_hz", "depth_spread_hz"):
            _require(getattr(self, name) >= 0.0, name, getattr(self, name), ">= 0")
        _share("untuned_share", self.untuned_share)
        _share("silent_share", self.silent_share)
        _require(self.shared_gain_sd >= 0.0, "shared_gain_sd", self.shared_gain_sd, ">= 0")
        _require(self.fano_factor >= 1.0, "fano_factor", self.fano_factor, ">= 1 (1 = Poisson)")
        if self.target_angles_rad is not None:
            angles = self.target_angles_rad
            _require(
                isinstance(angles, tuple) and len(angles) >= 2 and all(math.isfinite(a) for a in angles),
                "target_angles_rad",
                angles,
                "None or a tuple of at least 2 finite angles",
            )
        _require(
            self.max_rate_hz > self.baseline_rate_hz + self.modulation_depth_hz,
            "max_rate_hz",
            self.max_rate_hz,
            "> baseline_rate_hz + modulation_depth_hz",
        )

    @property
    def n_silent(self) -> int:
        """Channels silent at the start."""
        return round(self.silent_share * self.n_neurons)

    @property
    def n_active(self) -> int:
        """Channels firing at the start."""
        return self.n_neurons - self.n_silent


@dataclass(frozen=True)
class CoadaptationConfig:
    """How the subject's modulation depth (a gain on every channel's depth) follows the rewards.

    Rule: the subject accumulates experience ``n`` (rewarded trials, a real number). Each success adds 1 and ends
    any failure run; each failure that makes the current run of consecutive failures at least
    ``fade_after_failures`` long multiplies ``n`` by ``1 - fade_share``. The gain on the next trial is
    ``gain = max_gain - (max_gain - initial_gain) * exp(-n / learning_trials)``; with ``initial_gain = 0`` this is
    the public co-adaptation model a(t) = a_base * (1 - exp(-t / 50)) with t counting rewarded trials
    ([simulation anchors]; co-adaptation of user and RLBMI agent: [DiGiovanna2009], the paper's [1]).
    Set ``initial_gain == max_gain`` for a subject that does not adapt (see :meth:`constant`).
    """

    initial_gain: float = 0.5
    """Gain before any reward, in [0, max_gain]. Default 0.5: a trained but not yet co-adapted subject (our
    choice; 0 reproduces the a_base*(1-exp(-t/50)) anchor exactly)."""
    max_gain: float = 1.0
    """Gain approached after many rewards (a_base), >= 0; at gain 1 the depths are PopulationConfig's.
    Default 1."""
    learning_trials: float = 50.0
    """Time constant of the growth in rewarded trials, > 0 (math.inf: no growth). Default 50 (the anchor's 50)."""
    fade_after_failures: int = 3
    """Length of a run of consecutive failures from which each failure fades the experience, >= 1. Default 3:
    our choice (a lapse or two does not discourage; a losing streak does)."""
    fade_share: float = 0.2
    """Share of the accumulated experience lost on each failure of such a run, in [0, 1]. Default 0.2."""

    def __post_init__(self) -> None:
        _require(self.max_gain >= 0.0, "max_gain", self.max_gain, ">= 0")
        _require(0.0 <= self.initial_gain <= self.max_gain, "initial_gain", self.initial_gain, "in [0, max_gain]")
        _require(self.learning_trials > 0.0, "learning_trials", self.learning_trials, "> 0")
        _require(
            isinstance(self.fade_after_failures, (int, np.integer)) and self.fade_after_failures >= 1,
            "fade_after_failures",
            self.fade_after_failures,
            "an integer >= 1",
        )
        _share("fade_share", self.fade_share)

    @classmethod
    def constant(cls, gain: float = 1.0) -> CoadaptationConfig:
        """A subject whose gain never changes."""
        return cls(initial_gain=gain, max_gain=gain)

    def gain(self, experience_trials: float) -> float:
        """The gain after ``experience_trials`` of (faded) experience."""
        return self.max_gain - (self.max_gain - self.initial_gain) * math.exp(-experience_trials / self.learning_trials)


@dataclass(frozen=True)
class LapseConfig:
    """Lapses (distraction): a two-state engaged/distracted Markov chain over trials.

    With stationary lapse rate p and mean lapse run length L (trials), P(distracted -> engaged) = 1 / L and
    P(engaged -> distracted) = p / (L * (1 - p)); runs of lapses are geometric with mean L, and the engaged runs
    are geometric with mean L * (1 - p) / p. The seed paper (Section IV) reports that most decoder errors came on
    trials where the monkey "is distracted, or it is not interacting with the task properly" and that those
    states lie near the other target's states: hence the "wrong_target" kind; the "baseline" kind is a subject
    that does not engage at all.
    """

    rate: float = 0.1
    """Stationary share of lapsed trials, in [0, 1). Default 0.1 (our choice; 0 = never distracted)."""
    mean_run_trials: float = 2.0
    """Mean length of a run of consecutive lapsed trials, >= 1 and >= rate / (1 - rate). Default 2 trials."""
    wrong_target_share: float = 0.5
    """Share of lapses whose state is tuned to a wrong target (the other one for two targets, a uniformly drawn
    wrong one for N), in [0, 1]; the rest are untuned "baseline" lapses. Drawn per lapsed trial. Default 0.5."""
    engaged_from_start: int = 0
    """Number of initial trials forced engaged, >= 0; the chain then starts from "engaged". With 0 the first
    trial's state is drawn from the stationary distribution. Default 0."""
    disengaged_tuned: bool = False
    """A "baseline" lapse's state is tuned to a direction drawn uniformly among those at least
    ``disengaged_margin_rad`` from every target's (the subject reaching elsewhere), instead of untuned. Default
    False (untuned)."""
    disengaged_margin_rad: float = math.pi / 4
    """Least angle between a disengaged direction and any target's, rad, in [0, pi). Default pi/4."""

    def __post_init__(self) -> None:
        _require(0.0 <= self.rate < 1.0, "rate", self.rate, "in [0, 1)")
        _require(self.mean_run_trials >= 1.0, "mean_run_trials", self.mean_run_trials, ">= 1")
        _require(
            self.rate / (1.0 - self.rate) <= self.mean_run_trials,
            "mean_run_trials",
            self.mean_run_trials,
            f">= rate / (1 - rate) = {self.rate / (1.0 - self.rate):.3g} for rate {self.rate}",
        )
        _share("wrong_target_share", self.wrong_target_share)
        _require(isinstance(self.disengaged_tuned, bool), "disengaged_tuned", self.disengaged_tuned, "a bool")
        _require(
            0.0 <= self.disengaged_margin_rad < math.pi,
            "disengaged_margin_rad",
            self.disengaged_margin_rad,
            "in [0, pi)",
        )
        _require(
            isinstance(self.engaged_from_start, (int, np.integer)) and self.engaged_from_start >= 0,
            "engaged_from_start",
            self.engaged_from_start,
            "an integer >= 0",
        )

    @property
    def p_engaged_to_distracted(self) -> float:
        return self.rate / (self.mean_run_trials * (1.0 - self.rate))

    @property
    def p_distracted_to_engaged(self) -> float:
        return 1.0 / self.mean_run_trials

    @property
    def mean_engaged_run_trials(self) -> float:
        """Mean length of a run of engaged trials (inf when rate is 0)."""
        p = self.p_engaged_to_distracted
        return math.inf if p == 0.0 else 1.0 / p


@dataclass(frozen=True)
class DriftConfig:
    """Slow baseline drift: each active channel's baseline follows an Ornstein-Uhlenbeck process over trials,
    ``b(t+1) = b0 + rho * (b(t) - b0) + sd_hz_per_trial * N(0, 1)`` with ``rho = exp(-1 / reversion_trials)``
    around its initial baseline ``b0`` (a random walk when reversion_trials is inf). Rates are floored at 0, the
    latent baseline is not. Slow within-session instabilities of chronic recordings: [Perge2013]."""

    sd_hz_per_trial: float = 0.05
    """Standard deviation of the per-trial baseline step, Hz per trial, >= 0 (0 = no drift). Default 0.05."""
    reversion_trials: float = 1000.0
    """Time constant of the pull back to the initial baseline, trials, > 0 (math.inf = random walk). Default 1000,
    which bounds the drift's stationary SD at about sd_hz_per_trial * sqrt(reversion_trials / 2) = 1.1 Hz."""

    def __post_init__(self) -> None:
        _require(self.sd_hz_per_trial >= 0.0, "sd_hz_per_trial", self.sd_hz_per_trial, ">= 0")
        _require(self.reversion_trials > 0.0, "reversion_trials", self.reversion_trials, "> 0")

    @property
    def rho(self) -> float:
        return math.exp(-1.0 / self.reversion_trials)


@dataclass(frozen=True)
class ReorganizationConfig:
    """A reorganization of the recorded population at one trial, after [Pohlmeyer2014], whose
    marmoset RLBMI re-adapted when half of the input neurons were removed or the inputs were doubled. Shares are
    of n_neurons; counts are round(share * n_neurons); the three sets are disjoint."""

    at_trial: int | None = None
    """Trial index (0-based, within the session) from which the change applies, or None for no event.
    Default None."""
    drop_share: float = 0.0
    """Share of channels that go silent (rate 0 from then on), drawn from the active channels, in [0, 1].
    Default 0."""
    permute_share: float = 0.0
    """Share of channels whose tuning (preferred direction and depth) is shuffled among themselves with no channel
    keeping its own (a derangement), drawn from the active channels not dropped, in [0, 1]; baselines stay.
    Default 0."""
    appear_share: float = 0.0
    """Share of channels that start firing with newly drawn baseline and tuning, drawn from the channels silent at
    the start (PopulationConfig.silent_share), in [0, 1]; each new channel is untuned with probability
    PopulationConfig.untuned_share. Default 0."""

    def __post_init__(self) -> None:
        if self.at_trial is not None:
            _require(
                isinstance(self.at_trial, (int, np.integer)) and self.at_trial >= 0,
                "at_trial",
                self.at_trial,
                "None or an integer >= 0",
            )
        _share("drop_share", self.drop_share)
        _share("permute_share", self.permute_share)
        _share("appear_share", self.appear_share)


_SECTIONS: dict[str, type] = {
    "population": PopulationConfig,
    "coadaptation": CoadaptationConfig,
    "lapses": LapseConfig,
    "drift": DriftConfig,
    "reorganization": ReorganizationConfig,
}


@dataclass(frozen=True)
class SubjectConfig:
    """Everything about the simulated subject, one dataclass per concern.

    Build presets with ``SubjectConfig(lapses=LapseConfig(rate=0.2), ...)``, or from a (partial) nested mapping
    with :meth:`from_dict` / :meth:`merged`, e.g. ``base.merged({"lapses": {"rate": 0.2}})``.
    """

    population: PopulationConfig = field(default_factory=PopulationConfig)
    """The recorded population (size, rates, tuning, noise)."""
    coadaptation: CoadaptationConfig = field(default_factory=CoadaptationConfig)
    """The gain's growth with rewards and fading after failure runs."""
    lapses: LapseConfig = field(default_factory=LapseConfig)
    """The engaged/distracted chain and the lapse kinds."""
    drift: DriftConfig = field(default_factory=DriftConfig)
    """Slow baseline drift."""
    reorganization: ReorganizationConfig = field(default_factory=ReorganizationConfig)
    """One reorganization event (off by default)."""

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        pop, reorg = self.population, self.reorganization
        n = pop.n_neurons
        n_drop, n_perm, n_appear = (round(s * n) for s in (reorg.drop_share, reorg.permute_share, reorg.appear_share))
        _require(
            n_drop + n_perm <= pop.n_active,
            "reorganization.drop_share + permute_share",
            reorg.drop_share + reorg.permute_share,
            f"at most the active share ({pop.n_active} of {n} channels)",
        )
        _require(n_perm != 1, "reorganization.permute_share", reorg.permute_share, "0 or at least 2 channels' worth")
        _require(
            n_appear <= pop.n_silent,
            "reorganization.appear_share",
            reorg.appear_share,
            f"at most population.silent_share ({pop.silent_share})",
        )

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested plain dict (for saving a scenario with its recording)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Mapping[str, Any]]) -> SubjectConfig:
        """Build from a nested mapping; missing sections and fields take their defaults, unknown keys raise."""
        sections = {}
        for name, values in data.items():
            if name not in _SECTIONS:
                raise ValueError(f"unknown SubjectConfig section {name!r}; expected one of {tuple(_SECTIONS)}")
            known = {f.name for f in dataclasses.fields(_SECTIONS[name])}
            unknown = set(values) - known
            if unknown:
                raise ValueError(f"unknown {name} field(s) {sorted(unknown)}; expected some of {sorted(known)}")
            sections[name] = _SECTIONS[name](**values)
        return cls(**sections)

    def merged(self, overrides: Mapping[str, Mapping[str, Any]]) -> SubjectConfig:
        """A copy with some fields replaced, e.g. ``merged({"lapses": {"rate": 0.2, "mean_run_trials": 3}})``."""
        data = self.to_dict()
        for name, values in overrides.items():
            if name not in data:
                raise ValueError(f"unknown SubjectConfig section {name!r}; expected one of {tuple(_SECTIONS)}")
            data[name] = {**data[name], **values}
        return SubjectConfig.from_dict(data)


@dataclass(frozen=True)
class SubjectTrial:
    """The subject's side of one trial: ground truth that never reaches the observation."""

    index: int
    """Trial index within the session, 0-based."""
    target: int
    """Assigned target index."""
    intended_target: int | None
    """Target the neural state is tuned to: the assigned one when engaged, a wrong one on a "wrong_target" lapse,
    None on a "baseline" lapse."""
    lapse: bool
    """Whether the subject was distracted on this trial."""
    lapse_kind: str
    """One of LAPSE_KINDS: "none", "wrong_target" or "baseline"."""
    gain: float
    """Co-adaptation gain in force on this trial."""
    intended_direction_rad: float | None = None
    """On a "baseline" lapse with ``LapseConfig.disengaged_tuned``: the direction the state is tuned to (away from
    every target); None otherwise."""


@dataclass(frozen=True)
class Reorganization:
    """What a reorganization event did (channel indices)."""

    trial: int
    """Trial index from which it applies."""
    dropped: tuple[int, ...]
    """Channels that went silent."""
    permuted: tuple[int, ...]
    """Channels whose tuning was shuffled among themselves."""
    permutation: tuple[int, ...]
    """Source channel of each permuted channel's new tuning: channel ``permuted[k]`` now has the former tuning of
    channel ``permutation[k]``; a derangement of ``permuted``."""
    appeared: tuple[int, ...]
    """Previously silent channels that started firing with new tuning."""


def _free_arcs(angles: np.ndarray, margin_rad: float) -> list[tuple[float, float]]:
    """(start, length) of the arcs of directions at least ``margin_rad`` from every angle, counter-clockwise."""
    ordered = np.sort(np.mod(angles, 2.0 * math.pi))
    gaps = np.diff(np.append(ordered, ordered[0] + 2.0 * math.pi))
    return [
        (float(a + margin_rad), float(g - 2.0 * margin_rad))
        for a, g in zip(ordered, gaps, strict=True)
        if g > 2.0 * margin_rad
    ]


def _draw_on_arcs(arcs: list[tuple[float, float]], u: float) -> float:
    """The direction at fraction ``u`` in [0, 1) of the arcs' total length: uniform over them for uniform u."""
    position = u * sum(length for _, length in arcs)
    for start, length in arcs:
        if position < length:
            return float(np.mod(start + position, 2.0 * math.pi))
        position -= length
    start, length = arcs[-1]
    return float(np.mod(start + length, 2.0 * math.pi))


def _gamma_draw(rng: np.random.Generator, mean: float, sd: float, size: int) -> np.ndarray:
    # Gamma keeps rates positive with the requested mean and SD; sd == 0 is a constant.
    if sd == 0.0 or mean == 0.0:
        return np.full(size, mean, dtype=np.float64)
    shape = (mean / sd) ** 2
    return rng.gamma(shape, sd**2 / mean, size=size)


class Subject:
    """A simulated subject for one session.

    Per trial: :meth:`begin_trial` (drift, reorganization, lapse decision), then one or more
    :meth:`sample_rates_hz` (one per decode window: once in the two-target task, once per step in center-out),
    then :meth:`feedback` with the trial's outcome (co-adaptation). The ground-truth attributes (``baseline_hz``,
    ``preferred_direction_rad``, ``depth_hz``, ``active``, ``gain``) are read-only copies.

    Args:
        config: the subject's parameters.
        target_angles_rad: direction of each target in the task plane (see :mod:`sim.protocol`).
        rng: a seeded generator (or a seed); split into independent streams.
    """

    def __init__(
        self,
        config: SubjectConfig | None = None,
        *,
        target_angles_rad: Sequence[float],
        rng: np.random.Generator | int | None = None,
    ) -> None:
        self.config = config if config is not None else SubjectConfig()
        angles = np.asarray(target_angles_rad, dtype=np.float64)
        if angles.ndim != 1 or angles.size < 2:
            raise ValueError(f"target_angles_rad must list at least 2 targets, got {target_angles_rad!r}")
        tuning_angles = self.config.population.target_angles_rad
        if tuning_angles is not None:
            if len(tuning_angles) != angles.size:
                raise ValueError(
                    f"population.target_angles_rad gives {len(tuning_angles)} directions for {angles.size} targets"
                )
            angles = np.asarray(tuning_angles, dtype=np.float64)
        self._target_angles = angles
        self._disengaged_arcs = _free_arcs(angles, self.config.lapses.disengaged_margin_rad)
        if self.config.lapses.disengaged_tuned and not self._disengaged_arcs:
            raise ValueError("lapses.disengaged_margin_rad leaves no direction away from every target")
        generator = np.random.default_rng(rng)
        self._tuning_rng, self._lapse_rng, self._drift_rng, self._spike_rng = generator.spawn(4)
        # A fifth stream, spawned after the others so that they are unchanged: the disengaged directions.
        (self._direction_rng,) = generator.spawn(1)
        (self._gain_rng,) = generator.spawn(1)  # a sixth, likewise: the shared gain fluctuations

        pop = self.config.population
        n = pop.n_neurons
        self._active = np.ones(n, dtype=bool)
        self._active[self._tuning_rng.choice(n, size=pop.n_silent, replace=False)] = False
        self._baseline0 = _gamma_draw(self._tuning_rng, pop.baseline_rate_hz, pop.baseline_spread_hz, n)
        self._baseline = self._baseline0.copy()
        self._preferred = self._tuning_rng.uniform(0.0, 2.0 * math.pi, size=n)
        # cos(direction - preferred) of each target's direction, kept until the preferred directions change (a
        # reorganization): a single-step trial's window is tuned to one of them, every trial.
        self._target_cos: dict[float, np.ndarray] = {}
        self._target_directions = frozenset(self._target_angles.tolist())
        self._depth = _gamma_draw(self._tuning_rng, pop.modulation_depth_hz, pop.depth_spread_hz, n)
        active_idx = np.flatnonzero(self._active)
        n_untuned = round(pop.untuned_share * active_idx.size)
        self._depth[self._tuning_rng.choice(active_idx, size=n_untuned, replace=False)] = 0.0
        # Silent channels carry no tuning until they appear; zero keeps "tuned" meaningful.
        self._depth[~self._active] = 0.0
        self._silent = np.flatnonzero(~self._active)  # kept with _active: most subjects have none to zero per window

        self._experience = 0.0
        self._failure_run = 0
        self._gain = self.config.coadaptation.gain(0.0)
        self._trial_index = -1
        self._distracted = False
        self._reorganization: Reorganization | None = None

    # -- ground truth -------------------------------------------------------------------------------------------
    @property
    def n_neurons(self) -> int:
        return self.config.population.n_neurons

    @property
    def n_targets(self) -> int:
        return int(self._target_angles.size)

    @property
    def target_angles_rad(self) -> np.ndarray:
        """The direction the tuning associates with each target (``PopulationConfig.target_angles_rad`` or the
        task's)."""
        return self._target_angles.copy()

    @property
    def baseline_hz(self) -> np.ndarray:
        """Current latent baselines, Hz (drifted; silent channels' values are unused)."""
        return self._baseline.copy()

    @property
    def preferred_direction_rad(self) -> np.ndarray:
        return self._preferred.copy()

    @property
    def depth_hz(self) -> np.ndarray:
        """Modulation depth at gain 1, Hz (0 = untuned or silent)."""
        return self._depth.copy()

    @property
    def active(self) -> np.ndarray:
        """Channels that currently fire."""
        return self._active.copy()

    @property
    def gain(self) -> float:
        """Co-adaptation gain for the current (or next) trial."""
        return self._gain

    @property
    def experience_trials(self) -> float:
        """Accumulated (faded) rewarded-trial experience."""
        return self._experience

    @property
    def failure_run(self) -> int:
        """Current run of consecutive failures."""
        return self._failure_run

    @property
    def trial_index(self) -> int:
        """Index of the current trial (-1 before the first)."""
        return self._trial_index

    @property
    def reorganization(self) -> Reorganization | None:
        """What the reorganization did, once it has happened."""
        return self._reorganization

    def tuning_hz(self) -> np.ndarray:
        """Gain-scaled modulation of each channel for each target, Hz (n_neurons x n_targets), before flooring."""
        cos = np.cos(self._target_angles[None, :] - self._preferred[:, None])
        return self._gain * self._depth[:, None] * cos * self._active[:, None]

    def expected_rates_hz(self, direction_rad: float | None) -> np.ndarray:
        """Noise-free rates for an intended direction (None = untuned baseline), at the current gain."""
        if direction_rad is None:
            rate = self._baseline.copy()
        else:
            rate = self._baseline + self._gain * self._depth * self._cos_from_preferred(direction_rad)
        np.maximum(rate, 0.0, out=rate)
        if self._silent.size:
            rate[self._silent] = 0.0
        return rate

    def _cos_from_preferred(self, direction_rad: float) -> np.ndarray:
        """cos(direction - preferred_i) per channel (read-only use: a target's is shared between windows)."""
        cos = self._target_cos.get(direction_rad)
        if cos is None:
            cos = np.cos(direction_rad - self._preferred)
            if direction_rad in self._target_directions:  # only the targets' few directions are kept
                self._target_cos[direction_rad] = cos
        return cos

    # -- the trial loop -----------------------------------------------------------------------------------------
    def begin_trial(self, target: int, *, lapse_kind: str | None = None) -> SubjectTrial:
        """Start the next trial with assigned ``target``; ``lapse_kind`` forces the lapse ("none",
        "wrong_target", "baseline") instead of the chain, and the chain continues from the forced state."""
        if not 0 <= target < self.n_targets:
            raise ValueError(f"target must be in [0, {self.n_targets}), got {target}")
        if lapse_kind is not None and lapse_kind not in LAPSE_KINDS:
            raise ValueError(f"lapse_kind must be None or one of {LAPSE_KINDS}, got {lapse_kind!r}")
        self._trial_index += 1
        t = self._trial_index
        if t > 0:
            self._drift_step()
        reorg = self.config.reorganization
        if reorg.at_trial is not None and t == reorg.at_trial:
            self._reorganize()

        lapses = self.config.lapses
        # Three uniforms per trial whatever happens, so forcing a lapse does not shift later draws.
        u_chain, u_kind, u_wrong = self._lapse_rng.random(3).tolist()
        if t < lapses.engaged_from_start:
            distracted = False
        elif t == 0:
            distracted = bool(u_chain < lapses.rate)
        elif self._distracted:
            distracted = bool(u_chain >= lapses.p_distracted_to_engaged)
        else:
            distracted = bool(u_chain < lapses.p_engaged_to_distracted)
        if lapse_kind is None:
            kind = ("wrong_target" if u_kind < lapses.wrong_target_share else "baseline") if distracted else "none"
        else:
            kind = lapse_kind
        self._distracted = kind != "none"

        if kind == "none":
            intended: int | None = target
        elif kind == "wrong_target":
            wrong = min(int(u_wrong * (self.n_targets - 1)), self.n_targets - 2)
            intended = wrong + 1 if wrong >= target else wrong
        else:
            intended = None
        direction = None
        if kind == "baseline" and lapses.disengaged_tuned:
            direction = _draw_on_arcs(self._disengaged_arcs, float(self._direction_rng.random()))
        return SubjectTrial(
            index=t,
            target=int(target),
            intended_target=intended,
            lapse=kind != "none",
            lapse_kind=kind,
            gain=self._gain,
            intended_direction_rad=direction,
        )

    def sample_rates_hz(self, direction_rad: float | None, *, window_secs: float) -> np.ndarray:
        """Firing rates (Hz) from spike counts over one window, the subject intending ``direction_rad`` (None:
        untuned baseline)."""
        if not window_secs > 0.0:
            raise ValueError(f"window_secs must be > 0, got {window_secs}")
        pop = self.config.population
        mean_counts = self.expected_rates_hz(direction_rad) * window_secs
        if pop.shared_gain_sd > 0.0:
            sd = pop.shared_gain_sd
            mean_counts *= math.exp(sd * float(self._gain_rng.standard_normal()) - 0.5 * sd * sd)
        if pop.fano_factor > 1.0:
            extra = pop.fano_factor - 1.0
            # Gamma(shape=mu/extra, scale=extra) has mean mu and variance extra*mu: counts get variance F*mu.
            # Drawn as extra * standard_gamma(mu/extra): NumPy's gamma(shape, scale) is exactly that (the same
            # draws, the same products), without broadcasting and checking a second parameter on every window.
            mean_counts = self._spike_rng.standard_gamma(mean_counts / extra) * extra
        counts = self._spike_rng.poisson(mean_counts)
        rates = counts / window_secs
        np.minimum(rates, pop.max_rate_hz, out=rates)
        return rates

    def trial_rates_hz(self, trial: SubjectTrial, *, window_secs: float) -> np.ndarray:
        """Rates for a single-step trial: tuned to the intended target's direction (or untuned)."""
        if trial.intended_target is not None:
            direction: float | None = float(self._target_angles[trial.intended_target])
        else:
            direction = trial.intended_direction_rad
        return self.sample_rates_hz(direction, window_secs=window_secs)

    def feedback(self, success: bool) -> None:
        """The trial's outcome as the subject sees it (arm at the target, reward); updates the gain."""
        coadapt = self.config.coadaptation
        if success:
            self._experience += 1.0
            self._failure_run = 0
        else:
            self._failure_run += 1
            if self._failure_run >= coadapt.fade_after_failures:
                self._experience *= 1.0 - coadapt.fade_share
        self._gain = coadapt.gain(self._experience)

    # -- non-stationarity ---------------------------------------------------------------------------------------
    def _drift_step(self) -> None:
        drift = self.config.drift
        if drift.sd_hz_per_trial == 0.0:
            return
        noise = self._drift_rng.standard_normal(self.n_neurons)
        self._baseline = (
            self._baseline0 + drift.rho * (self._baseline - self._baseline0) + drift.sd_hz_per_trial * noise
        )

    def _reorganize(self) -> None:
        rng = self._tuning_rng
        pop, reorg = self.config.population, self.config.reorganization
        n = pop.n_neurons
        n_drop, n_perm, n_appear = (round(s * n) for s in (reorg.drop_share, reorg.permute_share, reorg.appear_share))
        active = np.flatnonzero(self._active)
        silent = np.flatnonzero(~self._active)
        chosen = rng.choice(active, size=n_drop + n_perm, replace=False)
        dropped, permuted = np.sort(chosen[:n_drop]), np.sort(chosen[n_drop:])
        appeared = np.sort(rng.choice(silent, size=n_appear, replace=False))

        source = permuted.copy()
        if permuted.size >= 2:
            # Rejection sampling of a derangement: ~e tries on average, so every permuted channel really changes.
            while True:
                source = rng.permutation(permuted)
                if not np.any(source == permuted):
                    break
            self._preferred[permuted] = self._preferred[source]
            self._depth[permuted] = self._depth[source]

        self._active[dropped] = False
        if appeared.size:
            self._active[appeared] = True
            self._baseline0[appeared] = _gamma_draw(rng, pop.baseline_rate_hz, pop.baseline_spread_hz, appeared.size)
            self._baseline[appeared] = self._baseline0[appeared]
            self._preferred[appeared] = rng.uniform(0.0, 2.0 * math.pi, size=appeared.size)
            depth = _gamma_draw(rng, pop.modulation_depth_hz, pop.depth_spread_hz, appeared.size)
            depth[rng.random(appeared.size) < pop.untuned_share] = 0.0
            self._depth[appeared] = depth
        self._silent = np.flatnonzero(~self._active)
        self._target_cos.clear()  # the preferred directions changed
        self._reorganization = Reorganization(
            trial=self._trial_index,
            dropped=tuple(int(i) for i in dropped),
            permuted=tuple(int(i) for i in permuted),
            permutation=tuple(int(i) for i in source),
            appeared=tuple(int(i) for i in appeared),
        )
