"""Replay over epochs and runs, headless with the table, beside the decoder-only floor measured in the same run.

The dataset is ``synthetic_recording()``: 800 trials x 98 cosine-tuned units x 8 targets (seeded). Two figures:

1. one epoch over the 800 trials (target: under 2 s), ``rlbmi replay``'s epoch path end to end without imports
   (``app.runs.epochs.run_epochs``: the loop, the records, the per-trial table), beside the floor: the bare
   decoder steps (``q_of``, ``act``, ``update``) over the same trials in the same order;
2. 10 runs x 20 epochs (target: under 5 minutes), beside the floor of one run's decoder steps times the runs;
3. the attribution's cost: one epoch with the default ``--attribution last-epoch`` (its 800 training trials judged,
   both forms) beside the same epoch with ``--attribution none``, in the same run.

    python benchmarks/epochs.py [--runs 10] [--epochs 20] [--protocol paper|lab2022] [--skip-attribution]

Figures 1 and 2 are without attribution (``--attribution none``), so that they measure the replay itself; figure 3
says what the default adds per run (``app.experiment.epochs``). Figures are noisy on a shared machine: the load
average is printed beside them.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

# Run as a script, this folder is sys.path[0]; the repository root must come first for the packages.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from app.experiment.epochs import PROTOCOLS, EpochPlan, _stream  # noqa: E402
from app.experiment.loop import make_decoder  # noqa: E402
from app.experiment.replay import replay_scenario  # noqa: E402
from app.recordings.examples import synthetic_recording  # noqa: E402
from app.runs.epochs import run_epochs  # noqa: E402
from app.runs.options import RunOptions  # noqa: E402


def decoder_floor(recording, plan: EpochPlan, settings: dict, *, epochs: int) -> float:
    """Seconds of the bare decoder steps of run 1 over ``epochs`` epochs (the plan's orders, single thread)."""
    scenario = replay_scenario(recording, decoder=settings)
    rng = np.random.default_rng(_stream(plan.seed, 1, 1))
    decoder = make_decoder(scenario, 0, len(recording.target_labels))
    train = np.arange(recording.n_trials)
    states = np.asarray(recording.states)
    targets = recording.targets
    success, failure = plan.rewards
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        start = time.perf_counter()
        for _ in range(epochs):
            for k in rng.permutation(train) if plan.trial_order != "file" else train:
                x = states[k]
                decoder.q_of(x)
                action = decoder.act(x)
                decoder.update(x, action, success if action == targets[k] else failure)
        return time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)


def timed_replay(recording, plan: EpochPlan, settings: dict, table: Path) -> tuple[float, object]:
    options = RunOptions(headless=True, metrics=table, progress=False)
    start = time.perf_counter()
    outcome = run_epochs(recording, plan, decoder_settings=settings, options=options)
    return time.perf_counter() - start, outcome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--protocol", choices=tuple(PROTOCOLS), default="paper")
    parser.add_argument("--skip-attribution", action="store_true", help="leave out figure 3 (minutes on this data)")
    args = parser.parse_args()
    protocol = PROTOCOLS[args.protocol]
    settings = dict(protocol.decoder)
    recording = synthetic_recording()
    rewards = protocol.rewards(len(recording.target_labels))
    print(
        f"dataset: {recording.n_trials} trials x {recording.n_units} units x {len(recording.target_labels)} targets "
        f"(synthetic, seed 0); protocol {args.protocol}; torch {torch.__version__}, {os.cpu_count()} cores"
    )
    with tempfile.TemporaryDirectory() as folder:
        table = Path(folder) / "epochs.csv"
        one = EpochPlan(epochs=1, order="epoch", rewards=rewards, attribution="none")
        print(f"load average before: {os.getloadavg()[0]:.2f}")
        floor_one = decoder_floor(recording, one, settings, epochs=1)
        seconds_one, _ = timed_replay(recording, one, settings, table)
        print(
            f"1 epoch x {recording.n_trials} trials, headless with the table: {seconds_one:.2f} s "
            f"(target < 2 s); decoder alone {floor_one:.2f} s; ratio {seconds_one / floor_one:.2f}"
        )
        many = EpochPlan(
            epochs=args.epochs,
            runs=args.runs,
            order="epoch" if protocol.order == "auto" else protocol.order,
            epsilon_decay_epochs=protocol.epsilon_decay_epochs,
            rewards=rewards,
            attribution="none",
        )
        floor_run = decoder_floor(recording, many, settings, epochs=args.epochs)
        seconds_many, outcome = timed_replay(recording, many, settings, table)
        rows = table.read_text().count("\n") - 1
        last = [s for s in outcome.summary if s.split == "train"][-1]
        print(
            f"{args.runs} runs x {args.epochs} epochs ({outcome.n_trials} trials, {rows} table rows): "
            f"{seconds_many:.1f} s (target < 300 s); decoder alone {floor_run:.1f} s per run, "
            f"x {args.runs} = {floor_run * args.runs:.1f} s; ratio {seconds_many / (floor_run * args.runs):.2f}; "
            f"last epoch train success mean {last.mean:.3f} (min {last.low:.3f}, max {last.high:.3f})"
        )
        if not args.skip_attribution:
            attributed = dataclasses.replace(one, attribution="last-epoch")
            seconds_judged, _ = timed_replay(recording, attributed, settings, table)
            seconds_plain, _ = timed_replay(recording, one, settings, table)
            rows = [r for r in csv.DictReader(table.open(newline="")) if r["split"] == "train"]
            failed = sum(r["success"] == "0" for r in rows)
            added = seconds_judged - seconds_plain
            print(
                f"1 epoch with the default attribution (last-epoch: {failed} failures of {len(rows)} judged, both "
                f"forms): {seconds_judged:.1f} s; with --attribution none {seconds_plain:.2f} s; the attribution "
                f"adds {added:.1f} s per run ({added / max(failed, 1) * 1e3:.0f} ms per failure); every-epoch would "
                "add it per epoch"
            )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
