"""The typed trial record: what the loop, a replay and the live attribution hand the table and the recording."""

from __future__ import annotations

import csv
import io
import pickle

import numpy as np
import pytest
from conftest import read_table, verdict_cells

import sim
from app.analysis.attribution import SessionAttribution, attribute_session
from app.analysis.attribution.verdict import DECODER, USER, Attribution
from app.experiment.live_attribution import LiveAttribution, summary_markdown
from app.experiment.loop import run_session
from app.experiment.metrics import metrics_columns, metrics_row, write_metrics, write_table
from app.experiment.records import NO_GROUND_TRUTH, AttributionSnapshot, LapseKind, TrialLabel
from app.experiment.scenarios import get_scenario
from app.experiment.verdicts import form_pair
from app.runs.observers import AttributionObserver, Step
from app.viz.recorder import CloseMessage, SummaryMessage, TrialMessage


def test_lapse_kinds_are_the_simulators_plus_no_ground_truth() -> None:
    assert tuple(kind.value for kind in LapseKind if kind is not NO_GROUND_TRUTH) == sim.LAPSE_KINDS
    assert NO_GROUND_TRUTH == "" and LapseKind("wrong_target") is LapseKind.WRONG_TARGET
    # StrEnum: comparisons with the plain strings and the cells written from them stay as they were.
    assert LapseKind.BASELINE == "baseline" and f"{LapseKind.BASELINE}" == "baseline" and str(LapseKind.NONE) == "none"
    assert USER == "user" and DECODER == "decoder" and f"{Attribution.USER}" == "user"
    with pytest.raises(ValueError):
        LapseKind("asleep")


def test_a_simulated_trial_carries_its_events_motion_and_leds_as_fields() -> None:
    session = run_session(get_scenario("lapses").with_overrides(n_trials=30), seed=2)
    for record in session.trials:
        first, last = record.infos[0], record.infos[-1]
        assert isinstance(record.lapse_kind, LapseKind) and record.lapse_kind == first["lapse_kind"]
        assert record.recorded_success is None  # no recorded outcome for a simulated trial
        assert isinstance(record.events, sim.TrialEvents) and record.events is last["events"]
        assert record.go_cue_secs == record.events.go_secs
        assert record.motions == (last["trajectory"],) and record.motions[0].start_secs == record.events.window_end_secs
        assert record.led == first["led"] and record.led in ("red", "green")
        assert record.led_intervals == tuple(last["led_intervals"]) and record.led_intervals
    assert any(r.lapse for r in session.trials)


def test_a_center_out_trial_has_one_motion_per_step() -> None:
    session = run_session(get_scenario("center-out-4").with_overrides(n_trials=6), seed=0)
    for record in session.trials:
        assert isinstance(record.events, sim.CenterOutEvents) and len(record.events.steps) == record.steps
        assert len(record.motions) == record.steps
        ends = [m.session_times_secs[-1] for m in record.motions]
        assert ends == sorted(ends)  # the steps' motions follow each other on the session clock


def test_the_table_cells_of_enums_are_the_plain_words(tmp_path) -> None:
    session = run_session(get_scenario("lapses").with_overrides(n_trials=40), seed=2)
    attribution = attribute_session(session)
    assert all(isinstance(a.attribution, Attribution) for a in attribution.hindsight.values())
    table = tmp_path / "m.csv"
    write_metrics(session, table, attribution=attribution)
    rows = read_table(table)
    assert {row["lapse_kind"] for row in rows} <= {"none", "wrong_target", "baseline"}
    assert {row["attribution"] for row in rows} <= {"", "user", "decoder", "undetermined"}
    assert [row["lapse_kind"] for row in rows] == [str(r.lapse_kind.value) for r in session.trials]


def test_the_table_is_the_csv_writer_s_bytes_for_any_cells(tmp_path) -> None:
    # write_table joins plain rows itself; the file is what csv.writer writes, quoted cells and non-strings included.
    session = run_session(get_scenario("paper-exp1"), seed=0)
    attribution = attribute_session(session)
    names = ("left, or west", 'say "right"')  # action names that need quoting
    table = tmp_path / "m.csv"
    write_table(table, session.trials, names, attribution=attribution)
    expected = io.StringIO()
    writer = csv.writer(expected, lineterminator="\n")
    writer.writerow(metrics_columns(names))
    for record in session.trials:
        writer.writerow(metrics_row(record, names, attribution=form_pair(attribution, record.trial)))
    assert table.read_bytes() == expected.getvalue().encode()


def test_the_live_snapshot_labels_every_trial_as_the_causal_attribution_does() -> None:
    session = run_session(get_scenario("lapses").with_overrides(n_trials=40), seed=0)
    live = LiveAttribution()
    for record in session.trials:
        called = live.observe(record)
        assert called is None if record.success else called is live.causal[record.trial]
    snapshot = live.live(with_separability=True)
    assert isinstance(snapshot, AttributionSnapshot) and snapshot.labels.shape == (40,)
    # The label is the table's word of the trial (the rule worked out in words by conftest.verdict_cells).
    by_word = {"": TrialLabel.SUCCESS, "user": TrialLabel.USER, "decoder": TrialLabel.DECODER}
    by_word["undetermined"] = TrialLabel.UNDETERMINED
    causal = SessionAttribution(trials=np.arange(1, 41), hindsight={}, causal=live.causal)
    expected = [by_word[verdict_cells(causal, r.trial)[1]] for r in session.trials]
    np.testing.assert_array_equal(snapshot.labels, expected)
    assert TrialLabel.UNDETERMINED in expected and TrialLabel.DECODER in expected  # the session has both
    assert snapshot.user_failures == expected.count(TrialLabel.USER)
    assert snapshot.decoder_failures == expected.count(TrialLabel.DECODER)
    assert snapshot.undetermined_failures == expected.count(TrialLabel.UNDETERMINED)
    wins = sum(r.success for r in session.trials)
    not_user = snapshot.decoder_failures + snapshot.undetermined_failures
    assert snapshot.decoder_success == wins / (wins + not_user)
    assert 0.0 <= snapshot.separability <= 1.0


def test_a_runs_causal_verdicts_are_the_sessions_causal_form(monkeypatch: pytest.MonkeyPatch) -> None:
    """What a run shows as it goes (the ``AttributionObserver`` every command uses, one trial at a time) is the causal
    form ``attribute_session`` gives the whole session, verdict for verdict (eight targets: the mixture's classes
    are the task's from the first trial): each failure judged at its trial when an observer reads it then
    (``judge_each_trial``), else with its block, the same verdicts at the end for fewer judgements."""
    from app.analysis.attribution.fits import CausalMixture

    session = run_session(get_scenario("cortex-center-out").with_overrides(n_trials=150), seed=2)
    expected = attribute_session(session)
    assert sum(a.determined for a in expected.causal.values()) >= 40  # judged verdicts, not the undetermined start
    judgements = {}
    original, calls = CausalMixture.observe_block, []
    monkeypatch.setattr(CausalMixture, "observe_block", lambda *a, **k: calls.append(1) or original(*a, **k))
    for immediate in (True, False):
        calls.clear()
        who = AttributionObserver()
        if immediate:
            who.judge_each_trial()
        for record in session.trials:
            who.observe(Step(record, session.decoder, session))
            # a success has none; a failure has its verdict now, or (deferred) when its block is learnt
            assert who.causal is None if record.success else (who.causal is not None or not immediate)
        if immediate:
            assert who.who.causal == expected.causal
        final = who.final(session)
        assert final.causal == expected.causal and final.hindsight == expected.hindsight
        judgements[immediate] = len(calls)
    assert judgements[False] < judgements[True]


def test_recorder_messages_cross_the_process_boundary_whole() -> None:
    # Messages to the recorder process are pickled through a pipe: every field must come back as sent.
    session = run_session(get_scenario("paper-exp1").with_overrides(n_trials=3), seed=0)
    record = session.trials[-1]
    live = LiveAttribution()
    for r in session.trials:
        live.observe(r)
    for message in (
        TrialMessage(record, None, motion_stride=6, attribution=live.live(with_separability=False)),
        SummaryMessage("# done", trial=3),
        CloseMessage(),
    ):
        back = pickle.loads(pickle.dumps(message))
        assert type(back) is type(message)
    back = pickle.loads(pickle.dumps(TrialMessage(record, None, 6, live.live(with_separability=False))))
    assert back.motion_stride == 6 and back.record.trial == 3 and back.record.events == record.events
    np.testing.assert_array_equal(back.record.motions[0].joint_angles_rad, record.motions[0].joint_angles_rad)
    np.testing.assert_array_equal(back.attribution.labels, live.live(with_separability=False).labels)


def test_the_summary_tells_undetermined_verdicts_from_verdicts() -> None:
    session = run_session(get_scenario("lapses"), seed=0)
    attribution = attribute_session(session)
    undetermined = [t for t in attribution.causal if verdict_cells(attribution, t)[1] == "undetermined"]
    assert any(not attribution.causal[t].determined for t in undetermined)  # the first: too few reference states
    text = summary_markdown(session, attribution)
    assert f"undetermined {len(undetermined)} (undetermined = too little data" in text
    rows = {int(line.split("|")[1]): line for line in text.splitlines() if line.startswith("| ") and "---" not in line
            and not line.startswith("| trial")}  # fmt: skip
    assert all(rows[t].split("|")[4].strip() == "undetermined" for t in undetermined)
    assert all("(" in rows[t].split("|")[4] for t in rows if t not in undetermined)  # a verdict and its confidence
