"""Each decoder declares its hyperparameters once (``decoder.params``, ``decoder.specs``): the constructors, the
command line's flags and the study's grid keys all read the declarations, with one grammar per kind of value;
a decoder registered with ``register_decoder`` works everywhere (flags, grid keys, ``make_decoder``, Ray workers)."""

from __future__ import annotations

import argparse
import inspect
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from app.cli.decoder_args import decoder_overrides
from app.cli.errors import UsageError
from app.cli.main import build_parser, main
from app.experiment.loop import make_decoder as scenario_decoder
from app.experiment.scenarios import PAPER_DECODER, get_scenario, merge_decoder_settings
from app.study.spec import SpecError, decoder_settings, spec_from_args
from decoder import DECODERS, LinearQ, make_decoder
from decoder.base import OnlineDecoder, check_int
from decoder.names import decoder_names, decoder_spec, register_decoder, unregister_decoder
from decoder.params import CHOICE, INT, KERNEL_SIZE, LAYER_SIZES, REAL, TEXT, Param
from decoder.specs import BUILTIN_SPECS

DECODER_COMMANDS = ("run", "replay", "live", "report")


def declared_flags(specs=BUILTIN_SPECS) -> set[str]:
    return {param.name for spec in specs for param in spec.params if param.flag}


def decoder_dests(command: str) -> set[str]:
    """The dests of the decoder flag group of ``rlbmi COMMAND``."""
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    groups = [g for g in commands.choices[command]._action_groups if (g.title or "").startswith("decoder")]
    assert len(groups) == 1
    return {action.dest for action in groups[0]._group_actions}


# ------------------------------------------------------------------ the declarations
GOOD: dict[str, list[tuple[Any, Any]]] = {
    REAL: [("0.25", 0.25), (0.25, 0.25), (1, 1.0)],
    INT: [("3", 3), (3, 3), ("+7", 7)],
    KERNEL_SIZE: [("adaptive", "adaptive"), ("2.5", 2.5), (5, 5.0)],
    LAYER_SIZES: [("16", (16,)), ("32x16", (32, 16)), (16, (16,)), ([32, 16], (32, 16)), ((8,), (8,))],
    TEXT: [("cpu", "cpu")],
}
BAD: dict[str, list[tuple[Any, str]]] = {
    REAL: [("wide", "expected a number, got 'wide'"), ("nan", "must be finite"), (True, "must be a number")],
    INT: [("2.5", "expected a whole number, got '2.5'"), (1.5, "must be an integer"), (True, "must be an integer")],
    KERNEL_SIZE: [("-1", "must be a number > 0 or 'adaptive', got '-1'"), ("wide", "or 'adaptive'"),
                  (1e-160, "(its square underflows)"), (0, "must be a number > 0")],
    LAYER_SIZES: [("4,3", "expected layer sizes such as 16 or 32x16"), ([32, 0], "expected layer sizes"),
                  ([], "expected layer sizes"), ("x", "expected layer sizes"), ([True], "expected layer sizes")],
    TEXT: [(3, "must be text")],
    CHOICE: [("bogus", "must be one of"), (1, "must be one of")],
}  # fmt: skip


@pytest.mark.parametrize("param", [p for spec in BUILTIN_SPECS for p in spec.params], ids=lambda p: p.name)
def test_every_declared_param_parses_its_forms_and_refuses_bad_ones(param: Param) -> None:
    assert param.parse(param.default) == param.parse(param.describe_default() if param.default is not None else None)
    if param.kind == CHOICE:
        for choice in param.choices:
            assert param.parse(choice) == param.check(choice) == choice
    for given, expected in GOOD.get(param.kind, []):
        low = param.low if param.low is not None else -np.inf
        if param.kind in (REAL, INT) and not low <= expected <= (param.high if param.high is not None else np.inf):
            continue
        assert param.parse(given) == expected and type(param.parse(given)) is type(expected)
    for given, message in BAD[param.kind]:
        with pytest.raises(ValueError) as parsed:
            param.parse(given)
        assert message in str(parsed.value) and "\n" not in str(parsed.value)
        assert not str(parsed.value).startswith(param.name)  # the caller names the flag or the key
        if not isinstance(given, str) or param.kind in (CHOICE, TEXT):
            with pytest.raises(ValueError, match=rf"^{param.name}[ :]"):  # the constructor's message names it
                param.check(given)


def test_bounds_and_the_step_size_limit() -> None:
    qktd, linear = decoder_spec("qktd"), decoder_spec("linear")
    with pytest.raises(ValueError, match=r"^must be > 0, got 0$"):
        qktd.param("step_size").parse("0")
    with pytest.raises(ValueError, match=r"^must be in \(0, 2\): larger steps make Q grow without bound, got 3$"):
        qktd.param("step_size").parse(3)
    with pytest.raises(ValueError, match=r"^step_size must be in \(0, 2\): the normalized step diverges at 2"):
        LinearQ(n_actions=2, step_size=2.0)
    with pytest.raises(ValueError, match=r"^must be in \[0, 1\], got 1.5$"):
        linear.param("discount").parse("1.5")
    with pytest.raises(ValueError, match=r"^must be in \(0, 1\], got 0$"):
        qktd.param("epsilon_decay").parse(0)
    assert qktd.param("epsilon_decay_every").parse("0") == 0 and qktd.param("seed").parse(None) is None


@pytest.mark.parametrize("spec", BUILTIN_SPECS, ids=lambda s: s.name)
def test_each_decoder_carries_its_declaration_and_it_is_its_constructor(spec) -> None:
    cls = DECODERS[spec.name]
    assert cls.hyperparameters == spec.params and cls.label == spec.label and cls.name == spec.name
    signature = inspect.signature(cls.__init__).parameters
    assert tuple(p for p in signature if p not in ("self", "n_actions")) == spec.names
    for param in spec.params:
        if param.kind != TEXT and param.name != "dtype":
            assert signature[param.name].default == param.default, param.name
    assert set(make_decoder(spec.name, n_actions=2).get_params()) - {"n_actions"} == set(spec.names)


# ------------------------------------------------------------------ generated from them
@pytest.mark.parametrize("command", DECODER_COMMANDS)
def test_the_cli_flags_are_the_union_of_the_declarations(command: str) -> None:
    assert decoder_dests(command) == {"decoder"} | declared_flags()


def test_the_study_grid_keys_are_the_declarations() -> None:
    assert set(decoder_settings()) == {"decoder"} | declared_flags()


def test_one_grammar_for_the_flag_and_the_grid() -> None:
    args = build_parser().parse_args(["run", "--decoder", "mlp", "--hidden-sizes", "32x16", "--step-size", "0.1"])
    assert decoder_overrides(args) == {"decoder": "mlp", "hidden_sizes": (32, 16), "step_size": 0.1}
    spec = spec_from_args(
        scenarios=["paper-exp1"], recordings=[], seeds="0", grid=["decoder=mlp", "hidden_sizes=16,32x16"]
    )
    assert spec.grid[1] == ("hidden_sizes", ((16,), (32, 16)))
    with pytest.raises(SpecError, match=r"^grid key 'hidden_sizes': expected layer sizes such as 16 or 32x16"):
        spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0", grid=["hidden_sizes=32-16"])


def test_a_flag_or_value_the_decoder_does_not_declare_is_one_line(capsys) -> None:
    assert main(["run", "--decoder", "linear", "--quantization", "1", "--headless"]) == 2
    assert capsys.readouterr().err.strip() == "rlbmi run: error: --quantization does not apply to the linear decoder"
    assert main(["run", "--decoder", "linear", "--normalization", "minmax", "--headless"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--normalization minmax: must be one of ('none', 'zscore')" in err and "linear decoder" in err
    with pytest.raises(SystemExit):
        main(["run", "--hidden-sizes", "4,3", "--headless"])
    assert "argument --hidden-sizes: expected layer sizes such as 16 or 32x16, got '4,3'" in capsys.readouterr().err


# ------------------------------------------------------------------ one merge of the settings
def write_npz(path: Path, *, n: int = 12) -> Path:
    rng = np.random.default_rng(0)
    targets = np.arange(n) % 2
    rates = 10.0 + 8.0 * (np.arange(6)[None, :] < 3) * (targets[:, None] == 0)
    np.savez(path, states=rng.poisson(rates).astype(np.float64), targets=np.array(["A", "B"])[targets])
    return path


def test_replay_naming_the_default_decoder_runs(tmp_path: Path, capsys) -> None:
    data = write_npz(tmp_path / "r.npz")
    assert main(["replay", str(data), "--decoder", "qktd", "--headless"]) == 0, capsys.readouterr().err
    assert main(["replay", str(data), "--decoder", "qktd", "--protocol", "lab2022", "--epochs", "2", "--headless"]) == 0
    assert main(["replay", str(data), "--decoder", "linear", "--epsilon", "0.1", "--headless"]) == 0


def test_live_settings_of_another_decoder_are_the_ones_it_takes() -> None:
    from app.live.session import LiveConfig, describe_live, live_scenario

    config = LiveConfig(neural="n", markers="m", decoder={"decoder": "linear"})
    scenario = live_scenario(config, ("A", "B"))
    assert scenario.decoder == {"discount": 1.0, "trace_decay": 0.0, "epsilon": 0.0, "decoder": "linear"}
    assert isinstance(scenario_decoder(scenario, 0, 2), LinearQ)
    assert "linear value function" in describe_live(config, scenario) and "KTD" not in describe_live(config, scenario)
    assert merge_decoder_settings(PAPER_DECODER, {}) == PAPER_DECODER
    assert get_scenario("paper-exp1").with_overrides(decoder={"decoder": "linear"}).decoder == scenario.decoder


# ------------------------------------------------------------------ a registered decoder works everywhere
class BiasQ(OnlineDecoder):
    """A toy decoder: Q(x, a) = b_a, one learned bias per action whatever the state, from b_a = prior on by
    b_a += eta (r - b_a); its eta has no upper bound (unlike the built-in decoders')."""

    name = "toy"
    label = "toy bias"

    def __init__(self, *, n_actions: int, prior: float = 0.0, step_size: float = 0.5, seed: int | None = None):
        self.n_actions = check_int("n_actions", n_actions, low=1)
        self.prior, self.step_size = TOY_PARAMS[0].check(prior), TOY_PARAMS[1].check(step_size)
        self.seed = TOY_PARAMS[2].check(seed)
        self._dim, self._rng, self._n_states = None, self._new_rng(self.seed), 0
        self._bias = np.full(n_actions, self.prior)

    def get_params(self) -> dict[str, Any]:
        return {"n_actions": self.n_actions, "prior": self.prior, "step_size": self.step_size, "seed": self.seed}

    def _q(self, x: np.ndarray) -> np.ndarray:
        return self._bias.copy()

    def q_values(self, states: Any) -> np.ndarray:
        return np.tile(self._bias, (self._as_states(states).shape[0], 1))

    def update(self, state: Any, action: int, reward: float) -> float:
        x, action, reward = self._as_state(state), self._check_action(action), self._check_reward(reward)
        self._dim, delta = x.shape[0], reward - self._bias[action]
        self._bias[action] += self.step_size * delta
        self._n_states += 1
        return float(delta)

    def learn_step(self, state: Any, action: int, reward: float, *, next_state: Any = None, terminal: bool) -> float:
        x, action, reward, _ = self._check_step(state, action, reward, next_state, terminal)
        return self.update(x, action, reward)

    def _learned_state(self) -> dict[str, Any]:
        return {"bias": self._bias.tolist(), "n_states": self._n_states}

    def _load_learned_state(self, state: dict[str, Any]) -> None:
        self._bias, self._n_states = np.array(state["bias"], dtype=float), int(state["n_states"])


TOY_PARAMS = (
    Param("prior", REAL, 0.0, "every action's value before any trial"),
    Param("step_size", REAL, 0.5, "eta > 0, the bias's step size", low=0.0, low_open=True),
    Param("seed", INT, None, "seed of the exploration generator", low=0, flag=False),
)


@pytest.fixture
def toy():
    register_decoder("toy", BiasQ, params=TOY_PARAMS, label="toy bias", description="a toy: one bias per action")
    yield BiasQ
    unregister_decoder("toy")
    assert "toy" not in decoder_names()


def test_a_registered_decoder_has_its_flag_and_is_built(toy, capsys) -> None:
    assert decoder_dests("run") == {"decoder", "prior"} | declared_flags()
    args = build_parser().parse_args(["run", "--decoder", "toy", "--prior", "0.25", "--step-size", "3"])
    assert decoder_overrides(args) == {"decoder": "toy", "prior": 0.25, "step_size": 3.0}
    with pytest.raises(UsageError, match=r"^--prior does not apply to the qktd decoder$"):
        decoder_overrides(build_parser().parse_args(["run", "--prior", "0.25"]))
    # --step-size takes what any decoder takes; the decoder named (here the default, Q-KTD) its own values only.
    with pytest.raises(UsageError, match=r"^--step-size 3.0: must be in \(0, 2\): larger .* for the qktd decoder$"):
        decoder_overrides(build_parser().parse_args(["run", "--step-size", "3"]))
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--decoder", "toy", "--prior", "nan"])
    assert "argument --prior: must be finite, got nan" in capsys.readouterr().err
    built = make_decoder("toy", n_actions=3, prior=0.25)
    assert isinstance(built, toy) and built.q_of([1.0]).tolist() == [0.25] * 3 and DECODERS["toy"] is toy
    assert main(["run", "--decoder", "toy", "--prior", "0.25", "--trials", "4", "--headless"]) == 0


def test_a_registered_decoder_is_a_grid_key_and_runs_in_a_study_worker(toy) -> None:
    from app.study.worker import StudyWorker

    spec = spec_from_args(
        scenarios=["paper-exp1"], recordings=[], seeds="0", grid=["decoder=toy", "step_size=0.2,3", "trials=4"]
    )
    assert [c.label for c in spec.conditions] == [
        "decoder=toy step_size=0.2 trials=4",
        "decoder=toy step_size=3.0 trials=4",
    ]
    results = [StudyWorker().run(task) for task in spec.tasks()]
    assert [r.run["status"] for r in results] == ["ok", "ok"]
    with pytest.raises(SpecError, match=r"grid condition 'prior=0\.2': the qktd decoder has no parameter prior"):
        spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0", grid=["prior=0.2"])
    with pytest.raises(SpecError, match=r"^grid condition 'step_size=3\.0': step_size must be in \(0, 2\)"):
        spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0", grid=["step_size=3"])


def test_a_registered_decoder_travels_to_another_process_by_value(toy, tmp_path: Path) -> None:
    from ray import cloudpickle

    from app.study.execute import plugins_for_workers

    payload = cloudpickle.dumps(plugins_for_workers())
    code = (
        "import pickle, sys; from decoder.names import install_plugins; "
        "install_plugins(pickle.loads(sys.stdin.buffer.read())); from decoder import make_decoder; "
        "d = make_decoder('toy', n_actions=2, step_size=0.3); d.update([1.0, 2.0], 1, 1.0); print(d.q_of([0.0, 0.0]))"
    )
    done = subprocess.run([sys.executable, "-c", code], input=payload, capture_output=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr.decode()
    assert done.stdout.decode().split() == ["[0.", "0.3]"]
    assert pickle.loads(payload)["toy"][1] == decoder_spec("toy")


@pytest.mark.slow
def test_a_registered_decoder_runs_on_ray_workers(toy, tmp_path: Path) -> None:
    from app.study.execute import run_study
    from app.study.results import StudyDir

    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0-1", grid=["decoder=toy", "trials=4"])
    outcome = run_study(spec, StudyDir(tmp_path / "study"), workers=1, progress=False)
    assert (outcome.finished, outcome.failed) == (2, 0)
    runs = pd.read_parquet(StudyDir(tmp_path / "study").runs_path)
    assert runs["status"].tolist() == ["ok", "ok"]


# ------------------------------------------------------------------ the toy through every command
def test_a_registered_decoder_runs_through_every_command(toy, tmp_path: Path, monkeypatch, capsys) -> None:
    """The toy decoder, registered in this file and nowhere else, through run, replay (one pass and epochs with a
    held-out split), compare, report: each exits 0 and writes what it promises, naming the toy."""
    monkeypatch.chdir(tmp_path)
    data = write_npz(tmp_path / "s.npz", n=16)
    toy_flags = ["--decoder", "toy", "--prior", "0.1", "--headless"]
    assert main(["run", "--scenario", "paper-exp1", "--trials", "6", *toy_flags, "--metrics", "run.csv"]) == 0
    assert main(["replay", str(data), *toy_flags, "--metrics", "replay.csv", "--save", "replay.rrd"]) == 0
    epochs = ["--epochs", "2", "--test-fraction", "0.25", "--summary", "summary.csv", "--metrics", "epochs.csv"]
    assert main(["replay", str(data), *toy_flags, *epochs]) == 0
    assert main(["compare", "--decoders", "toy,qktd", "--recording", str(data), "--headless", "--out", "cmp"]) == 0
    assert main(["report", "--replay", str(data), "--decoder", "toy", "--grid-size", "16", "--out", "fig"]) == 0
    out = capsys.readouterr().out
    assert "toy bias" in out  # the comparison's table names it by its declared label
    run = pd.read_csv("run.csv")
    assert len(run) == 6 and run.n_centers.isna().all()  # a decoder without centres: the column left empty
    assert len(pd.read_csv("replay.csv")) == 16 and Path("replay.rrd").stat().st_size > 0
    assert set(pd.read_csv("epochs.csv").split) == {"train", "test"} and len(pd.read_csv("summary.csv")) == 4
    assert sorted(p.name for p in Path("cmp").iterdir() if p.suffix == ".csv") and any(Path("fig").glob("*fig3*"))


@pytest.mark.slow
def test_a_registered_decoder_decodes_a_live_stream(toy, tmp_path: Path, monkeypatch, capsys) -> None:
    """The toy decides a live session (``rlbmi stream`` of a scenario in another process, LSL on loopback)."""
    from app.live.config import write_machine_config

    # liblsl reads its configuration once per process: the stream's process is given the one this process uses.
    if "LSLAPICFG" not in os.environ and "pylsl" not in sys.modules:
        config = write_machine_config(tmp_path / "lsl_api.cfg", session_id=f"rlbmi-toy-{tmp_path.name}")
        monkeypatch.setenv("LSLAPICFG", str(config))
    monkeypatch.chdir(tmp_path)
    names = ["--neural", f"toy-n-{tmp_path.name}", "--markers", f"toy-m-{tmp_path.name}"]
    actions = f"toy-a-{tmp_path.name}"
    argv = ["live", *names, "--actions-out", actions, "--decoder", "toy", "--headless", "--connect-secs", "60"]
    with open("stream.log", "w") as log:
        stream = subprocess.Popen(
            [sys.executable, "-m", "app", "stream", "--scenario", "paper-exp1", "--trials", "6", "--speed", "20",
             *names, "--actions", actions, "--wait-secs", "60"],
            stdout=subprocess.DEVNULL, stderr=log,
        )  # fmt: skip
        try:
            assert main([*argv, "--metrics", "live.csv", "--nwb", "live.nwb", "--targets", "A,B"]) == 0
            assert stream.wait(timeout=120) == 0, Path("stream.log").read_text()
        finally:
            if stream.poll() is None:
                stream.kill()
                stream.wait()
    assert "6 trials decided, 0 skipped" in capsys.readouterr().out
    assert len(pd.read_csv("live.csv")) == 6 and Path("live.nwb").stat().st_size > 0
