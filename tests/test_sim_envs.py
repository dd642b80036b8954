"""The Gymnasium environments and the trial protocol they run."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim
from sim.arm import Arm
from sim.envs import CenterOutConfig, CenterOutEnv, TwoTargetEnv
from sim.protocol import (
    ProtocolConfig,
    balanced_target_order,
    led_intervals,
    led_is_on,
    resolve_target_order,
    schedule_trial,
)
from sim.subject import CoadaptationConfig, DriftConfig, LapseConfig, PopulationConfig, SubjectConfig

QUIET = SubjectConfig(
    coadaptation=CoadaptationConfig.constant(1.0),
    lapses=LapseConfig(rate=0.0, mean_run_trials=1.0),
    drift=DriftConfig(sd_hz_per_trial=0.0),
)


@pytest.fixture(scope="module")
def two_target():
    env = TwoTargetEnv()
    yield env
    env.close()


def rollout(env: gym.Env, seed: int, n_trials: int, policy) -> list[tuple]:
    """Obs, reward and the ground truth of each trial of one session."""
    records = []
    obs, info = env.reset(seed=seed)
    for k in range(n_trials):
        if k:
            obs, info = env.reset()
        done = False
        while not done:
            action = policy(k, info)
            next_obs, reward, terminated, truncated, step_info = env.step(action)
            records.append((obs, reward, info, step_info))
            obs, info, done = next_obs, step_info, terminated or truncated
    return records


# -- API ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [sim.TWO_TARGET_ID, sim.CENTER_OUT_ID])
def test_env_checker_passes(env_id: str) -> None:
    env = gym.make(env_id)
    try:
        check_env(env.unwrapped)
    finally:
        env.close()


def test_registered_ids_build_the_envs_with_configs() -> None:
    env = gym.make("rlbmi/TwoTarget-v0", subject=SubjectConfig(population=PopulationConfig(n_neurons=9)))
    try:
        assert isinstance(env.unwrapped, TwoTargetEnv)
        assert env.observation_space.shape == (9,) and env.observation_space.dtype == np.float64
        assert np.all(env.observation_space.low == 0)
        assert env.action_space == gym.spaces.Discrete(2)
    finally:
        env.close()
    env = gym.make("rlbmi/CenterOut-v0", task=CenterOutConfig(n_targets=6))
    try:
        assert isinstance(env.unwrapped, CenterOutEnv) and env.action_space == gym.spaces.Discrete(6)
    finally:
        env.close()


def test_two_target_names_and_info_keys(two_target: TwoTargetEnv) -> None:
    assert two_target.target_labels == ("A", "B") and two_target.action_names == ("left", "right")
    obs, info = two_target.reset(seed=0, options={"target": "B"})
    assert obs in two_target.observation_space
    assert set(info) == {
        "trial",
        "target",
        "target_index",
        "lapse",
        "lapse_kind",
        "intended_target",
        "gain",
        "led",
        "reward_object",
        "events",
    }
    assert (info["target"], info["led"], info["reward_object"]) == ("B", "green", "bead")
    _, reward, terminated, truncated, step_info = two_target.step(1)
    assert terminated and not truncated
    assert set(step_info) - set(info) == {
        "action",
        "action_name",
        "reached_target",
        "success",
        "final_error_m",
        "trajectory",
        "led_intervals",
    }
    assert step_info["action_name"] == "right" and step_info["reached_target"] == "B"
    assert step_info["success"] and reward == 1.0 and step_info["final_error_m"] < 0.01


def test_reward_is_plus_one_only_when_the_arm_reaches_the_assigned_target(two_target: TwoTargetEnv) -> None:
    two_target.reset(seed=1, options={"target": "A"})
    _, reward, _, _, info = two_target.step(0)
    assert reward == 1.0 and info["success"] and info["reached_target"] == "A"
    assert np.linalg.norm(info["trajectory"].final_ee_xyz_m - two_target.arm.target_xyz_m[0]) < 0.01
    two_target.reset(options={"target": "A"})
    _, reward, _, _, info = two_target.step(1)
    assert reward == -1.0 and not info["success"] and info["reached_target"] == "B"
    assert info["final_error_m"] > 0.4


def test_step_order_is_enforced(two_target: TwoTargetEnv) -> None:
    two_target.reset(seed=2)
    two_target.step(0)
    with pytest.raises(RuntimeError, match="reset"):
        two_target.step(0)
    two_target.reset()
    with pytest.raises(ValueError, match="action"):
        two_target.step(2)
    with pytest.raises(ValueError, match="unknown reset option"):
        two_target.reset(options={"speed": 2})
    with pytest.raises(ValueError, match="lapse_kind"):
        two_target.reset(options={"lapse_kind": "asleep"})


@pytest.mark.parametrize("env_factory", [TwoTargetEnv, CenterOutEnv])
def test_step_accepts_exactly_the_actions_gymnasium_contains(env_factory) -> None:
    # step's own fast check of a plain int agrees with Discrete.contains on every kind of action.
    env = env_factory()
    try:
        n = int(env.action_space.n)
        candidates = [-1, 0, 1, n - 1, n, 2**70, True, False, 1.0, "1", None, np.int64(1), np.int32(0), np.uint8(1)]
        candidates += [np.uint64(1), np.int64(n), np.array(1), np.array([1]), np.float64(1.0), np.bool_(True)]
        for action in candidates:
            env.reset(seed=0)
            if env.action_space.contains(action):
                env.step(action)
            else:
                with pytest.raises(ValueError, match="action must be"):
                    env.step(action)
    finally:
        env.close()


# -- sessions -------------------------------------------------------------------------------------------------------


def test_reset_without_seed_continues_the_session() -> None:
    cfg = SubjectConfig(coadaptation=CoadaptationConfig(initial_gain=0.2, max_gain=1.0, learning_trials=10.0))
    with_env = TwoTargetEnv(cfg)
    try:
        _, info = with_env.reset(seed=3)
        subject = with_env.subject
        gains, trials, starts = [], [], []
        for k in range(12):
            if k:
                _, info = with_env.reset()
            with_env.step(info["target_index"])
            gains.append(info["gain"])
            trials.append(info["trial"])
            starts.append(info["events"].trial_start_secs)
            assert with_env.subject is subject
        assert trials == list(range(12))
        assert np.all(np.diff(gains) > 0)  # every trial rewarded: the same subject keeps learning
        assert np.all(np.diff(starts) > 0)
        _, info = with_env.reset(seed=3)
        assert info["trial"] == 0 and with_env.subject is not subject and info["gain"] == pytest.approx(0.2)
        assert info["events"].trial_start_secs == 0.0
        _, info = with_env.reset(options={"new_session": True})
        assert info["trial"] == 0
    finally:
        with_env.close()


def test_same_seed_gives_identical_sessions_and_different_seeds_differ() -> None:
    cfg = SubjectConfig(lapses=LapseConfig(rate=0.3, mean_run_trials=2.0))
    envs = [TwoTargetEnv(cfg, n_trials=40) for _ in range(3)]
    try:

        def policy(k: int, info: dict) -> int:
            return (k * 7 + 3) % 5 % 2

        a, b, c = (rollout(env, seed, 40, policy) for env, seed in zip(envs, (11, 11, 12), strict=True))
        for (obs_a, rew_a, info_a, step_a), (obs_b, rew_b, info_b, step_b) in zip(a, b, strict=True):
            np.testing.assert_array_equal(obs_a, obs_b)
            assert rew_a == rew_b
            for key in ("target", "lapse", "lapse_kind", "intended_target", "gain", "events"):
                assert info_a[key] == info_b[key]
            np.testing.assert_array_equal(step_a["trajectory"].joint_angles_rad, step_b["trajectory"].joint_angles_rad)
            np.testing.assert_array_equal(step_a["trajectory"].link_poses, step_b["trajectory"].link_poses)
            assert step_a["trajectory"] == step_b["trajectory"]
        assert any(r[2]["lapse"] for r in a) and not all(r[2]["lapse"] for r in a)
        assert not np.array_equal(np.array([r[0] for r in a]), np.array([r[0] for r in c]))
        assert [r[2]["target"] for r in a] != [r[2]["target"] for r in c]
    finally:
        for env in envs:
            env.close()


def test_center_out_same_seed_identical() -> None:
    envs = [CenterOutEnv(task=CenterOutConfig(max_steps=6)) for _ in range(2)]
    try:

        def policy(k: int, info: dict) -> int:
            return (info["step"] + k) % 4

        a, b = (rollout(env, 5, 6, policy) for env in envs)
        assert len(a) == len(b)
        for (obs_a, rew_a, _, step_a), (obs_b, rew_b, _, step_b) in zip(a, b, strict=True):
            np.testing.assert_array_equal(obs_a, obs_b)
            assert rew_a == rew_b and step_a["trajectory"] == step_b["trajectory"]
            np.testing.assert_array_equal(step_a["ee_xyz_m"], step_b["ee_xyz_m"])
    finally:
        for env in envs:
            env.close()


def test_explicit_target_order_then_balanced_blocks() -> None:
    env = TwoTargetEnv(targets=["A", "B", "B", 0])
    try:
        labels = [info["target"] for _, _, info, _ in rollout(env, 0, 24, lambda k, info: 0)]
        assert labels[:4] == ["A", "B", "B", "A"]
        assert labels[4:].count("A") == labels[4:].count("B") == 10
        assert env.session_order == ("A", "B", "B", "A")
    finally:
        env.close()


def test_n_trials_gives_a_balanced_seeded_shuffle() -> None:
    env = TwoTargetEnv(n_trials=53)
    try:
        orders = []
        for seed in (0, 1):
            env.reset(seed=seed)
            order = env.session_order
            assert order is not None and order.count("A") == 27 and order.count("B") == 26
            orders.append(order)
        assert orders[0] != orders[1]
        env.reset(seed=0)
        assert env.session_order == orders[0]
        env.reset(seed=0, options={"n_trials": 20})
        assert env.session_order is not None and env.session_order.count("A") == 10
    finally:
        env.close()


def test_forced_lapses_and_engaged_from_start() -> None:
    cfg = SubjectConfig(lapses=LapseConfig(rate=0.5, mean_run_trials=3.0, engaged_from_start=4))
    env = TwoTargetEnv(cfg)
    try:
        infos = [info for _, _, info, _ in rollout(env, 4, 30, lambda k, info: 0)]
        assert not any(i["lapse"] for i in infos[:4]) and any(i["lapse"] for i in infos[4:])
        _, info = env.reset(options={"target": "A", "lapse_kind": "wrong_target"})
        assert info["lapse"] and info["lapse_kind"] == "wrong_target" and info["intended_target"] == "B"
        _, info = env.reset(options={"lapse_kind": "baseline"})
        assert info["lapse"] and info["intended_target"] is None
        _, info = env.reset(options={"lapse_kind": "none"})
        assert not info["lapse"]
    finally:
        env.close()


def test_lapsed_two_target_states_look_like_the_other_target() -> None:
    env = TwoTargetEnv(QUIET)
    try:
        env.reset(seed=6)
        subject = env.subject
        assert subject is not None
        states = {"A": [], "A-lapse": []}
        for k in range(400):
            kind = "wrong_target" if k % 2 else "none"
            obs, _ = env.reset(options={"target": "A", "lapse_kind": kind})
            states["A-lapse" if k % 2 else "A"].append(obs)
        np.testing.assert_allclose(np.mean(states["A"], 0), subject.expected_rates_hz(math.pi), atol=1.0)
        np.testing.assert_allclose(np.mean(states["A-lapse"], 0), subject.expected_rates_hz(0.0), atol=1.0)
    finally:
        env.close()


# -- protocol -------------------------------------------------------------------------------------------------------


def test_event_times_obey_the_protocol(two_target: TwoTargetEnv) -> None:
    records = rollout(two_target, 7, 200, lambda k, info: k % 2)
    events = [info["events"] for _, _, info, _ in records]
    holds = np.array([e.hold_secs for e in events])
    assert np.all((holds >= 0.7) & (holds <= 1.2))
    assert holds.std() > 0.1  # uniform over [0.7, 1.2]: sd 0.144
    for e, (_, _, _, step_info) in zip(events, records, strict=True):
        assert e.window_secs == pytest.approx(2.0) and e.motion_secs == pytest.approx(1.0)
        times = list(e.as_dict().values())
        assert times == sorted(times)
        trajectory = step_info["trajectory"]
        assert trajectory.session_times_secs[0] == pytest.approx(e.motion_start_secs)
        assert trajectory.session_times_secs[-1] == pytest.approx(e.motion_end_secs)
        assert step_info["led_intervals"][0] == (e.led_on_secs, e.motion_end_secs)
    for earlier, later in itertools.pairwise(events):
        assert later.trial_start_secs == earlier.iti_end_secs


def test_schedule_and_led_intervals() -> None:
    config = ProtocolConfig(led_delay_ms=100.0, reward_secs=1.0, blink_hz=2.0)
    events = schedule_trial(config, start_secs=10.0, rng=np.random.default_rng(0))
    assert events.led_on_secs == pytest.approx(events.go_secs + 0.1)
    assert events.iti_end_secs == pytest.approx(events.led_off_secs + config.iti_secs)
    won = events.led_intervals(success=True, blink_hz=2.0)
    lost = events.led_intervals(success=False, blink_hz=2.0)
    assert lost == ((events.led_on_secs, events.outcome_secs),)
    # 2 Hz over a 1 s outcome phase: off 0.25 s, on 0.25 s, twice.
    assert len(won) == 3
    assert won[1][0] == pytest.approx(events.outcome_secs + 0.25)
    assert won[2][1] == pytest.approx(events.led_off_secs)
    assert led_is_on(won, events.go_secs + 0.5) and not led_is_on(won, events.go_secs)
    assert not led_is_on(won, events.outcome_secs + 0.1) and led_is_on(won, events.outcome_secs + 0.3)
    assert not led_is_on(lost, events.outcome_secs + 0.3) and not led_is_on(won, events.led_off_secs + 0.01)
    assert led_intervals(led_on_secs=0, outcome_secs=1, led_off_secs=1, success=True, blink_hz=4) == ((0, 1),)


def test_balanced_order_and_target_resolution() -> None:
    rng = np.random.default_rng(0)
    assert np.bincount(balanced_target_order(53, 2, rng)).tolist() == [27, 26]
    assert np.bincount(balanced_target_order(20, 2, rng)).tolist() == [10, 10]
    assert resolve_target_order(["B", 0, np.int64(1)], ("A", "B")).tolist() == [1, 0, 1]
    for bad in (["C"], [2], [True], []):
        with pytest.raises(ValueError, match="target"):
            resolve_target_order(bad, ("A", "B"))


@pytest.mark.parametrize(
    ("factory", "name"),
    [
        (lambda: ProtocolConfig(hold_min_ms=-1.0), "hold_min_ms"),
        (lambda: ProtocolConfig(hold_min_ms=800.0, hold_max_ms=700.0), "hold_max_ms"),
        (lambda: ProtocolConfig(window_secs=0.0), "window_secs"),
        (lambda: ProtocolConfig(iti_secs=-1.0), "iti_secs"),
        (lambda: CenterOutConfig(n_targets=1), "n_targets"),
        (lambda: CenterOutConfig(step_m=0.0), "step_m"),
        (lambda: CenterOutConfig(max_steps=0), "max_steps"),
        (lambda: TwoTargetEnv(render_mode="human"), "render_mode"),
        (lambda: TwoTargetEnv(targets=["A"], n_trials=3), "targets or n_trials"),
        (lambda: TwoTargetEnv(n_trials=0), "n_trials"),
        (lambda: CenterOutEnv(task=CenterOutConfig(workspace_radius_m=0.2)), "workspace_radius_m"),
    ],
)
def test_bad_configuration_raises(factory, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        factory()


# -- center-out -----------------------------------------------------------------------------------------------------


def best_action(env: CenterOutEnv, info: dict) -> int:
    target = env.arm.target_xyz_m[info["target_index"]]
    angle = Arm.plane_angle(info["ee_xyz_m"], target)
    directions = np.array([s.angle_rad for s in env.target_specs])
    return int(np.argmax(np.cos(directions - angle)))


def test_center_out_reaches_with_plus_one_after_zero_steps() -> None:
    env = CenterOutEnv(QUIET)
    try:
        for k, label in enumerate(env.target_labels):
            _, info = env.reset(seed=k, options={"target": label})
            assert info["step"] == 0 and info["distance_m"] == pytest.approx(0.25)
            rewards = []
            while True:
                _, reward, terminated, truncated, info = env.step(best_action(env, info))
                rewards.append(reward)
                assert env.arm.within_limits(info["trajectory"].joint_angles_rad)
                if terminated or truncated:
                    break
            assert terminated and not truncated and info["success"]
            assert rewards == [0.0] * 4 + [1.0]
            assert info["distance_m"] < 0.01
            events = info["events"]
            assert len(events.steps) == 5 and events.outcome_secs == events.steps[-1].motion_end_secs
            for first, second in itertools.pairwise(events.steps):
                assert second.window_start_secs == first.motion_end_secs
    finally:
        env.close()


def test_center_out_truncates_with_minus_one_and_stays_in_the_workspace() -> None:
    task = CenterOutConfig(max_steps=12)
    env = CenterOutEnv(QUIET, task=task)
    try:
        _, info = env.reset(seed=0, options={"target": "T0"})
        rewards = []
        for _ in range(12):
            _, reward, terminated, truncated, info = env.step(2)  # away from T0 (right): left
            rewards.append(reward)
            radius = np.hypot(*env.arm.plane_coordinates(info["ee_xyz_m"]))
            assert radius <= task.workspace_radius_m + 1e-3
            if terminated or truncated:
                break
        assert truncated and not terminated and not info["success"]
        assert rewards == [0.0] * 11 + [-1.0]
        _, info = env.reset()
        assert info["trial"] == 1 and info["step"] == 0
        np.testing.assert_allclose(info["ee_xyz_m"], env.arm.home_xyz_m)
        assert info["events"].trial_start_secs > 0
    finally:
        env.close()


def test_center_out_states_are_tuned_to_the_direction_from_the_arm_to_the_target() -> None:
    env = CenterOutEnv(QUIET)
    try:
        env.reset(seed=3)
        subject = env.subject
        assert subject is not None
        at_home, after_up = [], []
        for _ in range(300):
            obs, _ = env.reset(options={"target": "T0"})
            at_home.append(obs)
            obs, *_ = env.step(1)  # up
            after_up.append(obs)
        window = env.task_config.step_window_secs
        for states, angle in ((at_home, 0.0), (after_up, math.atan2(-0.05, 0.25))):
            expected = subject.expected_rates_hz(angle)
            se = np.sqrt(np.maximum(expected, 1.0) / window / len(states))
            assert np.all(np.abs(np.mean(states, 0) - expected) < 5 * se)
        # The move changed the direction enough to tell the two apart on some channel.
        diff = np.abs(subject.expected_rates_hz(0.0) - subject.expected_rates_hz(math.atan2(-0.05, 0.25)))
        assert diff.max() > 5 * np.sqrt(20.0 / window / 300)
    finally:
        env.close()


def test_close_is_idempotent_and_releases_the_client() -> None:
    import pybullet

    for env in (TwoTargetEnv(), CenterOutEnv()):
        client_id = env.arm.physics_client_id
        env.close()
        env.close()
        assert pybullet.getConnectionInfo(physicsClientId=client_id)["isConnected"] == 0
        with pytest.raises(RuntimeError, match="closed"):
            env.reset(seed=0)


# -- cost -----------------------------------------------------------------------------------------------------------


def test_two_target_trials_replay_the_cached_reach_at_their_own_time(two_target: TwoTargetEnv) -> None:
    # A trial plans no motion: its arm trajectory is the arm's cached reach to the chosen target (the same
    # read-only arrays, no IK or physics per trial), placed at the trial's motion start on the session clock.
    two_target.reset(seed=8)
    starts = []
    for k in range(40):
        two_target.reset()
        action = k % 2
        *_, step_info = two_target.step(action)
        trajectory, events = step_info["trajectory"], step_info["events"]
        cached = two_target.arm.reach(action, duration_secs=two_target.protocol_config.motion_secs)
        assert np.shares_memory(trajectory.joint_angles_rad, cached.joint_angles_rad)
        assert trajectory.start_secs == events.motion_start_secs and cached.start_secs == 0.0
        np.testing.assert_array_equal(trajectory.session_times_secs, cached.times_secs + events.motion_start_secs)
        starts.append(trajectory.start_secs)
    assert np.all(np.diff(starts) > 0)  # one continuous session timeline


def test_sim_imports_neither_app_decoder_nor_rerun() -> None:
    code = (
        "import sys, sim\n"
        "bad = sorted({m.split('.')[0] for m in sys.modules} & {'app', 'decoder', 'rerun'})\n"
        "assert not bad, bad\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
