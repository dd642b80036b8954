"""The per-trial table's one schema: the CSV bytes, the study's typed rows and the report's reader agree with it."""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from conftest import verdict_cells, write_eight_target_npz

from app.analysis.attribution import SessionAttribution, attribute_session
from app.analysis.attribution.verdict import verdict
from app.experiment.loop import run_session
from app.experiment.metrics import metrics_columns, metrics_row, write_metrics, write_table
from app.experiment.records import NO_GROUND_TRUTH, LapseKind, Session, TrialRecord
from app.experiment.replay import replay_session
from app.experiment.scenarios import get_scenario
from app.experiment.table import COLUMNS, column_names
from app.experiment.verdicts import form_pair
from app.recordings import load_recording
from app.study.results import trials_table
from app.study.spec import RunKey
from app.study.worker import RunResult, session_rows, trial_row
from app.viz.report import read_metrics

NAMES = ("left hand", 'say "b"')
"""Action names that need quoting in a CSV cell."""


def _record(trial: int, **fields) -> TrialRecord:
    steps = fields.pop("steps", 1)
    base = dict(
        target=0,
        action=1,
        reward=-1.0,
        success=False,
        td_error=math.nan,
        q=np.array([0.1 + 0.2, -0.0]),
        kernel_size=math.nan,
        n_centers=None,
        lapse=False,
        lapse_kind=NO_GROUND_TRUTH,
        states=np.zeros((steps, 2)),
        actions=np.ones(steps, dtype=np.int64),
        td_errors=np.zeros(steps),
    )
    return TrialRecord(trial=trial, **{**base, **fields})


def _hand_records() -> list[TrialRecord]:
    return [
        _record(1, recorded_success=True),
        _record(
            2,
            target=1,
            reward=1.0,
            success=True,
            td_error=1e-300,
            q=np.array([np.float32(0.1), math.inf]),
            kernel_size=0.5,
            n_centers=7,
            lapse=True,
            lapse_kind=LapseKind.WRONG_TARGET,
            steps=2,
        ),
        _record(
            3, td_error=-2.5, q=np.array([1.0, 2.0]), n_centers=0, lapse_kind=LapseKind.NONE, recorded_success=False
        ),
    ]


HAND_CELLS = SessionAttribution(
    trials=np.array([1, 2, 3]),
    hindsight={1: verdict(1, 0, "hindsight", 0.2), 3: verdict(3, 0, "hindsight", 0.75)},
    causal={1: verdict(1, 0, "causal", 0.3, enough_data=False)},  # too few states: undetermined, p_user the prior
)
"""An attribution fixed by hand: trial 1 the decoder's in hindsight and undetermined causally, trial 3 the user's
in hindsight with no causal form."""
PRIOR = repr(verdict(1, 0, "causal", 0.3, enough_data=False).p_user)

HAND_TABLE = (
    'trial,target,action,reward,success,td_error,q_left hand,"q_say ""b""",kernel_size,n_centers,lapse,lapse_kind,'
    "steps,attribution,attribution_causal,p_user,p_user_causal,recorded_success\n"
    f'1,left hand,"say ""b""",-1.0,0,,0.30000000000000004,-0.0,,,,,1,decoder,undetermined,0.2,{PRIOR},1\n'
    '2,"say ""b""","say ""b""",1.0,1,1e-300,0.10000000149011612,inf,0.5,7,1,wrong_target,2,,,,,\n'
    '3,left hand,"say ""b""",-1.0,0,-2.5,1.0,2.0,,0,0,none,1,user,,0.75,,0\n'
)
"""The table of ``_hand_records``, worked by hand: floats as their exact repr, NaN and None as empty cells, booleans
as 0/1, the lapse cell empty where the trial has no ground truth, the verdicts' words and posteriors."""


def test_the_table_of_records_worked_by_hand(tmp_path) -> None:
    table = tmp_path / "m.csv"
    write_table(table, _hand_records(), NAMES, attribution=HAND_CELLS, recorded=True)
    assert table.read_bytes() == HAND_TABLE.encode()
    without = tmp_path / "without.csv"
    write_table(without, _hand_records(), NAMES, attribution=HAND_CELLS)
    assert without.read_text().splitlines() == [line.rsplit(",", 1)[0] for line in HAND_TABLE.splitlines()]
    assert metrics_columns(NAMES)[-1] == "p_user_causal"
    assert metrics_row(_hand_records()[1], NAMES, recorded=True)[-6:] == ["2", "", "", "", "", ""]


def test_the_typed_rows_of_records_worked_by_hand() -> None:
    first, second, third = (trial_row(r, NAMES, form_pair(HAND_CELLS, r.trial), recorded=True) for r in _hand_records())
    assert first == {
        "trial": 1,
        "target": "left hand",
        "action": 'say "b"',
        "reward": -1.0,
        "success": False,
        "td_error": None,
        "q_left hand": 0.30000000000000004,
        'q_say "b"': -0.0,
        "kernel_size": None,
        "n_centers": None,
        "lapse": None,
        "lapse_kind": None,
        "steps": 1,
        "attribution": "decoder",
        "attribution_causal": "undetermined",
        "p_user": 0.2,
        "p_user_causal": float(PRIOR),
        "recorded_success": True,
    }
    assert {k: second[k] for k in ("td_error", "q_left hand", 'q_say "b"', "n_centers", "lapse", "lapse_kind")} == {
        "td_error": 1e-300,
        "q_left hand": float(np.float32(0.1)),
        'q_say "b"': math.inf,
        "n_centers": 7,
        "lapse": True,
        "lapse_kind": "wrong_target",
    }
    assert (second["attribution"], second["attribution_causal"], second["steps"]) == (None, None, 2)
    assert (second["p_user"], second["p_user_causal"]) == (None, None)
    assert second["recorded_success"] is None and "recorded_success" not in trial_row(
        _hand_records()[0], NAMES, (None, None)
    )
    assert (third["lapse"], third["n_centers"], third["recorded_success"]) == (False, 0, False)
    assert (third["attribution"], third["attribution_causal"], third["p_user"], third["p_user_causal"]) == (
        "user",
        None,
        0.75,
        None,
    )
    for row in (first, second, third):
        assert [type(row[k]) for k in ("trial", "reward", "success", "steps")] == [int, float, bool, int]


def _old_metrics_row(record: TrialRecord, names, *, recorded: bool, attribution: tuple[str, str]) -> list[str]:
    """The metrics row as ``app.experiment.metrics`` wrote it before the schema (kept here as the oracle), with the
    verdicts and posteriors the schema has since gained (``attribution``: the four cells, worked out by
    ``conftest.verdict_cells``)."""

    def number(value: float) -> str:
        return "" if math.isnan(value) else repr(float(value))

    known = record.lapse_kind != NO_GROUND_TRUTH
    row = [
        str(record.trial),
        names[record.target],
        names[record.action],
        number(record.reward),
        str(int(record.success)),
        number(record.td_error),
        *(number(q) for q in record.q),
        number(record.kernel_size),
        "" if record.n_centers is None else str(record.n_centers),
        str(int(record.lapse)) if known else "",
        record.lapse_kind,
        str(record.steps),
        *attribution,
    ]
    if recorded:
        row.append("" if record.recorded_success is None else str(int(record.recorded_success)))
    return row


def _old_table(session: Session, *, recorded: bool) -> bytes:
    attribution = attribute_session(session)
    names = session.action_names
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(metrics_columns(names, recorded=recorded))
    for record in session.trials:
        cells = verdict_cells(attribution, record.trial)
        writer.writerow(_old_metrics_row(record, names, recorded=recorded, attribution=cells))
    return out.getvalue().encode()


def _sessions(tmp_path: Path) -> dict[str, Session]:
    eight = write_eight_target_npz(tmp_path / "eight.npz", trials=16, labels=["a/b", "left hand", *"CDEFGH"])
    rng = np.random.default_rng(1)
    outcomes = tmp_path / "outcomes.npz"
    np.savez(
        outcomes,
        states=rng.normal(5.0, 1.0, (20, 6)),
        targets=np.array(["A", "B"] * 10),
        outcomes=rng.random(20) < 0.5,
    )
    return {
        "paper-exp1": run_session(get_scenario("paper-exp1").with_overrides(n_trials=25), seed=0),
        "lapses": run_session(get_scenario("lapses").with_overrides(n_trials=30), seed=2),
        "center-out-4": run_session(get_scenario("center-out-4").with_overrides(n_trials=10), seed=1),
        "mlp": run_session(get_scenario("paper-exp1").with_overrides(n_trials=12, decoder={"decoder": "mlp"}), seed=3),
        "eight targets": replay_session(load_recording(eight), seed=0),
        "recorded outcomes": replay_session(load_recording(outcomes), seed=0),
    }


def test_the_table_of_sessions_is_the_old_writer_s_bytes_and_reads_back(tmp_path) -> None:
    sessions = _sessions(tmp_path)
    assert sessions["mlp"].trials[0].n_centers is None and sessions["recorded outcomes"].trials[0].recorded_success in (
        True,
        False,
    )
    for name, session in sessions.items():
        recorded = any(t.recorded_success is not None for t in session.trials)
        assert recorded == (name == "recorded outcomes")
        table = tmp_path / f"{name}.csv"
        write_metrics(session, table)
        assert table.read_bytes() == _old_table(session, recorded=recorded), name
        series = read_metrics(table)
        assert series.action_names == session.action_names
        np.testing.assert_array_equal(series.trial, [r.trial for r in session.trials])
        np.testing.assert_array_equal(series.target, [r.target for r in session.trials])
        np.testing.assert_array_equal(series.success, [r.success for r in session.trials])
        np.testing.assert_array_equal(series.td_error, [r.td_error for r in session.trials])  # exact, NaN included
        np.testing.assert_array_equal(series.q, np.stack([r.q for r in session.trials]).astype(np.float64))
        known = all(r.lapse_kind != NO_GROUND_TRUTH for r in session.trials)
        if known:
            np.testing.assert_array_equal(series.lapse, [r.lapse for r in session.trials])
        else:
            assert series.lapse is None
        attribution = attribute_session(session)
        cells = [verdict_cells(attribution, r.trial) for r in session.trials]
        assert series.attribution == tuple(c[0] for c in cells)
        assert series.attribution_causal == tuple(c[1] for c in cells)


def test_the_typed_rows_are_the_table_s_cells(tmp_path) -> None:
    for name, session in _sessions(tmp_path).items():
        _, rows = session_rows(session)
        table = tmp_path / f"{name}.csv"
        write_metrics(session, table)
        with open(table, newline="", encoding="utf-8") as file:
            cells = list(csv.DictReader(file))
        assert [list(row) for row in rows] == [list(c) for c in cells], name
        for row, text in zip(rows, cells, strict=True):
            for column, value in row.items():
                if value is None:
                    assert text[column] == "", (name, column)
                elif isinstance(value, bool):
                    assert text[column] == str(int(value)), (name, column)
                elif isinstance(value, float):
                    assert text[column] == repr(value), (name, column)
                else:
                    assert text[column] == str(value), (name, column)


@pytest.mark.parametrize(
    ("column", "cell", "message"),
    [
        ("trial", "1.5", r"row 2: trial '1.5' is not a whole number"),
        ("success", "yes", r"row 2: success 'yes' is not 0 or 1"),
        ("td_error", "big", r"row 2, column 'td_error': 'big' is not a number"),
        ("q_left hand", "x", r"row 2, column 'q_left hand': 'x' is not a number"),
        ("target", "up", r"row 2: target 'up' is none of the actions"),
        ("lapse", "2", r"column 'lapse' must hold 0, 1 or nothing"),
        ("attribution", "me", r"column 'attribution' holds \['me'\]; expected user, decoder, undetermined or ''"),
    ],
)
def test_a_bad_cell_is_one_line_naming_it(tmp_path, column: str, cell: str, message: str) -> None:
    table = tmp_path / "m.csv"
    write_table(table, _hand_records(), NAMES, attribution=HAND_CELLS, recorded=True)
    with open(table, newline="", encoding="utf-8") as file:
        rows = list(csv.DictReader(file))
    rows[0][column] = cell
    with open(table, "w", newline="", encoding="utf-8") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    with pytest.raises(ValueError, match=message) as error:
        read_metrics(table)
    assert "\n" not in str(error.value)


def test_trials_parquet_types_the_union_of_the_runs_columns(tmp_path) -> None:
    sessions = _sessions(tmp_path)
    results = []
    for seed, name in enumerate(("paper-exp1", "eight targets", "recorded outcomes")):
        run, trials = session_rows(sessions[name])
        results.append(RunResult(RunKey(name, "default", seed), run, trials))
    table = trials_table(results)
    f64, i64, text, flag = pa.float64(), pa.int64(), pa.string(), pa.bool_()
    # The union, in order of first appearance (a recording's actions are named by its own labels, here A / B).
    q = ["left", "right", *sessions["eight targets"].action_names, *sessions["recorded outcomes"].action_names]
    assert len(q) == 12 and "left hand" in q and "a/b" in q and q[-2:] == ["A", "B"]
    expected = [
        ("source", text), ("condition", text), ("seed", i64), ("trial", i64), ("target", text), ("action", text),
        ("reward", f64), ("success", flag), ("td_error", f64), *((f"q_{a}", f64) for a in q), ("kernel_size", f64),
        ("n_centers", i64), ("lapse", flag), ("lapse_kind", text), ("steps", i64), ("attribution", text),
        ("attribution_causal", text), ("p_user", f64), ("p_user_causal", f64), ("recorded_success", flag),
    ]  # fmt: skip
    assert [(f.name, f.type) for f in table.schema] == expected
    recorded = table.column("recorded_success").to_pylist()
    assert recorded[:41] == [None] * 41 and recorded[41:] == [t.recorded_success for t in sessions[name].trials]
    assert table.column("q_left hand").to_pylist()[:25] == [None] * 25
    assert table.column("q_left").to_pylist()[25:41] == [None] * 16
    assert trials_table(results[:2]).column_names[-1] == "p_user_causal"  # no recorded outcomes: no column


def test_the_readme_lists_the_schema_s_columns() -> None:
    readme = (Path(__file__).parent.parent / "README.md").read_text(encoding="utf-8")
    listed = re.search(r"`--metrics` writes one row per trial: `([^`]*)`", readme).group(1)
    names = [name.strip() for name in listed.split(",")]
    assert names == [n.replace("<action>", "<action>...") for n in column_names(("<action>",))]
    optional = re.search(r"outcomes adds `([^`]*)`", readme).group(1)
    assert [optional] == [c.name for c in COLUMNS if c.optional]
