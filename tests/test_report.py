"""Tests of app.viz.report and ``rlbmi report``: the paper's Figures 2 and 3 as PNG files and the summary table."""

from __future__ import annotations

import csv
import re

import numpy as np
import pytest
from conftest import verdict_cells, write_eight_target_npz
from matplotlib import image
from matplotlib.colors import to_hex

from app.analysis.attribution import attribute_session
from app.analysis.projection import ProjectionTracker, axis_ticks
from app.cli.main import main
from app.experiment.loop import run_session
from app.experiment.metrics import write_metrics
from app.experiment.scenarios import SCENARIOS
from app.recordings import load_recording
from app.runs.report import write_report
from app.viz import styles
from app.viz.report import (
    FIGURE3_NEEDS_SESSION,
    figure3,
    read_metrics,
    series_from_session,
    summary_table,
)
from decoder import QKTD

TRIAL = 40


def titled_axes(fig) -> list[str]:
    """Titles of the panels (colorbars have none)."""
    titles = []
    for ax in fig.axes:
        title = " ".join(t for t in (ax.get_title("left"), ax.get_title(), ax.get_title("right")) if t)
        if title:
            titles.append(title)
    return titles


def assert_not_blank(path) -> None:
    pixels = image.imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 200 and pixels.shape[1] > 300
    assert float(pixels[..., :3].std()) > 0.05, f"{path} looks blank"


@pytest.fixture(scope="module")
def session_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    report = write_report(out_dir=out, scenario=SCENARIOS["lapses"], seed=0, trial=TRIAL, grid_size=48)
    return report, out


def test_figures_from_a_session_are_laid_out_like_the_papers(session_report) -> None:
    report, out = session_report
    assert [p.name for p in report.paths] == ["lapses-seed0-fig2.png", f"lapses-seed0-fig3-trial{TRIAL}.png"]
    for path in report.paths:
        assert path.parent == out
        assert_not_blank(path)
    assert report.messages == ()

    # Figure 2: success index, TD error and Q values, stacked on one trial axis.
    fig2 = report.figures["figure2"]
    titles = titled_axes(fig2)
    assert len(fig2.axes) == 3 and len(titles) == 3
    assert "success" in titles[0] and "TD error" in titles[1] and "Q values" in titles[2]
    shared = fig2.axes[0].get_shared_x_axes()
    assert shared.joined(fig2.axes[0], fig2.axes[1]) and shared.joined(fig2.axes[0], fig2.axes[2])
    assert fig2.axes[0].get_xlim() == pytest.approx((0.5, 100.5))

    # Figure 3: one Q contour panel per action, then the policy, each with the states and the failures marked.
    fig3 = report.figures["figure3"]
    titles = titled_axes(fig3)
    assert titles[:2] == ["(a) Q(x, a = left)", "(b) Q(x, a = right)"]
    assert re.fullmatch(r"\(c\) policy argmax_a Q, agreement \d+% \(conditional\)", titles[2]), titles[2]
    for ax in (a for a in fig3.axes if a.get_title()):  # the axes name their component and its share, with ticks
        assert re.fullmatch(r"PC 1 \(\d+% var\)", ax.get_xlabel()) and re.fullmatch(
            r"PC 2 \(\d+% var\)", ax.get_ylabel()
        )
        assert [t.get_text() for t in ax.get_xticklabels()] == list(axis_ticks(*ax.get_xlim())[1])
    session = run_session(SCENARIOS["lapses"], seed=0)
    failed = sum(not r.success for r in session.trials[:TRIAL])
    for ax in (a for a in fig3.axes if a.get_title()):
        states = sum(len(c.get_offsets()) for c in ax.collections if c.get_zorder() == 3)
        marked = sum(len(c.get_offsets()) for c in ax.collections if c.get_zorder() == 4)
        assert (states, marked) == (TRIAL - failed, failed)
        assert len([t for t in ax.texts if t.get_text() in ("U", "D", "?")]) == failed  # each failure's verdict
    assert f"trial {TRIAL}" in fig3.texts[0].get_text()


def test_the_summary_table_says_who_failed(session_report) -> None:
    report, _ = session_report
    lines = report.summary.splitlines()
    assert lines[0] == "lapses seed 0: 100 trials"
    assert "user" in lines[1] and "separable" in lines[1]
    assert sum(line.strip().startswith(("1-10", "91-100")) for line in lines) == 2
    # The "all" row against the session re-run independently and attributed here.
    session = run_session(SCENARIOS["lapses"], seed=0)
    attribution = attribute_session(session)
    wins = sum(r.success for r in session.trials)
    # Each form's words by the rule worked out in words (conftest.verdict_cells), counted here.
    cells = [verdict_cells(attribution, r.trial) for r in session.trials]
    hindsight, causal = [c[0] for c in cells], [c[1] for c in cells]
    user, decoder, undetermined = (hindsight.count(w) for w in ("user", "decoder", "undetermined"))
    total = next(line for line in lines if line.strip().startswith("all")).split()
    assert total[:9] == [
        "all",
        f"{wins}/100",
        str(sum(r.lapse for r in session.trials)),
        str(user),
        str(decoder),
        str(undetermined),
        *(str(causal.count(w)) for w in ("user", "decoder", "undetermined")),
    ]
    # decoder ok: success on the trials not blamed on the user (the decoder's and the undetermined)
    assert total[10] == f"{wins / (wins + decoder + undetermined):.2f}"
    assert user + decoder + undetermined == 100 - wins and 0 < user < 100 - wins
    assert "undetermined = too little data to judge" in report.summary  # the rule, in the legend's words
    assert "against the ground-truth lapses: hindsight balanced accuracy" in report.summary


def test_figure2_and_the_table_from_a_metrics_table(tmp_path) -> None:
    session = run_session(SCENARIOS["paper-exp2"], seed=1)
    table = tmp_path / "paper-exp2.csv"
    write_metrics(session, table)
    from_table, from_session = read_metrics(table), series_from_session(session)
    assert from_table.action_names == ("left", "right")
    for name in ("trial", "target", "success", "td_error", "q", "lapse"):
        np.testing.assert_array_equal(getattr(from_table, name), getattr(from_session, name))

    report = write_report(out_dir=tmp_path / "figures", metrics=table)
    assert [p.name for p in report.paths] == ["paper-exp2-fig2.png"]
    assert set(report.figures) == {"figure2"}
    assert report.messages == (FIGURE3_NEEDS_SESSION,)
    assert_not_blank(report.paths[0])
    assert "no attribution columns" not in report.summary  # rlbmi run's table carries them


def test_a_table_without_attribution_columns_says_so(tmp_path) -> None:
    session = run_session(SCENARIOS["paper-exp1"], seed=1)
    table = tmp_path / "old.csv"
    write_metrics(session, table)
    with open(table, newline="") as file:
        rows = list(csv.reader(file))
    drop = {rows[0].index("attribution"), rows[0].index("attribution_causal")}
    with open(table, "w", newline="") as file:
        csv.writer(file, lineterminator="\n").writerows([[c for k, c in enumerate(r) if k not in drop] for r in rows])
    assert "no attribution columns" in summary_table(read_metrics(table))


def test_a_table_with_attribution_columns_is_read_back(tmp_path) -> None:
    session = run_session(SCENARIOS["lapses"], seed=2)
    attribution = attribute_session(session)
    table = tmp_path / "with-attribution.csv"
    write_metrics(session, table)
    series = read_metrics(table)
    cells = [verdict_cells(attribution, r.trial) for r in session.trials]
    assert series.attribution == tuple(c[0] for c in cells)
    assert series.attribution_causal == tuple(c[1] for c in cells)
    assert "no attribution columns" not in summary_table(series)


def test_bad_input_is_a_value_error_naming_the_problem(tmp_path) -> None:
    scenario = SCENARIOS["paper-exp1"]
    with pytest.raises(ValueError, match="give one source"):
        write_report(out_dir=tmp_path)
    with pytest.raises(ValueError, match="give one source"):
        write_report(out_dir=tmp_path, scenario=scenario, metrics=tmp_path / "x.csv")
    for trial in (2, 21):
        with pytest.raises(ValueError, match=r"trial must be a trial number in \[3, 20\]"):
            write_report(out_dir=tmp_path, scenario=scenario, trial=trial)
    with pytest.raises(ValueError, match="projection"):
        write_report(out_dir=tmp_path, scenario=scenario, projection="tsne")
    with pytest.raises(ValueError, match="does not exist"):
        read_metrics(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("trial,target,success\n1,left,1\n")
    with pytest.raises(ValueError, match=r"lacks column\(s\) \['td_error', 'q_<action>'\]"):
        read_metrics(bad)
    bad.write_text("trial,target,success,td_error,q_left,q_right\n1,left,yes,0.0,0.0,0.0\n")
    with pytest.raises(ValueError, match="row 2: success 'yes'"):
        read_metrics(bad)
    with pytest.raises(ValueError, match="Figure 3 needs"):
        write_report(out_dir=tmp_path, metrics=bad, trial=5)
    assert not list(tmp_path.glob("*.png"))  # nothing written on bad input
    # a frame with too few states, and action names that do not match the decoder
    tracker = ProjectionTracker("pca", grid_size=16)
    decoder = QKTD(n_actions=2)
    frame = tracker.step(np.ones(4), target=0, success=False, decoder=decoder, trial=1)
    with pytest.raises(ValueError, match="cannot be drawn at trial 1"):
        figure3(frame, action_names=("left", "right"))
    for k in range(3):
        frame = tracker.step(np.arange(4.0) * k, target=k % 2, success=True, decoder=decoder, trial=k + 2)
    with pytest.raises(ValueError, match="1 action names"):
        figure3(frame, action_names=("left",))


@pytest.mark.slow
def test_rlbmi_report_command(tmp_path, capsys) -> None:
    assert main(["report", "--scenario", "paper-exp1", "--seed", "2", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "paper-exp1 seed 2: 20 trials" in printed
    for name in ("paper-exp1-seed2-fig2.png", "paper-exp1-seed2-fig3-trial20.png"):
        assert f"figure: {tmp_path / name}" in printed
        assert_not_blank(tmp_path / name)

    table = tmp_path / "run.csv"
    assert main(["run", "--scenario", "paper-exp1", "--headless", "--metrics", str(table)]) == 0
    capsys.readouterr()
    assert main(["report", "--metrics", str(table), "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert FIGURE3_NEEDS_SESSION in printed and (tmp_path / "run-fig2.png").is_file()

    assert main(["report", "--metrics", str(table), "--seed", "1"]) == 2
    assert "give one or the other" in capsys.readouterr().err
    assert main(["report", "--scenario", "paper-exp1", "--trial", "99", "--out", str(tmp_path)]) == 2
    assert "trial must be a trial number in [3, 20]" in capsys.readouterr().err


def test_report_of_a_replay_draws_figure3_and_no_accuracy_line(tmp_path, capsys) -> None:
    data = write_eight_target_npz(tmp_path / "eight.npz")
    out = tmp_path / "figures"
    assert main(["report", "--replay", str(data), "--out", str(out), "--grid-size", "16", "--projection", "lda"]) == 0
    printed = capsys.readouterr().out
    for name in ("replay-eight-seed0-fig2.png", "replay-eight-seed0-fig3-trial24.png"):
        assert f"figure: {out / name}" in printed
        assert_not_blank(out / name)
    assert "against the ground-truth" not in printed  # a replay has no ground-truth lapses
    assert "lapses" in printed.splitlines()[1] and " - " in printed.splitlines()[2]  # the lapse cells say unknown
    assert main(["report", "--replay", str(data), "--scenario", "paper-exp1"]) == 2
    assert "--replay draws a recorded session" in capsys.readouterr().err


def test_figure3_of_eight_targets_marks_misses_with_crosses_in_the_target_colour(tmp_path) -> None:
    recording = load_recording(write_eight_target_npz(tmp_path / "eight.npz", trials=16))
    report = write_report(out_dir=tmp_path, replay=recording, grid_size=12)
    fig3 = report.figures["figure3"]
    titles = titled_axes(fig3)
    assert titles[0] == "(a) Q(x, a = T0)" and titles[-1].startswith("(i) policy argmax_a Q") and len(titles) == 9
    colors = [styles.hex_color(c) for c in styles.target_colors(recording.action_names)]
    policy = next(a for a in fig3.axes if a.get_title().startswith("(i)"))
    crosses = [c for c in policy.collections if c.get_zorder() == 4]
    assert crosses  # the first trials fail
    assert {to_hex(c.get_facecolor()[0]) for c in crosses} <= set(colors)
    assert "LDA" not in fig3.texts[0].get_text() and "PCA" in fig3.texts[0].get_text()


def test_read_metrics_checks_trial_numbers_and_columns_and_reads_a_bom(tmp_path) -> None:
    session = run_session(SCENARIOS["paper-exp1"], seed=1)
    table = tmp_path / "run.csv"
    write_metrics(session, table)
    text = table.read_text(encoding="utf-8")
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))  # as a spreadsheet saves it
    np.testing.assert_array_equal(read_metrics(bom).trial, read_metrics(table).trial)
    header, first, second = text.splitlines()[:3]
    cases = {
        "repeats trial": [header, first, first, second],
        "trial 0 is not a trial number": [header, "0" + first[first.index(",") :]],
        "trial -3 is not a trial number": [header, "-3" + first[first.index(",") :]],
        "comes after a later trial": [header, second, first],
        "repeats column": [header + ",trial", *(line + ",1" for line in (first, second))],
        "fewer cells than the header": [header, first.rsplit(",", 2)[0]],
        "more cells than the header": [header, first + ",9"],
    }
    for message, lines in cases.items():
        bad = tmp_path / "bad.csv"
        bad.write_text("\n".join(lines) + "\n", encoding="utf-8")
        with pytest.raises(ValueError, match=message):
            read_metrics(bad)
    bad.write_bytes(b"trial,target\n\xff\xfe\n")
    with pytest.raises(ValueError, match="not UTF-8"):
        read_metrics(bad)
