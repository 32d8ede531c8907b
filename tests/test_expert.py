"""The expert: safe on hand-built scenes, good on real traffic; demonstrations round-trip and
bad files are rejected."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import expert
from expert import DEMOS_FORMAT, METRICS, Expert, keep_lane, load, record, save
from highway import ACCELERATE, DECELERATE, KEEP, LEFT, RIGHT, Highway
from in_process import run_here

ROOT = Path(__file__).resolve().parent.parent


def scene(traffic, ego_lane=1, lanes=3, ego_kmh=100.0, **config):
    env = Highway(lanes=lanes, vehicles=len(traffic), **config)
    obs, _ = env.reset(seed=0, options=dict(ego_lane=ego_lane, ego_speed_kmh=ego_kmh,
                                            traffic=list(traffic)))
    return env, obs, Expert.for_env(env)


# ------------------------------------------------------------------ hand-built scenes
SLOW_AHEAD = (1, 30.0, 70.0)  # a slow car 30 m ahead in the ego's lane (lane 1)


def test_passes_a_slow_car_when_the_next_lane_is_free():
    env, obs, ex = scene([SLOW_AHEAD])
    assert ex(obs) == LEFT


def test_passes_on_the_right_when_the_left_is_taken():
    env, obs, ex = scene([SLOW_AHEAD, (2, 0.0, 100.0)])  # a car right beside on the left
    assert obs[-6] == 1.0
    assert ex(obs) == RIGHT


def test_no_change_into_a_car_beside():
    env, obs, ex = scene([SLOW_AHEAD, (2, 2.0, 100.0), (0, -1.0, 100.0)])
    action = ex(obs)
    assert action not in (LEFT, RIGHT)


def test_no_change_in_front_of_a_fast_car_just_behind():
    # A car 15 m behind in the left lane closing at 40 km/h, and the road edge on the right.
    env, obs, ex = scene([SLOW_AHEAD, (2, -15.0, 140.0)], ego_lane=0, lanes=3,
                         traffic_kmh=(70.0, 140.0))
    env, obs, ex = scene([(0, 30.0, 70.0), (1, -15.0, 140.0)], ego_lane=0, lanes=3)
    assert obs[-6] == 1.0 and obs[-5] == 1.0  # left: the car behind; right: the road edge
    assert ex(obs) not in (LEFT, RIGHT)


def test_the_same_car_far_behind_is_no_obstacle():
    env, obs, ex = scene([(0, 30.0, 70.0), (1, -60.0, 100.0)], ego_lane=0, lanes=3)
    assert obs[-6] == 0.0
    assert ex(obs) == LEFT


@pytest.mark.parametrize("ego_lane,edge_action", [(2, LEFT), (0, RIGHT)])
def test_no_change_into_the_road_edge(ego_lane, edge_action):
    # Blocked by a slow car with the other side taken: the only "free" side is the edge.
    other = ego_lane - 1 if ego_lane == 2 else ego_lane + 1
    env, obs, ex = scene([(ego_lane, 20.0, 70.0), (other, 0.0, 100.0)], ego_lane=ego_lane)
    action = ex(obs)
    assert action not in (LEFT, RIGHT)
    assert action == DECELERATE  # boxed in behind a slower car: match it


def test_cruises_on_an_empty_road():
    env, obs, ex = scene([], ego_lane=0, ego_kmh=90.0)
    assert ex(obs) == ACCELERATE
    env, obs, ex = scene([], ego_lane=0, ego_kmh=120.0)
    assert ex(obs) == KEEP


def test_keeps_right_only_when_it_can_see_far_enough():
    # 360 rays see the next lane to the LIDAR's range: back to the right on an empty road.
    env, obs, ex = scene([], ego_lane=2, ego_kmh=120.0, n_rays=360)
    assert ex.side_horizon > 75.0
    assert ex(obs) == RIGHT
    # 32 rays see about 26 m into it: not far enough, so stay.
    env, obs, ex = scene([], ego_lane=2, ego_kmh=120.0, n_rays=32)
    assert ex.side_horizon == pytest.approx(26.27, abs=0.1)
    assert ex(obs) != RIGHT


def test_lets_its_lane_change_run_on():
    env, obs, ex = scene([(1, 25.0, 70.0)])
    assert ex(obs) == LEFT
    obs, *_ = env.step(LEFT)
    actions = []
    while env.lane_to[0] != env.lane_from[0]:
        a = ex(obs)
        actions.append(a)
        assert ex.lateral_offset(obs) is None or abs(ex.lateral_offset(obs)) >= 0.3
        obs, *_ = env.step(a)
    assert RIGHT not in actions and env.lane_from[0] == 2


def test_lateral_offset_from_the_guard_rails():
    env, obs, ex = scene([], ego_lane=1)
    assert ex.lateral_offset(obs) == pytest.approx(0.0, abs=0.05)
    env.step(LEFT)
    obs, *_ = env.step(KEEP)
    true = env.y[0] - (env._ego_lane() + 0.5) * env.lane_width
    assert ex.lateral_offset(obs) == pytest.approx(true, abs=0.1)


def test_bad_observation_shape():
    ex = Expert()
    with pytest.raises(ValueError, match="shape"):
        ex(np.zeros(10))


# ------------------------------------------------------------------ quality on real traffic
def test_expert_is_safe_and_faster_than_keeping_the_lane():
    env = Highway()
    demos = record(env, Expert.for_env(env), 6, seed=1000)
    baseline = record(env, keep_lane, 6, seed=1000)
    assert not demos.collided.any()
    assert demos.metrics["violations"].sum() == 0
    assert demos.metrics["speed"].mean() > baseline.metrics["speed"].mean() + 3.0
    assert demos.metrics["overtakes"].mean() > baseline.metrics["overtakes"].mean()
    assert demos.metrics["lane_changes"].sum() > 0


def test_lane_changes_start_only_with_the_warning_off():
    env = Highway()
    ex = Expert.for_env(env)
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            a = ex(obs)
            idle = env.lane_to[0] == env.lane_from[0]
            if idle and a == LEFT:
                assert obs[-6] == 0.0
            if idle and a == RIGHT:
                assert obs[-5] == 0.0
            obs, _, terminated, truncated, _ = env.step(a)
            done = terminated or truncated


# ------------------------------------------------------------------ demonstrations
@pytest.fixture(scope="module")
def demos():
    env = Highway(vehicles=8)
    return record(env, Expert.for_env(env), 3, seed=5)


def test_record_layout(demos):
    assert demos.observations.dtype == np.float32 and demos.actions.dtype == np.int64
    assert demos.observations.shape == (demos.lengths.sum(), 38)
    assert demos.seeds.tolist() == [5, 6, 7] and len(demos) == 3
    assert set(demos.metrics) == set(METRICS)
    eps = list(demos.episodes())
    assert [len(a) for _, a in eps] == demos.lengths.tolist()
    assert demos.meta["observation_layout"][-6:] == list(expert.OBSERVATION_EXTRAS)
    assert demos.meta["env_config"]["vehicles"] == 8


def test_recording_is_deterministic(demos):
    env = Highway(vehicles=8)
    again = record(env, Expert.for_env(env), 3, seed=5)
    np.testing.assert_array_equal(again.observations, demos.observations)
    np.testing.assert_array_equal(again.actions, demos.actions)


def test_each_episode_replays_from_its_seed(demos):
    env = Highway(vehicles=8)
    obs, act = list(demos.episodes())[1]
    first, _ = env.reset(seed=int(demos.seeds[1]))
    np.testing.assert_array_equal(first, obs[0])


def test_round_trip(demos, tmp_path):
    path = tmp_path / "demos.npz"
    save(path, demos)
    back = load(path, env=Highway())
    for name in ("observations", "actions", "lengths", "seeds", "collided"):
        np.testing.assert_array_equal(getattr(back, name), getattr(demos, name))
        assert getattr(back, name).dtype == getattr(demos, name).dtype
    for k in METRICS:
        np.testing.assert_array_equal(back.metrics[k], demos.metrics[k])
    assert back.meta["format"] == DEMOS_FORMAT and "digest" in back.meta
    assert not list(tmp_path.glob(".*.tmp-*"))  # no temp file left behind


def write_raw(path, arrays, meta, fix_digest=True):
    """Write a demonstrations file by hand, with a digest that matches its arrays."""
    meta = dict(meta)
    if fix_digest:
        meta["digest"] = expert._arrays_digest(arrays)
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)


def tampered(demos, **changes):
    arrays = expert._demo_arrays(demos)
    for key, value in changes.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    return arrays


@pytest.mark.parametrize("change,match", [
    (dict(actions=None), "missing keys"),
    ("obs_int", "dtype"),
    ("nan", "NaN"),
    ("range", "outside \\[0, 1\\]"),
    ("bad_action", "actions outside"),
    ("lengths", "do not add up"),
    ("seeds", "one per episode"),
    ("short_actions", "actions have shape"),
])
def test_bad_contents_are_rejected(demos, tmp_path, change, match):
    obs = demos.observations
    if change == "obs_int":
        arrays = tampered(demos, observations=obs.astype(np.int64))
    elif change == "nan":
        bad = obs.copy()
        bad[3, 2] = np.nan
        arrays = tampered(demos, observations=bad)
    elif change == "range":
        bad = obs.copy()
        bad[0, 0] = 1.5
        arrays = tampered(demos, observations=bad)
    elif change == "bad_action":
        bad = demos.actions.copy()
        bad[1] = 7
        arrays = tampered(demos, actions=bad)
    elif change == "lengths":
        arrays = tampered(demos, lengths=demos.lengths + 1)
    elif change == "seeds":
        arrays = tampered(demos, seeds=demos.seeds[:2])
    elif change == "short_actions":
        arrays = tampered(demos, actions=demos.actions[:-1])
    else:
        arrays = tampered(demos, **change)
    path = tmp_path / "bad.npz"
    write_raw(path, arrays, demos.meta)
    with pytest.raises(ValueError, match=match):
        load(path)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load(tmp_path / "nope.npz")


def test_not_an_npz(tmp_path):
    path = tmp_path / "junk.npz"
    path.write_bytes(b"this is not a zip file at all")
    with pytest.raises(ValueError, match="not a readable"):
        load(path)


def test_truncated_file_never_loads(demos, tmp_path):
    path = tmp_path / "demos.npz"
    save(path, demos)
    data = path.read_bytes()
    for cut in (len(data) // 3, len(data) // 2, len(data) - 10):
        short = tmp_path / f"cut{cut}.npz"
        short.write_bytes(data[:cut])
        with pytest.raises(ValueError):
            load(short)


def test_corrupted_values_fail_the_digest(demos, tmp_path):
    arrays = expert._demo_arrays(demos)
    meta = dict(demos.meta, digest=expert._arrays_digest(arrays))
    bad = dict(arrays)
    bad["observations"] = arrays["observations"].copy()
    bad["observations"][0, 0] = 0.123  # a plausible value, so only the digest can tell
    path = tmp_path / "edited.npz"
    write_raw(path, bad, meta, fix_digest=False)
    with pytest.raises(ValueError, match="digest"):
        load(path)


def test_object_arrays_are_refused(demos, tmp_path):
    arrays = expert._demo_arrays(demos)
    arrays["observations"] = np.array([object()] * 3, dtype=object)
    path = tmp_path / "pickle.npz"
    np.savez(path, meta=np.array(json.dumps(demos.meta)), **arrays)
    with pytest.raises(ValueError, match="not a readable"):
        load(path)


def test_wrong_format_tag(demos, tmp_path):
    path = tmp_path / "other.npz"
    write_raw(path, expert._demo_arrays(demos), dict(demos.meta, format="something-else"))
    with pytest.raises(ValueError, match="not a ailrs-demonstrations"):
        load(path)


def test_observation_size_must_match_the_env(demos, tmp_path):
    path = tmp_path / "demos.npz"
    save(path, demos)
    with pytest.raises(ValueError, match="env in use"):
        load(path, env=Highway(n_rays=16))


def test_record_rejects_bad_arguments():
    env = Highway(vehicles=2)
    with pytest.raises(ValueError, match="episodes"):
        record(env, keep_lane, 0, seed=0)
    with pytest.raises(ValueError, match="seed"):
        record(env, keep_lane, 1, seed=-3)


# ------------------------------------------------------------------ command line
def run_cli(*args):
    return subprocess.run([sys.executable, "expert.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def run_cli_here(*args):
    """As run_cli, in this process (its output, exit code and one-line errors alike)."""
    return run_here("expert.py", *args)


def test_cli_records_with_progress(tmp_path):
    out = tmp_path / "d.npz"
    r = run_cli("--episodes", "2", "--out", str(out), "--seed", "3")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("episode ") == 2 and "saved 2 episodes" in r.stdout
    d = load(out)
    assert d.seeds.tolist() == [3, 4]


@pytest.mark.parametrize("args,match", [
    (["--episodes", "0"], "--episodes"), (["--episodes", "-2"], "--episodes"),
    (["--out", "/nonexistent-dir/x.npz"], "cannot write"), (["--seed", "-1"], "--seed"),
    (["--episodes", "two"], "not a whole number"),
])
def test_cli_bad_arguments_exit_2_with_one_line(args, match):
    r = run_cli_here(*args)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and match in r.stderr


def test_cli_out_is_a_folder(tmp_path):
    r = run_cli_here("--episodes", "1", "--out", str(tmp_path))
    assert r.returncode == 2 and "is a folder; give a file name" in r.stderr


def test_cli_watch():
    r = run_cli_here("--watch", "--fps", "0")
    assert r.returncode == 0 and "expert:" in r.stdout and "E" in r.stdout
