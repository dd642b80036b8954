"""One verdict, one function: the word a failed trial gets (user / decoder / undetermined) is the same in the table,
the recording (read back with Rerun's reader), the report's PNGs and ``rlbmi compare``, trial by trial."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from conftest import read_table, rrd_series
from rerun.chunk import RrdReader

from app.analysis.attribution.verdict import DECODER, USER, TrialAttribution, verdict
from app.cli.main import main
from app.experiment.records import TrialLabel
from app.experiment.scenarios import get_scenario
from app.experiment.verdicts import (
    GLYPHS,
    UNDETERMINED_RULE,
    Verdict,
    count_verdicts,
    label_of,
    verdict_of,
    word_of,
)
from app.runs.report import write_report
from app.viz import styles
from app.viz.legend import reading_guide


def _reference_record(p_user: float, *, determined: bool) -> TrialAttribution:
    """A record as the reference method makes it: ``determined`` True for any posterior it computed."""
    return TrialAttribution(
        trial=4,
        target=0,
        form="hindsight",
        attribution=USER if p_user > 0.5 else DECODER,
        p_user=p_user,
        confidence=max(p_user, 1 - p_user),
        determined=determined,
        evidence="own_target",
        pointing=math.nan,
        competitor=-1,
        n_references=9,
    )


@pytest.mark.parametrize(
    ("found", "word", "confidence"),
    [
        (verdict(1, 0, "causal", 0.2), Verdict.DECODER, 0.8),
        (verdict(1, 0, "causal", 0.95), Verdict.USER, 0.95),
        (verdict(1, 0, "causal", 0.55), Verdict.UNDETERMINED, math.nan),  # near 0.5
        (verdict(1, 0, "causal", 0.9, enough_data=False), Verdict.UNDETERMINED, math.nan),  # too few states
        (_reference_record(0.5, determined=False), Verdict.UNDETERMINED, math.nan),  # the reference: too few states
        (_reference_record(0.58, determined=True), Verdict.UNDETERMINED, math.nan),  # its posterior near 0.5
        (_reference_record(0.61, determined=True), Verdict.USER, 0.61),
        (None, Verdict.SUCCESS, math.nan),
    ],
)
def test_the_verdict_follows_the_undetermined_rule(found, word, confidence) -> None:
    got = verdict_of(found)
    assert got.word == word
    np.testing.assert_equal(got.confidence, confidence)
    np.testing.assert_equal(got.p_user, math.nan if found is None else found.p_user)
    assert word_of(label_of(found)) == word  # the recording's label stands for the same word
    assert {word_of(label) for label in TrialLabel} == set(Verdict)  # one word per label, each word a label


def test_counts_are_of_the_words() -> None:
    records = [verdict(t, 0, "causal", p) for t, p in enumerate((0.1, 0.2, 0.52, 0.9), start=1)]
    counts = count_verdicts({a.trial: a for a in records})
    assert (counts.user, counts.decoder, counts.undetermined, counts.not_user) == (1, 2, 1, 3)


def test_the_rule_is_one_text_in_the_legend_and_the_report() -> None:
    assert "within 0.1 of 0.5" in UNDETERMINED_RULE and "too little data" in UNDETERMINED_RULE
    assert UNDETERMINED_RULE in reading_guide(("A", "B"), ("left", "right"), "pca")


# ------------------------------------------------------------------ the four outputs on one seeded session
SCENARIO, SEED = "paper-exp2", 0
"""A session whose first failures are undetermined causally (too few states) and the decoder's in hindsight, with
failures of the user's too (issue 23, Why 2: the viewer and the table disagreed on trials 1, 2 and 10 here)."""

_WORD_OF_COLOR = {styles.verdict_color(word): word for word in GLYPHS}
_WORD_OF_GLYPH = {glyph: str(word) for word, glyph in GLYPHS.items()}


def _packed_rgb(packed: int) -> tuple[int, int, int]:
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255)


def _halos(rrd) -> dict[int, list[str]]:
    """Per trial, the words the recording's rings say (their colours, read back with Rerun's reader), in the order
    of the failures so far. Each ring is drawn twice: a dark outline, then in its verdict's colour (the second
    half of the strips)."""
    out: dict[int, list[str]] = {}
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path != "/projection/attribution/rings" or "trial" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        if "LineStrips2D:colors" not in batch.schema.names:
            continue
        trials, colours = batch.column("trial").to_pylist(), batch.column("LineStrips2D:colors").to_pylist()
        for trial, colors in zip(trials, colours, strict=True):
            if colors is None:
                continue
            out[trial] = [str(_WORD_OF_COLOR[_packed_rgb(c)]) for c in colors[len(colors) // 2 :]]
    return out


def _glyphs(figure) -> dict[int, str]:
    """Per failed trial, the word of the glyph a Figure 3 prints beside it (one per panel, all the same)."""
    seen: dict[int, set[str]] = {}
    for ax in figure.axes:
        for text in ax.texts:
            gid = text.get_gid() or ""
            if gid.startswith("verdict-trial-"):
                seen.setdefault(int(gid.removeprefix("verdict-trial-")), set()).add(_WORD_OF_GLYPH[text.get_text()])
    assert all(len(words) == 1 for words in seen.values())  # every panel prints the same glyph
    return {trial: words.pop() for trial, words in seen.items()}


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("verdicts")
    rrd, metrics = folder / "run.rrd", folder / "run.csv"
    args = ["run", "--scenario", SCENARIO, "--seed", str(SEED), "--headless", "--save", str(rrd)]
    assert main([*args, "--metrics", str(metrics), "--grid-size", "16"]) == 0
    return rrd, read_table(metrics), folder


def test_the_table_the_recording_the_report_and_compare_agree_trial_by_trial(outputs, monkeypatch) -> None:
    rrd, rows, folder = outputs
    failed = [int(r["trial"]) for r in rows if r["success"] == "0"]
    hindsight = {int(r["trial"]): r["attribution"] for r in rows if r["success"] == "0"}
    causal = {int(r["trial"]): r["attribution_causal"] for r in rows if r["success"] == "0"}
    assert "undetermined" in causal.values() and {*causal.values(), *hindsight.values()} >= {"decoder", "user"}
    assert all(hindsight.values())

    # The recording's halos (causal, as known at each trial) say the table's causal word of every failure so far.
    halos = _halos(rrd)
    assert halos and {t for t in halos if t <= failed[2]}  # drawn from the first failures on
    for trial, words in halos.items():
        assert words == [causal[t] for t in failed if t <= trial], trial
    # The "who failed" series count the same words.
    for word in ("user", "decoder"):
        counted = rrd_series(rrd, f"/attribution/failures/{word}")
        assert counted[len(rows)] == [[float(list(causal.values()).count(word))]], word

    # The report's Figure 3 of the last trial: its glyphs are the table's hindsight words.
    report = write_report(out_dir=folder / "report", scenario=get_scenario(SCENARIO), seed=SEED, grid_size=16)
    assert _glyphs(report.figures["figure3"]) == hindsight
    total = next(line for line in report.summary.splitlines() if line.strip().startswith("all")).split()
    words = list(hindsight.values())
    assert total[3:6] == [str(words.count(w)) for w in ("user", "decoder", "undetermined")]
    assert UNDETERMINED_RULE in report.summary
    caption = report.figures["figure3"].get_supxlabel()
    assert UNDETERMINED_RULE in caption

    # rlbmi compare: the paper's decoder on the same scenario and seed (its own closed loop, the same run): its
    # Figure 3 prints the same glyphs and its summary counts the same words.
    drawn = []

    def keep(figure, path):
        drawn.append((path.name, figure))
        return path

    monkeypatch.setattr("app.viz.compare.save_figure", keep)
    out = folder / "compare"
    args = ["compare", "--decoders", "qktd", "--scenario", SCENARIO, "--seed", str(SEED), "--headless"]
    assert main([*args, "--out", str(out), "--grid-size", "16"]) == 0
    figure3 = next(figure for name, figure in drawn if name.endswith("fig3-qktd.png"))
    assert _glyphs(figure3) == hindsight
    with open(next(out.glob("*-summary.csv")), newline="") as handle:
        (summary,) = list(csv.DictReader(handle))
    counted = [int(summary[f"{w}_failures"]) for w in ("user", "decoder", "undetermined")]
    assert counted == [words.count(w) for w in ("user", "decoder", "undetermined")]
