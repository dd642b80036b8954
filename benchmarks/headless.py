"""The headless path against its floor: each figure beside the decoder-only loop on the same states, same run.

    python benchmarks/headless.py [--skip-cli] [--skip-validation] [--seeds 10] [--huge-trials 100000]

Figures (targets of issue 12; the floor is a fresh Q-KTD run through the same states with q_of / act /
update only, nothing else):

- replay of a recording of 800 trials x 98 units x 8 targets (a synthetic NPZ of that shape: cosine-tuned
  Poisson units, counts over 2 s, seeded), headless with the metrics table: in-process at most 3x its floor;
  from the command line (``python -m app replay FILE --headless --metrics out.csv``) under 3 s wall, with its
  user time beside (the thread policy: user <= 1.2x wall);
- ``paper-exp2`` headless, second and later sessions in one process (``SessionCache``): under 30 ms each;
- ``long-session`` headless from the command line: under 5 s and under 300 MB peak RSS;
- the attribution (both forms, each method) on the replay's 800 states beside the decoder-only floor, with ~15%
  and ~50% of the trials failed: floor + attribution at most 2x the floor (issue 22);
- the attribution alone, per failure, at 1k, 5k and 10k trials of ``long-session`` and at 10^3, 10^4 and 10^5
  synthetic trials (each method; flat: the window, or the online statistics, bound it);
- a 10^5-trial replay headless (``--huge-trials``; quantization bounds the decoder's dictionary, without which
  the decoder's own cost grows with the square of the trials): under 60 s;
- the attribution's balanced accuracy on ``lapses`` and ``near-targets`` (targets 0.95 hindsight, 0.85 causal).

Wall-clock figures on a shared machine are noisy: the load average is printed beside them.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Run as a script, this folder is sys.path[0] and benchmarks/app.py would hide the app package; the reference method
# lives with the tests (tests/reference_attribution.py).
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.append(str(Path(__file__).resolve().parents[1] / "tests"))
import numpy as np  # noqa: E402
import reference_attribution as reference  # noqa: E402

from app.analysis.attribution import (  # noqa: E402
    FORMS,
    attribute_failures,
    attribute_forms,
    causal_attributor,
    session_arrays,
)
from app.experiment.loop import SessionCache, make_decoder, run_session  # noqa: E402
from app.experiment.replay import replay_scenario  # noqa: E402
from app.experiment.scenarios import SCENARIOS  # noqa: E402
from app.experiment.threads import apply_thread_policy  # noqa: E402
from app.experiment.validation import VALIDATION_SCENARIOS, validate  # noqa: E402
from app.recordings import load_recording  # noqa: E402
from app.runs.options import RunOptions  # noqa: E402
from app.runs.pipeline import run_recorded  # noqa: E402
from app.runs.sources import ReplaySource  # noqa: E402

METHODS = {"reference": reference.attribute_forms, "mixture": attribute_forms}
"""Each method's both-forms attribution: the tests' reference (the app's method before the mixture) and the app's."""


def write_synthetic_recording(
    path: Path, *, n_trials: int = 800, n_units: int = 98, n_targets: int = 8, window_secs: float = 2.0, seed: int = 0
) -> Path:
    """An NPZ recording of ``n_trials`` x ``n_units``: cosine-tuned units (gamma baselines, depths 20-80% of the
    baseline, uniform preferred directions) to ``n_targets`` directions, Poisson counts over ``window_secs``."""
    rng = np.random.default_rng(seed)
    baseline = rng.gamma(4.0, 2.5, n_units)
    depth = baseline * rng.uniform(0.2, 0.8, n_units)
    preferred = rng.uniform(0.0, 2.0 * np.pi, n_units)
    angles = np.arange(n_targets) * 2.0 * np.pi / n_targets
    targets = rng.permutation(np.resize(np.arange(n_targets), n_trials))
    rates = baseline + depth * np.cos(angles[targets][:, None] - preferred[None, :])
    states = rng.poisson(rates * window_secs) / window_secs
    labels = np.array([f"{round(np.degrees(a))}deg" for a in angles])
    np.savez(path, states=states, targets=labels[targets])
    return path


def decoder_floor(states: np.ndarray, targets: np.ndarray, settings: dict, n_actions: int, seed: int = 0) -> float:
    """Seconds of the decoder-only loop on ``states``: what any replay or run of them must at least cost."""
    from decoder import QKTD

    decoder = QKTD(n_actions=n_actions, **{**settings, "seed": seed})
    start = time.perf_counter()
    for state, target in zip(states, targets, strict=True):
        decoder.q_of(state)
        action = decoder.act(state)
        decoder.update(state, action, 1.0 if action == target else -1.0)
    return time.perf_counter() - start


def against(value: float, limit: float, unit: str) -> str:
    """`` (target <= LIMIT UNIT: met)`` or ``... MISSED``: each figure says where it stands against issue 12's."""
    return f" (target <= {limit:g}{unit}: {'met' if value <= limit else 'MISSED'})"


def load() -> str:
    return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def cli(args: list[str]) -> tuple[float, float, float, str]:
    """(wall s, user + sys s, peak RSS MB, stderr) of ``python -m app ARGS`` in a subprocess. The child is reaped
    with ``os.wait4``, whose usage is that child's alone (``RUSAGE_CHILDREN``'s peak is the largest of every child
    so far: an earlier, larger run would stand in for a later one's)."""
    with tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-m", "app", *args], stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(child.pid, 0)
        wall = time.perf_counter() - start
        child.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        stderr = err.read().decode(errors="replace")
    if child.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({child.returncode}): {stderr[-2000:]}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, stderr


def replay_in_process(path: Path, table: Path) -> tuple[float, float]:
    """(seconds of the whole headless replay with the table, in-process; its decoder-only floor)."""
    recording = load_recording(path)
    scenario = replay_scenario(recording)
    floor = decoder_floor(
        recording.states, recording.targets, scenario.decoder, len(recording.target_labels), seed=make_seed(scenario)
    )
    start = time.perf_counter()
    run_recorded(ReplaySource(recording, seed=0), options=RunOptions(headless=True, metrics=table, progress=False))
    return time.perf_counter() - start, floor


def attribution_beside_floor(path: Path) -> None:
    """The attribution of the recording's states against the decoder-only floor on the same states, with ~15% and
    ~50% of the trials failed (drawn, seeded): both forms at once by each method (``attribute_forms``), and the
    app's as a run does it (``live``: the causal form one trial at a time, ``causal_attributor``, each failure judged
    at its trial as a recording shows it or, without a viewer, with its block; then the hindsight at the end from
    that causal pass). Wall and CPU (process) time, each the best of three (on a shared machine the
    CPU time is the steadier figure). Issue 22's target: the attribution (both forms) at most 2x the decoder-only
    run; the floor plus the attribution is printed beside it."""
    recording = load_recording(path)
    scenario = replay_scenario(recording)
    n_actions = len(recording.target_labels)
    floor = best_of(3, lambda: decoder_floor(recording.states, recording.targets, scenario.decoder, n_actions))
    print(
        f"attribution of the replay's states (both forms), decoder-only floor {floor[0] * 1e3:.0f} ms wall, "
        f"{floor[1] * 1e3:.0f} ms CPU ({load()}):"
    )
    rng = np.random.default_rng(0)
    states, targets = recording.states, recording.targets
    for share in (0.15, 0.5):
        success = rng.random(len(states)) >= share
        runs = {
            method: (lambda attribute=attribute, ok=success: attribute(states, targets, ok))
            for method, attribute in METHODS.items()
        }
        runs["mixture, live"] = lambda ok=success: live_attribution(states, targets, ok, n_actions)
        runs["mixture, run without a viewer"] = lambda ok=success: live_attribution(
            states, targets, ok, n_actions, defer=True
        )
        for name, run in runs.items():
            wall, cpu = best_of(3, run)
            ratio, cpu_ratio = wall / floor[0], cpu / floor[1]
            print(
                f"  {share:.0%} failed, {name}: both forms {wall * 1e3:.0f} ms wall, {cpu * 1e3:.0f} ms CPU: "
                f"{ratio:.2f}x the floor wall, {cpu_ratio:.2f}x CPU"
                + against(min(ratio, cpu_ratio), 2.0, "x")
                + f"; floor + both {1 + ratio:.2f}x / {1 + cpu_ratio:.2f}x"
            )


def live_attribution(
    states: np.ndarray, targets: np.ndarray, success: np.ndarray, n_targets: int, *, defer: bool = False
) -> None:
    """Both forms as a run makes them: each trial's causal verdict as it comes (a recording, a live table), or with
    its block (``defer``: a run whose verdicts nobody reads before the end), the hindsight ones at the end."""
    live = causal_attributor(n_targets=n_targets)
    for i, (state, target, ok) in enumerate(zip(states, targets, success, strict=True)):
        live.observe(state, target=int(target), success=bool(ok), trial=i + 1, defer=defer)
    live.flush()
    live.hindsight(states, targets, success, np.arange(1, len(states) + 1))


def best_of(repeats: int, run) -> tuple[float, float]:
    """(wall s, CPU s) of ``run()``, each the least of ``repeats`` runs."""
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        run()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return min(walls), min(cpus)


def per_failure_to_huge() -> None:
    """Per failure, both forms, each method, at 10^3, 10^4 and 10^5 synthetic trials (14 units, 2 targets, 10%
    failed): flat in the session's length."""
    rng = np.random.default_rng(1)
    n_max = 100_000
    targets = rng.integers(0, 2, n_max)
    tuning = rng.normal(0.0, 4.0, (2, 14))
    states = rng.poisson((10.0 + tuning[targets]).clip(0.0) * 2.0) / 2.0
    success = rng.random(n_max) >= 0.1
    print(f"attribution per failure, synthetic sessions of 14 units ({load()}):")
    for method in METHODS:
        cells = []
        for n in (1_000, 10_000, 100_000):
            start = time.perf_counter()
            METHODS[method](states[:n], targets[:n], success[:n])
            cells.append(f"{n:>7} trials {(time.perf_counter() - start) / np.count_nonzero(~success[:n]) * 1e3:.2f} ms")
        print(f"  {method}: " + ", ".join(cells))


def make_seed(scenario) -> int:
    return make_decoder(scenario, 0, 2).seed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-cli", action="store_true", help="no command-line runs (replay, long-session)")
    parser.add_argument("--skip-validation", action="store_true", help="no balanced accuracies")
    parser.add_argument("--seeds", type=int, default=10, help="seeds of the validation")
    parser.add_argument("--huge-trials", type=int, default=0, help="also replay this many trials (e.g. 100000)")
    args = parser.parse_args()
    apply_thread_policy(n_units=98, n_centers=800)
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        npz = write_synthetic_recording(folder / "recording-800x98x8.npz")

        # ---------------------------------------------------------------- the 800 x 98 x 8 replay
        seconds, floor = replay_in_process(npz, folder / "warm.csv")  # warm: imports, first calls
        seconds, floor = replay_in_process(npz, folder / "replay.csv")
        print(f"replay 800 trials x 98 units x 8 targets, headless with the table ({load()}):")
        print(
            f"  in-process {seconds * 1e3:.0f} ms, floor (decoder only) {floor * 1e3:.0f} ms: {seconds / floor:.2f}x"
            + against(seconds / floor, 3.0, "x")
        )
        attribution_beside_floor(npz)
        if not args.skip_cli:
            wall, cpu, _, _ = cli(["replay", str(npz), "--headless", "--metrics", str(folder / "cli.csv")])
            print(f"  command line {wall:.2f} s wall{against(wall, 3.0, ' s')}, {cpu:.2f} s user+sys")
            print(f"  user+sys {cpu / wall:.2f}x wall{against(cpu / wall, 1.2, 'x')} ({load()})")

        # ---------------------------------------------------------------- paper-exp2, second and later sessions
        scenario = SCENARIOS["paper-exp2"]
        times, floors = [], []
        with SessionCache() as cache:
            for seed in range(11):
                start = time.perf_counter()
                session = run_session(scenario, seed=seed, cache=cache)
                elapsed = time.perf_counter() - start
                if seed == 0:
                    first = elapsed
                    continue
                times.append(elapsed)
                states, targets, _, _ = session_arrays(session)
                floors.append(decoder_floor(states, targets, scenario.decoder, 2, seed=session.decoder.seed or 0))
        print(f"paper-exp2 headless in one process ({load()}):")
        print(
            f"  first session {first * 1e3:.1f} ms; later ones median {np.median(times) * 1e3:.1f} ms "
            f"(max {max(times) * 1e3:.1f}){against(float(np.median(times)) * 1e3, 30.0, ' ms')}, "
            f"floor median {np.median(floors) * 1e3:.1f} ms"
        )

        # ---------------------------------------------------------------- long-session
        long_session = SCENARIOS["long-session"]
        if not args.skip_cli:
            table = folder / "long.csv"
            wall, cpu, peak, _ = cli(
                ["run", "--scenario", "long-session", "--seed", "0", "--headless", "--metrics", str(table)]
            )
            print(f"long-session, {long_session.n_trials} trials, headless with the table ({load()}):")
            print(f"  command line {wall:.2f} s wall{against(wall, 5.0, ' s')}, {cpu:.2f} s user+sys")
            print(f"  peak RSS {peak:.0f} MB{against(peak, 300.0, ' MB')}")
        session = run_session(long_session, seed=0)
        states, targets, success, numbers = session_arrays(session)
        floor = decoder_floor(states, targets, long_session.decoder, 2, seed=session.decoder.seed or 0)
        print(f"  in-process floor (decoder only on its {len(states)} states) {floor:.2f} s")

        # ---------------------------------------------------------------- attribution alone per failure
        print(f"attribution alone, per failure, long-session's states ({load()}):")
        for n in (1_000, 5_000, 10_000):
            window = slice(n - 1_000, n)  # the last thousand trials up to n: per-failure cost at that length
            live = causal_attributor()  # the app's method, as a run judges as it goes
            for i in range(window.start):
                live.observe(states[i], target=int(targets[i]), success=True, trial=int(numbers[i]))
            failures = int(np.count_nonzero(~success[window]))
            start = time.perf_counter()
            for i in range(window.start, window.stop):
                live.observe(states[i], target=int(targets[i]), success=bool(success[i]), trial=int(numbers[i]))
            causal = (time.perf_counter() - start) / max(failures, 1)
            start = time.perf_counter()
            attribute_failures(states[:n], targets[:n], success[:n], form="hindsight", trials=numbers[:n])
            hindsight = (time.perf_counter() - start) / max(int(np.count_nonzero(~success[:n])), 1)
            print(f"  at {n:>6} trials: causal {causal * 1e3:.2f} ms, hindsight {hindsight * 1e3:.2f} ms per failure")

        per_failure_to_huge()

        # ---------------------------------------------------------------- 10^5 trials
        if args.huge_trials and not args.skip_cli:
            huge = write_synthetic_recording(folder / "huge.npz", n_trials=args.huge_trials, n_units=98, n_targets=8)
            wall, cpu, peak, _ = cli(
                ["replay", str(huge), "--headless", "--quantization", "60", "--metrics", str(folder / "huge.csv")]
            )
            print(f"replay {args.huge_trials} trials x 98 units, --quantization 60 ({load()}):")
            print(f"  command line {wall:.1f} s wall, {cpu:.1f} s user+sys, peak RSS {peak:.0f} MB")

    # -------------------------------------------------------------------- balanced accuracies
    if not args.skip_validation:
        print(f"attribution vs ground truth, {args.seeds} seeds (targets >= 0.95 hindsight, >= 0.85 causal):")
        for name in VALIDATION_SCENARIOS:
            result = validate(SCENARIOS[name], range(args.seeds))
            accuracies = " / ".join(f"{form} {result.pooled[form].balanced_accuracy:.3f}" for form in FORMS)
            print(f"  {name}: {accuracies}")


if __name__ == "__main__":
    main()
