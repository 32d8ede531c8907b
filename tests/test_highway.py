"""The highway: traffic, lane changes, observation, reward, determinism and bad input."""

import argparse
import hashlib
import math
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import highway
from drives import default_drives
from highway import (ACCELERATE, ACTION_NAMES, CAR_LENGTH, DECELERATE, KEEP, KMH, LEFT, RIGHT,
                     Highway, HighwayBatch, idm_acceleration, mobil_gain, mobil_incentive,
                     mobil_safety_criterion, observation_extras, paper_reward)
from in_process import run_here

ROOT = Path(__file__).resolve().parent.parent


def overlapping_pairs(env):
    """Pairs of vehicles (ego included) whose boxes overlap, by analytic box geometry."""
    pairs = []
    n = len(env.x)
    for i in range(n):
        for j in range(i + 1, n):
            if (abs(env.x[i] - env.x[j]) < CAR_LENGTH
                    and abs(env.y[i] - env.y[j]) < highway.CAR_WIDTH):
                pairs.append((i, j))
    return pairs


def scene(lanes=3, ego_lane=1, ego_kmh=90.0, traffic=(), **config):
    env = Highway(lanes=lanes, vehicles=len(traffic), **config)
    obs, info = env.reset(seed=0, options=dict(ego_lane=ego_lane, ego_speed_kmh=ego_kmh,
                                               traffic=list(traffic)))
    return env, obs, info


# ------------------------------------------------------------------ spaces and API
def test_api_shapes_and_constants():
    env = Highway()
    assert (KEEP, ACCELERATE, DECELERATE, LEFT, RIGHT) == (0, 1, 2, 3, 4)
    assert env.action_space.n == len(ACTION_NAMES) == 5
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape == (32 + 6,)
    assert env.observation_space.contains(obs)
    for key in ("speed", "lane", "distance", "lane_changes", "overtakes", "violations",
                "collision", "reward_longitudinal", "reward_lane_change", "reward_overtake",
                "reward_violation", "reward_collision"):
        assert key in info
    out = env.step(env.action_space.sample())
    assert len(out) == 5 and isinstance(out[1], float)


def test_config_keywords_are_used():
    env = Highway(lanes=4, vehicles=7, physics_hz=12, decision_hz=3, n_rays=12, lidar_range=50.0,
                  episode_seconds=2.0)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (18,) and env.substeps == 4 and env.lidar.max_range == 50.0
    assert len(env.x) == 8 and env.lanes == 4
    steps = 0
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(KEEP)
        steps += 1
        done = terminated or truncated
    assert truncated and steps == 6 and info["time"] == pytest.approx(2.0)


def test_pymunk_bodies_follow_the_numpy_state():
    env = Highway()
    env.reset(seed=2)
    for _ in range(5):
        env.step(LEFT)
    for i, body in enumerate(env.bodies):
        assert body.position.x == pytest.approx(env.x[i])
        assert body.position.y == pytest.approx(env.y[i])
        assert body.angle == pytest.approx(env.heading[i])


# ------------------------------------------------------------------ traffic
@pytest.mark.parametrize("config", [dict(), dict(lanes=4, vehicles=50), dict(lanes=2, vehicles=20)])
def test_no_overlap_at_reset_and_room_to_react(config):
    env = Highway(**config)
    for seed in range(20):
        env.reset(seed=seed)
        assert overlapping_pairs(env) == []
        same_lane = env.lane_from[1:] == env.lane_from[0]
        dx = env.x[1:] - env.x[0]
        assert not np.any(same_lane & (dx > -25.0) & (dx < 35.0))


def test_idm_matches_formula():
    v, v0, gap, v_lead = 20.0, 30.0, 30.0, 15.0
    s_star = 5.0 + v * 1.5 + v * (v - v_lead) / (2 * math.sqrt(3.0 * 5.0))
    expected = 3.0 * (1 - (v / v0) ** 4 - (s_star / gap) ** 2)
    got = idm_acceleration(np.array([v]), np.array([v0]), np.array([gap]), np.array([v_lead]))
    assert got[0] == pytest.approx(expected)
    free = idm_acceleration(np.array([v]), np.array([v0]), np.array([np.inf]), np.array([0.0]))
    assert free[0] == pytest.approx(3.0 * (1 - (v / v0) ** 4))


def idm_by_hand(v, v0, gap, v_lead):
    """IDM from its formula, a_max = 3, b = 5, T = 1.5 s, s₀ = 5 m, δ = 4 (no clipping)."""
    s_star = 5.0 + max(0.0, v * 1.5 + v * (v - v_lead) / (2 * math.sqrt(3.0 * 5.0)))
    return 3.0 * (1 - (v / v0) ** 4 - (s_star / gap) ** 2)


def test_mobil_criteria_match_their_formulas():
    # incentive at politeness 0: ã_c − a_c; safety: ã_c >= −b_safe and ã_n >= −b_safe, b_safe 2
    assert mobil_incentive(np.array([1.25]), np.array([-0.5]))[0] == 1.75
    acc_new, acc_follower = np.array([-1.9, -2.0, -2.1, 1.0, 1.0]), np.array([-1.9, -2.0, 0.0,
                                                                              -2.1, -9.0])
    has_follower = np.array([True, True, True, True, False])
    assert mobil_safety_criterion(acc_new, acc_follower, has_follower).tolist() == \
        [True, True, False, False, True]


@pytest.mark.parametrize("follower_x, safe_left", [(-65.0, True), (-55.0, False)])
def test_mobil_gain_matches_its_formula_on_a_hand_built_scene(follower_x, safe_left):
    # Vehicle 1 (lane 1, 20 m/s, wants 30) follows vehicle 2 (15 m/s) at a 35 m bumper gap.
    # Left, lane 2: a new leader 55 m ahead (25 m/s) and a new follower (25 m/s, wants 30)
    # 60 or 50 m behind, bumper to bumper. Right, lane 0: only vehicle 0, 95 m behind (20 m/s).
    x = np.array([[-100.0, 0.0, 40.0, 60.0, follower_x]])
    v = np.array([[20.0, 20.0, 15.0, 25.0, 25.0]])
    v0 = np.array([[20.0, 30.0, 15.0, 25.0, 30.0]])
    lane = np.array([[0, 1, 1, 2, 2]])
    idle = np.array([[False, True, True, True, True]])
    a_c = idm_by_hand(20.0, 30.0, 35.0, 15.0)
    acc_now = np.array([[0.0, a_c, 0.0, 0.0, 0.0]])
    left, right = (mobil_gain(x, v, v0, lane, 1 << lane, idle, 3, direction, acc_now)[0]
                   for direction in (+1, -1))
    follower_gap = -follower_x - CAR_LENGTH
    a_n_left = idm_by_hand(25.0, 30.0, follower_gap, 20.0)
    assert (a_n_left >= -2.0) == safe_left           # the scene is on the side it claims
    want_left = idm_by_hand(20.0, 30.0, 55.0, 25.0) - a_c if safe_left else -np.inf
    assert left[1] == pytest.approx(want_left)
    assert idm_by_hand(20.0, 20.0, 95.0, 20.0) >= -2.0   # the right lane's follower: safe
    assert right[1] == pytest.approx(3.0 * (1 - (20.0 / 30.0) ** 4) - a_c)   # a free lane
    assert left[0] == right[0] == -np.inf                # vehicle 0 is not idle
    assert left[3] == -np.inf                            # no lane left of lane 2


def test_ego_cruise_control_keeps_a_safe_gap_behind_a_braking_leader():
    env, _, _ = scene(lanes=2, ego_lane=0, ego_kmh=110.0, traffic=[(0, 45.0, 110.0)])
    env.v0[1] = 0.0  # the leader now wants to stop: IDM brakes it at the physical limit
    gaps = []
    for _ in range(40):
        _, _, terminated, _, info = env.step(KEEP)
        gaps.append(env.x[1] - env.x[0] - CAR_LENGTH)
        assert not terminated
    assert env.v[1] < 0.5 and env.v[0] < 1.0  # both (nearly) stopped
    assert min(gaps) > 1.0


def test_traffic_follower_keeps_a_safe_gap_behind_a_braking_leader():
    # Vehicle 1 follows vehicle 2 in lane 1; both lanes' leaders brake to a stop, so there is
    # nowhere better to go and vehicle 1 must brake behind its leader.
    env, _, _ = scene(lanes=2, ego_lane=0, ego_kmh=100.0,
                      traffic=[(1, 10.0, 100.0), (1, 50.0, 100.0), (0, 55.0, 100.0)])
    env.v0[2] = env.v0[3] = 0.0
    gaps = []
    for _ in range(30):
        _, _, terminated, _, _ = env.step(KEEP)
        assert not terminated
        assert env.lane_to[1] == 1
        gaps.append(env.x[2] - env.x[1] - CAR_LENGTH)
    assert env.v[1] < 1.0 and min(gaps) > 1.0


@pytest.mark.parametrize("action", [DECELERATE, ACCELERATE])
def test_recycling_keeps_the_count_and_the_density(action):
    env = Highway(episode_seconds=1000.0, vehicles=24)
    env.reset(seed=4)
    near0 = None
    nears = []
    for step in range(200):
        _, _, terminated, _, _ = env.step(action)
        assert not terminated
        rel = env.x[1:] - env.x[0]
        # Everyone stays inside the traffic window (one step of slack for a blocked respawn).
        assert np.all((rel > -env.config["traffic_behind"] - 40)
                      & (rel < env.config["traffic_ahead"] + 40))
        same_lane_pairs = [(i, j) for i, j in overlapping_pairs(env) if i > 0]
        assert same_lane_pairs == []
        near = np.count_nonzero(np.abs(rel) < 100.0)
        if step == 0:
            near0 = near
        nears.append(near)
    # The road around the ego neither empties when it crawls nor when it races.
    assert len(env.x) == 25
    assert np.mean(nears[100:]) >= 0.5 * near0
    assert min(nears[100:]) >= 3


def test_traffic_changes_lanes_to_pass_a_slow_car():
    env, _, _ = scene(lanes=3, ego_lane=0, ego_kmh=60.0,
                      traffic=[(1, 60.0, 60.0), (1, 20.0, 100.0)])
    for _ in range(20):
        env.step(KEEP)
    assert env.lane_from[2] != 1 or env.x[2] > env.x[1]


# ------------------------------------------------------------------ lane changes
def run_until_settled(env, first_action, max_steps=20):
    infos = []
    _, _, _, _, info = env.step(first_action)
    infos.append(info)
    while env.lane_to[0] != env.lane_from[0] and len(infos) < max_steps:
        _, _, _, _, info = env.step(KEEP)
        infos.append(info)
    return infos


def test_lane_change_takes_several_decisions_and_counts_once():
    env, _, _ = scene(lanes=3, ego_lane=1)
    infos = run_until_settled(env, LEFT)
    assert len(infos) >= 3  # 2.5 s at 2 decisions a second
    assert infos[0]["reward_lane_change"] == -0.5
    assert all(i["reward_lane_change"] == 0.0 for i in infos[1:])
    assert infos[-1]["lane"] == 2 and infos[-1]["lane_changes"] == 1
    assert infos[-1]["lane_change_decisions"] == 1
    assert env.y[0] == pytest.approx(2.5 * env.lane_width)
    assert env.heading[0] == 0.0
    for _ in range(5):
        _, _, _, _, info = env.step(KEEP)
    assert info["lane_changes"] == 1


def test_right_lane_change():
    env, _, _ = scene(lanes=3, ego_lane=1)
    infos = run_until_settled(env, RIGHT)
    assert infos[-1]["lane"] == 0 and infos[-1]["lane_changes"] == 1


def test_opposite_decision_mid_change_aborts_without_counting():
    env, _, _ = scene(lanes=3, ego_lane=1)
    y_start = env.y[0]
    _, _, _, _, info = env.step(LEFT)
    assert env.y[0] > y_start  # it started to move
    _, _, _, _, info = env.step(RIGHT)  # before the midpoint: steer back
    assert info["reward_lane_change"] == -0.5
    while env.lane_to[0] != env.lane_from[0]:
        _, _, _, _, info = env.step(KEEP)
    assert info["lane"] == 1 and info["lane_changes"] == 0
    assert info["lane_change_decisions"] == 2
    assert env.y[0] == pytest.approx(y_start)


def test_same_decision_mid_change_continues_and_pays_again():
    env, _, _ = scene(lanes=3, ego_lane=1)
    env.step(LEFT)
    _, _, _, _, info = env.step(LEFT)
    assert info["reward_lane_change"] == -0.5 and env.lane_to[0] == 2
    infos = run_until_settled(env, KEEP)
    assert infos[-1]["lane"] == 2 and infos[-1]["lane_changes"] == 1


@pytest.mark.parametrize("lane,action", [(0, RIGHT), (2, LEFT)])
def test_lane_change_into_the_road_edge_is_a_violation(lane, action):
    env, _, _ = scene(lanes=3, ego_lane=lane)
    y = env.y[0]
    _, reward, _, _, info = env.step(action)
    assert info["violations"] == 1 and info["reward_violation"] == -0.1
    assert info["reward_lane_change"] == 0.0 and info["lane_change_decisions"] == 0
    assert env.lane_to[0] == lane and env.y[0] == y
    assert reward == pytest.approx(info["reward_longitudinal"] - 0.1)


def test_set_speed_band():
    env, _, _ = scene(lanes=2, ego_lane=0, ego_kmh=100.0)
    for _ in range(10):
        _, _, _, _, info = env.step(ACCELERATE)
    assert info["set_speed"] == pytest.approx(120.0)
    for _ in range(30):
        _, _, _, _, info = env.step(DECELERATE)
    assert info["set_speed"] == pytest.approx(60.0)
    assert info["speed"] == pytest.approx(60.0, abs=1.0)
    assert info["reward_longitudinal"] == pytest.approx(0.0, abs=0.02)


# ------------------------------------------------------------------ observation and reward
def test_observation_extras_on_a_hand_built_scene():
    # Ego in lane 1 at 90 km/h; a car 30 m ahead in its lane at 80 km/h; a car beside it on
    # the left; nobody near on the right.
    env, obs, _ = scene(lanes=3, ego_lane=1, ego_kmh=90.0,
                        traffic=[(1, 30.0, 80.0), (2, 1.0, 90.0)], n_rays=8, lidar_range=80.0)
    left, right, front, fwd_dist, fwd_speed, own = obs[-6:]
    assert (left, right, front) == (1.0, 0.0, 1.0)  # 25 m gap < 5 m + 1.5 s × 25 m/s
    assert fwd_dist == pytest.approx(25.0 / 80.0)
    assert fwd_speed == pytest.approx(80.0 / 120.0)
    assert own == pytest.approx(90.0 / 120.0)
    assert obs[0] * 80.0 == pytest.approx(30.0 - CAR_LENGTH / 2, abs=1e-4)


def test_observation_extras_match_the_specification_by_hand():
    # The ego (25 m/s) in lane 1 of 3; 30 m ahead in its lane a car at 20 m/s (bumper gap 25 m,
    # under 5 m + 1.5 s × 25 m/s); alongside it in lane 2 a car at 25 m/s; lane 0 is free.
    x, v = np.array([[0.0, 30.0, 1.0]]), np.array([[25.0, 20.0, 25.0]])
    occupancy = np.array([[1 << 1, 1 << 1, 1 << 2]])
    extras = observation_extras(x, v, occupancy, np.array([1]), 3, 80.0, 120.0 * KMH)
    assert extras[0] == pytest.approx([1, 0, 1, 25.0 / 80.0, 20.0 / (120.0 * KMH),
                                       25.0 / (120.0 * KMH)])


def test_warnings_see_a_fast_car_coming_from_behind():
    slow_far = scene(lanes=3, ego_lane=1, ego_kmh=90.0, traffic=[(2, -25.0, 90.0)])[1]
    fast_far = scene(lanes=3, ego_lane=1, ego_kmh=90.0, traffic=[(2, -25.0, 130.0)])[1]
    assert slow_far[-6] == 0.0 and fast_far[-6] == 1.0


def test_road_edges_raise_the_side_warnings():
    obs = scene(lanes=3, ego_lane=0)[1]
    assert obs[-5] == 1.0 and obs[-6] == 0.0
    obs = scene(lanes=3, ego_lane=2)[1]
    assert obs[-6] == 1.0 and obs[-5] == 0.0


def test_overtake_is_counted_and_rewarded():
    env, _, _ = scene(lanes=2, ego_lane=0, ego_kmh=120.0, traffic=[(1, 15.0, 60.0)])
    env.v0[1] = env.v[1] = 60.0 * KMH
    total = 0.0
    for _ in range(6):
        _, _, _, _, info = env.step(KEEP)
        total += info["reward_overtake"]
    assert info["overtakes"] == 1 and total == 0.5


def test_collision_terminates_and_costs_ten():
    env, _, _ = scene(lanes=2, ego_lane=0, traffic=[(1, 0.0, 90.0)])
    for _ in range(6):
        _, reward, terminated, truncated, info = env.step(LEFT)
        if terminated:
            break
    assert terminated and not truncated and info["collision"]
    assert info["reward_collision"] == -10.0 and reward < -9.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step(KEEP)


def test_paper_reward_matches_its_terms_by_hand():
    # (v − v_min) / (v_max − v_min) clipped to [0, 1], −0.5 a lane change decided, +0.5 a
    # vehicle passed, −0.1 a violation, −10 a collision; 0 in an episode that did not run
    reward, terms = paper_reward(
        np.array([90.0, 130.0, 70.0]) * KMH, 60.0 * KMH, 120.0 * KMH,
        active=np.array([True, True, False]), change_decided=np.array([True, False, False]),
        violation=np.array([False, True, False]), passed=np.array([2, 0, 0]),
        collided=np.array([False, True, False]))
    assert reward == pytest.approx([0.5 - 0.5 + 1.0, 1.0 - 0.1 - 10.0, 0.0])
    assert terms["reward_longitudinal"] == pytest.approx([0.5, 1.0, 0.0])
    assert list(terms) == list(highway.REWARD_TERMS)


def test_reward_is_the_sum_of_its_terms():
    env = Highway()
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(50):
        _, reward, terminated, truncated, info = env.step(int(rng.integers(5)))
        terms = sum(info[k] for k in highway.REWARD_TERMS)
        assert reward == pytest.approx(terms)
        assert 0.0 <= info["reward_longitudinal"] <= 1.0
        if terminated or truncated:
            env.reset()


# ------------------------------------------------------------------ determinism
def trajectory_digest(seed, steps=60):
    env = Highway()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256(obs.tobytes())
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(int(rng.integers(5)))
        h.update(obs.tobytes())
        h.update(np.float64(reward).tobytes())
        if terminated or truncated:
            h.update(env.reset()[0].tobytes())
    return h.hexdigest()


def test_same_seed_same_actions_same_observations():
    assert trajectory_digest(7) == trajectory_digest(7)
    assert trajectory_digest(7) != trajectory_digest(8)


def test_bit_identical_across_processes():
    code = ("import sys; sys.path.insert(0, 'tests'); sys.path.insert(0, '.');"
            "from test_highway import trajectory_digest; print(trajectory_digest(11))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == trajectory_digest(11)


def test_pickled_env_rebuilds_from_its_config():
    env = Highway(lanes=4, vehicles=10)
    copy = pickle.loads(pickle.dumps(env))
    assert copy.config == env.config
    with pytest.raises(RuntimeError):
        copy.step(KEEP)  # the episode is not copied: reset first
    np.testing.assert_array_equal(copy.reset(seed=3)[0], env.reset(seed=3)[0])


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("action", [-1, 5, 1.0, float("nan"), None, "1", True, [1],
                                    np.float64(2.0)])
def test_bad_actions_are_rejected_with_the_valid_list(action):
    env = Highway()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="0 KEEP.*4 RIGHT"):
        env.step(action)


def test_numpy_integer_actions_are_accepted():
    env = Highway()
    env.reset(seed=0)
    env.step(np.int64(3))
    env.step(np.array(1))


def test_step_before_reset():
    with pytest.raises(RuntimeError, match="reset"):
        Highway().step(KEEP)


@pytest.mark.parametrize("config,match", [
    (dict(lanes=1), "lanes"), (dict(lanes=2.5), "lanes"), (dict(vehicles=500), "do not fit"),
    (dict(vehicles=-1), "vehicles"), (dict(n_rays=0), "n_rays"),
    (dict(lidar_range=-5.0), "lidar_range"), (dict(lidar_range=float("inf")), "lidar_range"),
    (dict(physics_hz=10, decision_hz=3), "multiple"), (dict(episode_seconds=0), "episode"),
    (dict(speed_min_kmh=130.0), "speed_min"), (dict(traffic_kmh=(90.0, 80.0)), "traffic_kmh"),
    (dict(lidar_range=200.0), "exceed"), (dict(colour="red"), "unknown"),
    # A recycled vehicle lands up to 40 m inside the window: 110 m ahead would land in view.
    (dict(traffic_ahead=110.0),
     r"traffic_ahead \(110.0 m\) must exceed lidar_range \(80.0 m\) \+ 40 m"),
])
def test_impossible_configs_are_rejected(config, match):
    with pytest.raises(ValueError, match=match):
        Highway(**config)


def test_number_in_accepts_checks_and_parses():
    whole = highway.number_in(int, 1, 10)
    assert whole.allowed == "a whole number >= 1 and <= 10"
    assert [whole.accepts(v) for v in (1, np.int64(10), 0, 11, True, 2.0, "3")] == \
        [True, True, False, False, False, False, False]
    assert type(whole.check("n", np.int64(3))) is int and whole("7") == 7
    with pytest.raises(ValueError, match="n must be a whole number >= 1 and <= 10; got 0"):
        whole.check("n", 0)
    for text, match in (("seven", "is not a whole number$"), ("11", "is not a whole number >= 1")):
        with pytest.raises(argparse.ArgumentTypeError, match=match):
            whole(text)
    positive = highway.number_in(float, 0.0, above=True)
    assert positive.allowed == "a finite number > 0"
    assert [positive.accepts(v) for v in (1e-9, 3, 0.0, float("inf"), float("nan"))] == \
        [True, True, False, False, False]
    assert type(positive.check("x", 3)) is float


def test_every_setting_has_its_range():
    assert set(highway.DEFAULTS) <= set(highway.CONFIG_RANGES)


@pytest.mark.parametrize("make, match", [
    (lambda: Highway(n_rays=10**9), "n_rays must be a whole number >= 1 and <= 3600"),
    (lambda: HighwayBatch(10**6), r"size \(the number of episodes\) must be .* <= 10000"),
    (lambda: HighwayBatch(10**4, vehicles=1000, lanes=100), "the batch's vehicles"),
    (lambda: HighwayBatch(100, vehicles=1000, lanes=100), "pairs its leader search compares"),
    (lambda: Highway(physics_hz=10**9, decision_hz=1), "physics_hz must be"),
    (lambda: Highway(traffic_ahead=1e9), "traffic_ahead must be a number > 0 and <= 10000"),
])
def test_every_size_is_bounded_before_anything_is_built(make, match, monkeypatch):
    def built(*args):
        raise AssertionError("built before its sizes were checked")

    monkeypatch.setattr(highway, "Lidar", built)
    monkeypatch.setattr(highway, "PymunkWorld", built)
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_reset_arguments():
    env = Highway(vehicles=1)
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-1)
    with pytest.raises(ValueError, match="ego_lane"):
        env.reset(options={"ego_lane": 9})
    with pytest.raises(ValueError, match="unknown"):
        env.reset(options={"weather": "rain"})
    with pytest.raises(ValueError, match="vehicles=1"):
        env.reset(options={"traffic": []})
    with pytest.raises(ValueError, match="overlap"):
        Highway(vehicles=2).reset(options={"ego_lane": 0, "traffic": [(1, 0, 90), (1, 3, 90)]})
    with pytest.raises(ValueError, match="render_mode"):
        Highway(render_mode="human")


def drive_randomly(env, seed, rng):
    """One episode of random actions, checking every step's output; returns its length."""
    env.reset(seed=seed)
    steps, done = 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(5)))
        steps += 1
        done = terminated or truncated
        check_step(obs, reward, info)
    return steps


def check_step(obs, reward, info):
    assert np.all(np.isfinite(obs)) and np.all((obs >= 0.0) & (obs <= 1.0))
    assert math.isfinite(reward)
    assert all(math.isfinite(float(v)) for v in info.values())


def test_fuzz_random_actions_many_seeds():
    # The defaults' random drives are test_batch.py's too (made once): every step checked.
    steps = 0
    for episode in default_drives():
        for obs, reward, terminated, truncated, info in episode:
            check_step(obs, reward, info)
        steps += len(episode) - 1
    assert len(default_drives()) >= 12 and steps >= 900
    rng = np.random.default_rng(123)
    # and more on other configurations
    for config in (dict(lanes=2, vehicles=12), dict(lanes=6, vehicles=40, n_rays=16)):
        env = Highway(**config)
        steps += sum(drive_randomly(env, 100 + seed, rng) for seed in range(4))
    assert steps >= 1500


# ------------------------------------------------------------------ rendering and demo
def test_ansi_render():
    env = Highway(render_mode="ansi", lanes=3)
    env.reset(seed=0, options={"ego_lane": 2})
    text = env.render()
    lines = text.splitlines()
    assert lines[0].startswith("===") and "E" in lines[1]  # lane 2 is the top row
    assert "speed" in lines[-1]
    assert Highway().render() is None


def test_demo_runs():
    # `python highway.py`'s entry point, run in this process (no process of its own needed).
    out = run_here("highway.py", "--seconds", "3", "--fps", "0", timeout=60)
    assert out.returncode == 0, out.stderr
    assert "episode over" in out.stdout and "E" in out.stdout
    bad = run_here("highway.py", "--seconds", "-1", timeout=60)
    assert bad.returncode == 2 and "seconds" in bad.stderr


def test_scene_overlapping_the_ego_is_rejected():
    env = Highway(vehicles=1)
    with pytest.raises(ValueError, match="overlap"):
        env.reset(options={"ego_lane": 1, "traffic": [(1, 2.0, 90.0)]})


def test_guard_rails_outlast_the_longest_episode():
    env = Highway(vehicles=0, episode_seconds=3600.0)
    env.reset(seed=0)
    env.x[0] = 3600.0 * env.v_max  # where an hour at top speed ends
    env.batch.world.sync([0], env.batch.x, env.batch.y, env.batch.heading)
    obs = env.batch._observations(np.array([0]))[0]
    assert obs[env.lidar.n_rays // 4] < 1.0 and obs[3 * env.lidar.n_rays // 4] < 1.0


# ------------------------------------------------------------------ the pymunk it runs on
def test_the_installed_pymunk_has_every_call_and_the_fast_lidar_route():
    import lidar

    assert highway.pymunk_problem() is None
    assert lidar.chipmunk_segment_query() is not None, (
        "this pymunk has no cpSpaceSegmentQueryFirst in its private cffi module: the LIDAR "
        "takes the public route (same readings, slower)")


def test_setup_cfg_allows_the_pymunk_versions_the_code_states():
    setup = (ROOT / "setup.cfg").read_text(encoding="utf-8")
    assert f"pymunk{highway.PYMUNK_VERSIONS}" in setup.replace(" ", "")


def test_a_pymunk_without_a_needed_call_is_refused_in_one_line(monkeypatch):
    monkeypatch.setattr(highway, "PYMUNK_CALLS", highway.PYMUNK_CALLS + ("batch.no_such_call",))
    with pytest.raises(RuntimeError, match=r"lacks pymunk\.batch\.no_such_call: the highway runs "
                                           r"on pymunk>=7\.4,<7\.5"):
        Highway()


@pytest.mark.parametrize("script", ["ailrs.py", "expert.py", "highway.py"])
def test_every_command_line_ends_in_one_line_on_an_old_pymunk(tmp_path, script):
    # A stand-in for pymunk 6: the module exists, pymunk.batch and Space.on_collision do not.
    (tmp_path / "pymunk").mkdir()
    (tmp_path / "pymunk" / "__init__.py").write_text(
        "version = '6.11.1'\nclass Space:\n    pass\n")
    out = subprocess.run([sys.executable, script], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, env={"PATH": "", "PYTHONPATH": str(tmp_path)})
    assert out.returncode == 1
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    assert out.stderr.startswith(f"{script}: error: pymunk 6.11.1 lacks pymunk.batch.")
    assert "pip install 'pymunk>=7.4,<7.5'" in out.stderr


def test_the_public_lidar_route_drives_the_same_episodes(monkeypatch):
    import lidar

    def episode(env):
        rng = np.random.default_rng(4)
        observations = [env.reset(seed=4)[0]]
        for _ in range(60):
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            observations.append(obs)
            if terminated or truncated:
                break
        return np.array(observations)

    fast = episode(Highway(vehicles=30))
    monkeypatch.setattr(lidar, "chipmunk_segment_query", lambda: None)
    public = Highway(vehicles=30)
    assert public.lidar._chipmunk is None
    got = episode(public)
    assert got.shape == fast.shape   # the same episode length
    # The same C query; the rays' end points are rotated one scan at a time there, so the
    # readings agree up to rounding (a float32 observation's last bit, at most).
    np.testing.assert_allclose(got, fast, rtol=0, atol=1e-6)


def test_episode_yields_each_step_as_a_hand_written_loop_sees_it():
    # highway.episode is the loop of play and the expert's recordings: the observation acted on,
    # the action, and what that step returned, up to the step that ends the episode.
    from highway import episode
    env = Highway(n_rays=8, vehicles=6, episode_seconds=5.0)
    policy = lambda obs: int(obs[0] * 10) % 5    # noqa: E731  (any deterministic policy)
    steps = list(episode(env, policy, seed=3))
    obs, _ = env.reset(seed=3)
    for k, (seen, action, reward, info) in enumerate(steps):
        np.testing.assert_array_equal(seen, obs)
        assert action == policy(obs)
        obs, r, terminated, truncated, i = env.step(action)
        assert (reward, info) == (r, i)
        assert (terminated or truncated) == (k == len(steps) - 1)
