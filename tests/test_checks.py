"""Tests of ``checks``: one rule and one message per kind of value, wherever the value is given."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from app.analysis.attribution import causal_attributor
from app.cli.main import main
from app.experiment.scenarios import Scenario
from app.recordings import NWBOptions
from checks import check_choice, check_int, check_real, check_share, parse_int, parse_real, require
from decoder import QKTD
from sim import LapseConfig, PopulationConfig


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: check_real("h", 0.0, low=0.0, low_open=True), "h must be > 0, got 0"),
        (lambda: check_real("h", -1, low=0.0), "h must be >= 0, got -1"),
        (lambda: check_real("h", 2.5, high=1.0), "h must be <= 1, got 2.5"),
        (lambda: check_real("h", 1.0, low=0.0, high=1.0, high_open=True), "h must be in [0, 1), got 1"),
        (lambda: check_real("h", float("nan")), "h must be finite, got nan"),
        (lambda: check_real("h", "wide"), "h must be a number, got 'wide'"),
        (lambda: check_real("h", True), "h must be a number, got True"),
        (lambda: check_int("n", 1.5, low=1), "n must be an integer, got 1.5"),
        (lambda: check_int("n", 0, low=0, low_open=True), "n must be > 0, got 0"),
        (lambda: check_share("share", 1.25), "share must be in [0, 1], got 1.25"),
        (lambda: check_choice("form", "later", ("hindsight", "causal")), "form must be one of ('hindsight', 'causal')"),
        (lambda: require(False, "max_rate_hz", 3.0, "> 24"), "max_rate_hz must be > 24, got 3.0"),
        (lambda: parse_real("x"), "expected a number, got 'x'"),
        (lambda: parse_int("2.5"), "expected a whole number, got '2.5'"),
        (lambda: parse_int("0", low=0, low_open=True), "must be > 0, got 0"),
    ],
)
def test_messages_name_the_parameter_the_rule_and_the_value(call, message: str) -> None:
    with pytest.raises(ValueError) as caught:
        call()
    assert str(caught.value).startswith(message)


def test_good_values_come_back_in_their_canonical_type() -> None:
    assert check_real("x", np.float32(0.5), low=0.0) == 0.5 and type(check_real("x", 3)) is float
    assert check_int("n", np.int64(4), low=1) == 4 and type(check_int("n", np.int64(4))) is int
    assert parse_real("1e-3", low=0.0, low_open=True) == 1e-3 and parse_int("+7", low=0) == 7
    assert check_share("share", 0) == 0.0 and check_choice("form", "causal", ("hindsight", "causal")) == "causal"


def test_the_same_bad_value_gets_the_same_message_everywhere(tmp_path, capsys) -> None:
    with pytest.raises(ValueError) as decoder_error:
        QKTD(n_actions=2, step_size=0.0)
    assert str(decoder_error.value) == "step_size must be > 0, got 0"
    with pytest.raises(SystemExit) as exit_:  # argparse's own usage error
        main(["run", "--step-size", "0", "--headless", "--metrics", str(tmp_path / "m.csv")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "argument --step-size: must be > 0, got 0" in err
    with pytest.raises(ValueError, match=r"^untuned_share must be in \[0, 1\], got 2$"):
        PopulationConfig(untuned_share=2.0)
    with pytest.raises(ValueError, match=r"^fano_factor must be >= 1 \(1 = Poisson\), got 0.5$"):
        PopulationConfig(fano_factor=0.5)
    with pytest.raises(ValueError, match=r"^wrong_target_share must be in \[0, 1\], got -0.1$"):
        LapseConfig(wrong_target_share=-0.1)
    with pytest.raises(ValueError, match=r"^window_secs must be > 0, got 0$"):
        NWBOptions(window_secs=0.0)
    with pytest.raises(ValueError, match=r"^time_constant_trials must be > 0, got -1$"):
        causal_attributor(time_constant_trials=-1.0)
    with pytest.raises(ValueError, match=r"^n_trials must be > 0, got 0$"):
        Scenario(name="x", summary="", purpose="", n_trials=0)
    with pytest.raises(ValueError, match=r"^target_counts must be one count per target \(2 targets\)"):
        Scenario(name="x", summary="", purpose="", n_trials=3, target_counts=(1, 1, 1))
    with pytest.raises(ValueError, match=r"^task must be one of \('two-target', 'center-out', 'replay'\)"):
        Scenario(name="x", summary="", purpose="", task="maze")


def _modules_after(code: str) -> set[str]:
    """The top-level packages a fresh interpreter has imported after running ``code``."""
    script = f"import sys\n{code}\nprint(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    return set(result.stdout.split())


def test_checks_import_nothing_but_the_standard_library() -> None:
    loaded = _modules_after("import checks")
    assert not loaded & {"numpy", "torch", "gymnasium", "app", "sim", "decoder"}


def test_the_command_line_parses_without_heavy_imports() -> None:
    # Building the parser imports neither the scenario presets (sim, gymnasium, numpy) nor the decoder (torch);
    # a run's flags are checked with ``checks``, and naming a scenario loads the presets only.
    assert not _modules_after("from app.cli.main import build_parser; build_parser().parse_args(['scenarios'])") & {
        "numpy",
        "gymnasium",
        "sim",
        "torch",
    }
    run = "['run', '--scenario', 'lapses', '--step-size', '0.2', '--kernel-size', 'adaptive', '--epsilon', '0.1']"
    loaded = _modules_after(f"from app.cli.main import build_parser; build_parser().parse_args({run})")
    assert "sim" in loaded and not loaded & {"torch", "rerun", "sklearn", "decoder.registry", "decoder.qktd"}
