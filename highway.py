"""A multi-lane highway for lane-change decision making, on pymunk.

The paper's agent is a *supervisor*: a few times a second it picks which driver-assistance
(ADAS) function the car runs, and those drive the car between decisions. This is that world: a
straight highway with guard rails, IDM and MOBIL traffic, a LIDAR, and gymnasium's ``reset`` /
``step`` API (without importing gymnasium). x (m) runs along the road, y (m) across it from the
right-hand rail; lane 0 is the rightmost, lane k's centre at y = (k + ½)·lane_width; "left" is
towards higher lanes.

Actions, one a decision step (``decision_hz`` a second)::

    KEEP        0  keep the lane and the cruise set-speed
    ACCELERATE  1  raise the set-speed by speed_step_kmh (capped at speed_max_kmh)
    DECELERATE  2  lower the set-speed by speed_step_kmh (floored at speed_min_kmh)
    LEFT        3  change one lane to the left
    RIGHT       4  change one lane to the right

Between decisions ``physics_hz / decision_hz`` substeps run the ADAS functions: cruise control
(IDM towards the set-speed behind the nearest vehicle ahead in any lane the ego occupies) and
lane changes of ``lane_change_seconds`` (the same direction or no direction lets one run on,
the opposite steers back; towards a road edge it is a *violation*: counted, no more). A lane
change is *counted* (``info["lane_changes"]``) when the lane that holds the ego's centre differs
from the last step's, as in the paper's simulator; its reward is paid per LEFT / RIGHT *decision*
(mid-change too): aborted before the centre crossed it counts nothing, after it counts twice.

Observation: float32, ``n_rays + 6`` values in [0, 1] (`observation_extras`; the LIDAR: lidar.py)::

    [0, n_rays)   LIDAR ranges / lidar_range, ray k at heading + 2πk / n_rays
                  (k = 0 ahead, n_rays/4 left, n_rays/2 behind, 3·n_rays/4 right)
    n_rays + 0    left warning: 1 if changing left now is unsafe (no lane there, or a vehicle in
                  it within 8 m + 2 s of closing speed of the ego's centre), else 0
    n_rays + 1    right warning: the same on the right
    n_rays + 2    front warning: 1 if the gap ahead in the ego's lane is below 5 m + 1.5 s
    n_rays + 3    forward distance: that bumper gap / lidar_range, 1 if none within range
    n_rays + 4    forward vehicle speed / speed_max_kmh, capped at 1; 1 if none within range
    n_rays + 5    own speed / speed_max_kmh, capped at 1

Reward (for evaluation only; imitation never sees it), per decision step (`paper_reward`)::

    longitudinal  (v − v_min) / (v_max − v_min) clipped to [0, 1], v the ego's speed at the
                  step's end, [v_min, v_max] the set-speed band
    lane change   −0.5 per LEFT / RIGHT decision that is not a violation
    overtake      +0.5 per vehicle the ego passed during the step
    violation     −0.1 per lane change towards a road edge
    collision     −10 when the ego touches another vehicle (pymunk's collision detection)

``info`` holds those terms (REWARD_TERMS) and counters since the reset: ``lane_changes``,
``lane_change_decisions`` (LEFT / RIGHT decisions that were not violations), ``overtakes``,
``violations``, ``collision`` (bool), ``distance`` (m), ``speed`` and ``set_speed`` (km/h),
``lane``, ``time``.

Traffic keeps a constant density: a vehicle more than ``traffic_behind`` m behind the ego moves
to the far end of the window, one more than ``traffic_ahead`` ahead behind it (up to
RESPAWN_SPREAD inside the window's end, into a lane with RESPAWN_GAP free, else it waits a
step); both lie beyond the LIDAR's range, so nobody pops up in view. `HighwayBatch` steps B
episodes in lockstep (a leading episode axis, a pymunk space each); `Highway` is a batch of one,
and episode b of a batch reset with seed s is, bit for bit, ``Highway().reset(seed=s)``.
Importing this module registers ``ailrs/Highway-v0`` where gymnasium is already imported (it
never imports gymnasium). ``python highway.py`` shows a short drive in the terminal.
"""

import argparse
import functools
import math
import os
import signal
import sys
import time

import numpy as np
import pymunk

from lidar import Lidar

try:
    import pymunk.batch
except ImportError:   # a pymunk before 7.0: `pymunk_problem` says which versions work
    pass

KEEP, ACCELERATE, DECELERATE, LEFT, RIGHT = 0, 1, 2, 3, 4
ACTION_NAMES = ("keep", "accelerate", "decelerate", "left", "right")

OBSERVATION_EXTRAS = ("left_warning", "right_warning", "front_warning",
                      "forward_distance", "forward_speed", "own_speed")
REWARD_TERMS = ("reward_longitudinal", "reward_lane_change", "reward_overtake",
                "reward_violation", "reward_collision")

KMH = 1.0 / 3.6          # one km/h in m/s
CAR_LENGTH, CAR_WIDTH = 5.0, 2.0   # m: every vehicle (ego included) is a 5 m × 2 m box

# IDM (longitudinal) and MOBIL (lane change) parameters: highway-env's defaults.
IDM_ACC_MAX = 3.0        # a_max, m/s²
IDM_COMFORT_BRAKE = 5.0  # b, m/s²
IDM_TIME_GAP = 1.5       # T, s
IDM_MIN_GAP = 5.0        # s₀, m bumper to bumper (highway-env's 10 m centre to centre)
IDM_DELTA = 4.0          # δ
MAX_BRAKE = 8.0          # m/s², physical limit on any deceleration
MOBIL_GAIN = 0.2         # Δa_th, m/s²: MOBIL's incentive threshold (politeness p = 0)
MOBIL_SAFE_BRAKE = 2.0   # b_safe, m/s²: the new follower may not have to brake harder

# Spacing of traffic at reset and on recycling (centre to centre, same lane).
SPAWN_SPACING, SPAWN_JITTER = 20.0, 5.0   # m between reset slots, each jittered by ±5 m at most
RESPAWN_GAP = 25.0       # m free on both sides of a recycled vehicle in its new lane
RESPAWN_SPREAD = 40.0    # m, a recycled vehicle lands up to this far inside the window's end

# Two 5 m × 2 m boxes can touch only if their centres are closer than their two half-diagonals,
# 2 × 2.69 m; below this distance from the ego, a substep's poses go to pymunk (see _sync_needed).
CONTACT_RADIUS = 2.0 * math.hypot(CAR_LENGTH / 2, CAR_WIDTH / 2) + 1.0

CAT_EGO, CAT_VEHICLE, CAT_RAIL = 0b001, 0b010, 0b100   # pymunk shape-filter categories

# ---------- The configuration: every setting's default, what it may be, and the checks
def number_in(kind, low, high=None, *, above=False):
    """The one range rule of every setting and size: a finite `kind` (int or float) from `low`
    (excluded if `above`) to `high` (None: no bound). The result is an argparse type; its
    `accepts(value)` tells whether a value is allowed, `check(name, value)` returns it as `kind`
    or raises a ValueError naming `name` and the range, `allowed` says the range in words. A
    whole number is an int or numpy integer, never a bool; a number may also be a float."""
    noun = "a whole number" if kind is int else "a number"
    shown = (str if kind is int else "{:g}".format)
    allowed = f"{noun} {'>' if above else '>='} {shown(low)}"
    if high is not None:
        allowed += f" and <= {shown(high)}"
    elif kind is float:
        allowed = "a finite " + allowed[2:]

    def accepts(value):
        if isinstance(value, (np.integer, np.floating)):
            value = value.item()
        whole = isinstance(value, int) and not isinstance(value, bool)
        if not (whole or (kind is float and isinstance(value, float) and math.isfinite(value))):
            return False
        return (low < value if above else low <= value) and (high is None or value <= high)

    def check(name, value):
        if not accepts(value):
            raise ValueError(f"{name} must be {allowed}; got {value!r}")
        return kind(value.item() if isinstance(value, (np.integer, np.floating)) else value)

    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {noun}") from None
        if not accepts(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not {allowed}")
        return value
    parse.allowed, parse.accepts, parse.check = allowed, accepts, check
    return parse


DEFAULTS = dict(
    lanes=5,                 # number of lanes (the paper's simulator: 5), at least 2
    vehicles=12,             # other vehicles around the ego (the paper's: 0 to 32)
    physics_hz=10,           # physics substeps a second
    decision_hz=2,           # supervisor decisions a second; physics_hz must be a multiple
    n_rays=32,               # LIDAR rays (the paper's simulator: 360, which works but is slower)
    lidar_range=80.0,        # m, LIDAR range (the paper's: about 80)
    episode_seconds=40.0,    # s, time limit (truncation); highway-v0 also uses 40 s
    episode_distance=None,   # m, optional distance limit (truncation); None for no limit
    lane_width=3.75,         # m
    speed_min_kmh=60.0,      # cruise set-speed band, km/h
    speed_max_kmh=120.0,
    speed_step_kmh=10.0,     # set-speed change per ACCELERATE / DECELERATE
    start_speed_kmh=90.0,    # ego speed and set-speed at reset
    lane_change_seconds=2.5,  # duration of one lane change (ego and traffic)
    traffic_kmh=(70.0, 100.0),  # desired speeds of other vehicles, drawn uniformly
    traffic_behind=150.0,    # m, traffic window behind the ego (beyond the LIDAR range)
    traffic_ahead=250.0,     # m, traffic window ahead of the ego
)

# The bound of every size, checked (check_config) before anything is allocated: 10**9 rays would
# take 7 GiB, a million lanes the constructor hours. A batch's vehicles (4 to 16 KB each in
# pymunk) and the pairs its leader search compares (40 B each) have bounds of their own: each
# size within its bound does not make their product fit.
MAX_RAYS, MAX_LANES, MAX_VEHICLES, MAX_BATCH = 3600, 100, 1000, 10**4
MAX_BATCH_VEHICLES, MAX_BATCH_PAIRS = 2 * 10**5, 25 * 10**6
_KMH = number_in(float, 0.0, 1000.0, above=True)
_METRES = number_in(float, 0.0, 10**4, above=True)   # each side of the traffic window
# What each setting, and each size of a batch, may be; every duration, distance and rate is
# bounded too, so that no step or reset runs for ever.
CONFIG_RANGES = dict(
    lanes=number_in(int, 2, MAX_LANES), vehicles=number_in(int, 0, MAX_VEHICLES),
    physics_hz=number_in(int, 1, 1000), decision_hz=number_in(int, 1, 1000),
    n_rays=number_in(int, 1, MAX_RAYS), lidar_range=_METRES,
    episode_seconds=number_in(float, 0.0, 86400.0, above=True),
    episode_distance=number_in(float, 0.0, 10**7, above=True),   # or None
    lane_width=number_in(float, 0.0, 100.0, above=True),
    speed_min_kmh=_KMH, speed_max_kmh=_KMH, speed_step_kmh=_KMH, start_speed_kmh=_KMH,
    lane_change_seconds=number_in(float, 0.0, 3600.0, above=True),
    traffic_kmh=_KMH,        # each of (low, high)
    traffic_behind=_METRES, traffic_ahead=_METRES,
    # a batch: its episodes, its vehicles (the egos included), its leader search's pairs
    size=number_in(int, 1, MAX_BATCH), batch_vehicles=number_in(int, 1, MAX_BATCH_VEHICLES),
    batch_pairs=number_in(int, 1, MAX_BATCH_PAIRS),
)


def check_config(c, size=1):
    """ValueError naming the first setting of the config `c` (DEFAULTS with changes), or size
    of a batch of `size` episodes, that is not allowed, and what is: an unknown key, a value
    outside CONFIG_RANGES, or settings that do not agree."""
    unknown = sorted(set(c) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"unknown config keys {unknown}; allowed: {sorted(DEFAULTS)}")
    rule = CONFIG_RANGES
    size = rule["size"].check("size (the number of episodes)", size)
    for key in DEFAULTS:
        if key == "traffic_kmh":
            lo_hi = c[key]
            if not (isinstance(lo_hi, (tuple, list, np.ndarray)) and len(lo_hi) == 2
                    and all(map(rule[key].accepts, lo_hi)) and lo_hi[0] <= lo_hi[1]):
                raise ValueError(f"traffic_kmh must be (low, high) with low <= high, each "
                                 f"{rule[key].allowed}; got {lo_hi!r}")
        elif not (key == "episode_distance" and c[key] is None):
            rule[key].check(key, c[key])
    if c["physics_hz"] % c["decision_hz"]:
        raise ValueError(f"physics_hz ({c['physics_hz']}) must be a whole multiple of "
                         f"decision_hz ({c['decision_hz']})")
    if c["speed_min_kmh"] >= c["speed_max_kmh"]:
        raise ValueError("speed_min_kmh must be below speed_max_kmh, got "
                         f"{c['speed_min_kmh']} and {c['speed_max_kmh']}")
    if not c["speed_min_kmh"] <= c["start_speed_kmh"] <= c["speed_max_kmh"]:
        raise ValueError(f"start_speed_kmh must lie in [speed_min_kmh, speed_max_kmh], "
                         f"got {c['start_speed_kmh']}")
    for key in ("traffic_behind", "traffic_ahead"):
        if c[key] <= c["lidar_range"] + RESPAWN_SPREAD:
            raise ValueError(f"{key} ({c[key]} m) must exceed lidar_range "
                             f"({c['lidar_range']} m) + {RESPAWN_SPREAD:g} m, so recycled "
                             "traffic appears out of view")
    capacity = len(reset_slots(c, 0))
    if c["vehicles"] > capacity:
        raise ValueError(f"vehicles={c['vehicles']} do not fit: at most {capacity} for lanes="
                         f"{c['lanes']} (one per {SPAWN_SPACING:g} m of lane in the "
                         f"{c['traffic_behind'] + c['traffic_ahead']:g} m traffic window, "
                         "minus the ego's clearance)")
    n = int(c["vehicles"]) + 1
    rule["batch_vehicles"].check(f"size × (vehicles + 1), the batch's vehicles ({size} × {n})",
                                 size * n)
    rule["batch_pairs"].check(f"size × (vehicles + 1)², the pairs its leader search compares "
                              f"({size} × {n}²)", size * n * n)
    return size


def reset_slots(c, ego_lane):
    """Candidate (lane, x) places for traffic at reset (config `c`), the ego at x = 0:
    SPAWN_SPACING apart in each lane, none within 40 m ahead / 30 m behind the ego in its lane
    nor within 12 m of it in any lane, so that the ego starts with room."""
    xs = np.arange(-c["traffic_behind"] + SPAWN_JITTER, c["traffic_ahead"] - SPAWN_JITTER,
                   SPAWN_SPACING)
    return [(lane, float(x)) for lane in range(c["lanes"]) for x in xs
            if not (abs(x) < 12.0 or (lane == ego_lane and -30.0 < x < 40.0))]


def reset_traffic(c, rng, ego_lane, ego_speed_kmh, traffic=None):
    """Where the vehicles of config `c` start, the ego first at x = 0: their x (m), lane and
    desired speed v0 (m/s), arrays of vehicles + 1. The other vehicles take random
    `reset_slots`, jittered, at random speeds from `rng`; or the hand-built scene `traffic`."""
    n_vehicles = int(c["vehicles"])
    x, lane_from, v0 = (np.zeros(n_vehicles + 1), np.zeros(n_vehicles + 1, dtype=np.int64),
                        np.empty(n_vehicles + 1))
    lane_from[0] = ego_lane
    v0[0] = ego_speed_kmh * KMH
    if traffic is not None:
        place_scene(c, traffic, x, lane_from, v0)
    else:
        slots = reset_slots(c, ego_lane)
        chosen = rng.choice(len(slots), size=n_vehicles, replace=False)
        for i, s in enumerate(chosen, start=1):
            lane_from[i], x[i] = slots[s]
        x[1:] += rng.uniform(-SPAWN_JITTER, SPAWN_JITTER, n_vehicles)
        lo, hi = c["traffic_kmh"]
        v0[1:] = rng.uniform(lo, hi, n_vehicles) * KMH
    return x, lane_from, v0


def place_scene(c, traffic, x, lane_from, v0):
    """Put the other vehicles where a hand-built scene `traffic` says (see
    `HighwayBatch.reset_episode`), in the arrays x, lane_from and v0 of `reset_traffic`."""
    lanes, n_vehicles = int(c["lanes"]), int(c["vehicles"])
    try:
        rows = [(int(lane), float(x), float(kmh)) for lane, x, kmh in traffic]
    except (TypeError, ValueError):
        raise ValueError("traffic must be a list of (lane, x, speed_kmh) triples, "
                         f"got {traffic!r}") from None
    if len(rows) != n_vehicles:
        raise ValueError(f"traffic has {len(rows)} vehicles but the env was built with "
                         f"vehicles={n_vehicles}")
    for i, (lane, xi, kmh) in enumerate(rows, start=1):
        if not (0 <= lane < lanes and math.isfinite(xi) and math.isfinite(kmh) and kmh >= 0):
            raise ValueError(f"traffic entry {i - 1} {rows[i - 1]}: lane must be in "
                             f"0..{lanes - 1}, x finite, speed_kmh >= 0")
        lane_from[i], x[i], v0[i] = lane, xi, kmh * KMH
    for lane in range(lanes):  # the ego (x = 0) included
        xs = np.sort(x[lane_from == lane])
        if np.any(np.diff(xs) < CAR_LENGTH):
            raise ValueError(f"traffic: two vehicles (or one and the ego) overlap in lane {lane}")


# ---------- Tiny stand-ins for gymnasium.spaces.Discrete and Box.
class _Space:
    def seed(self, seed=None):
        self.np_random = np.random.default_rng(seed)


class Discrete(_Space):
    """The integers {0, ..., n − 1}, like ``gymnasium.spaces.Discrete``."""

    def __init__(self, n, seed=None):
        self.n, self.shape, self.dtype = int(n), (), np.int64
        self.seed(seed)

    def sample(self):
        return int(self.np_random.integers(self.n))

    def contains(self, x):
        return _as_action(x, self.n) is not None


class Box(_Space):
    """A box [low, high]^shape of floats, like ``gymnasium.spaces.Box``."""

    def __init__(self, low, high, shape, dtype=np.float32, seed=None):
        self.low, self.high = float(low), float(high)
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        self.seed(seed)

    def sample(self):
        return self.np_random.uniform(self.low, self.high, self.shape).astype(self.dtype)

    def contains(self, x):
        x = np.asarray(x)
        return (x.shape == self.shape and np.can_cast(x.dtype, self.dtype, "same_kind")
                and bool(np.all((x >= self.low) & (x <= self.high))))


def _as_action(action, n):
    """``action`` (an int, a numpy integer or an integer array of shape ()) as a plain int if it
    is a whole number in [0, n), else None."""
    if isinstance(action, np.ndarray) and action.shape == () and action.dtype.kind in "iu":
        action = action.item()
    return int(action) if number_in(int, 0, n - 1).accepts(action) else None


def _checked_actions(actions, active):
    """``actions``, one per episode (like `active`, (B,)), as an int64 array; a ValueError that
    lists the valid ones unless each of an `active` episode is an int of the action set."""
    array = np.asarray(actions)
    if array.shape != active.shape or array.dtype.kind not in "iu" or np.any(
            active & ((array < 0) | (array >= len(ACTION_NAMES)))):
        valid = ", ".join(f"{i} {name.upper()}" for i, name in enumerate(ACTION_NAMES))
        raise ValueError(f"actions must hold one action per episode ({len(active)}), each one "
                         f"of the ints {valid}; got {actions!r:.200}")
    return array.astype(np.int64)


# ---------- The traffic models, functions of numpy arrays: IDM, MOBIL, the lane change's profile
_IDM_DV_SCALE = 1.0 / (2.0 * math.sqrt(IDM_ACC_MAX * IDM_COMFORT_BRAKE))   # 1 / (2√(a_max b))


def idm_acceleration(v, v0, gap, v_lead):
    """IDM acceleration (m/s²), vectorised: a_max [1 − (v/v₀)^δ − (s*/s)²] clipped to
    [−MAX_BRAKE, a_max], s* = s₀ + max(0, v T + v Δv / (2√(a_max b))), Δv = v − v_lead, ``gap``
    the bumper gap s to the leader (``inf`` with none, which drops the interaction term)."""
    free = (v / np.maximum(v0, 0.1)) ** IDM_DELTA
    s_star = IDM_MIN_GAP + np.maximum(0.0, v * (IDM_TIME_GAP + (v - v_lead) * _IDM_DV_SCALE))
    interaction = (s_star / np.maximum(gap, 0.1)) ** 2  # 0 when gap is inf
    return np.maximum(np.minimum(IDM_ACC_MAX * (1.0 - free - interaction), IDM_ACC_MAX),
                      -MAX_BRAKE)


def mobil_incentive(acc_new, acc_now):
    """MOBIL's incentive at politeness p = 0 (the followers' term drops out): the changing
    vehicle's own gain ã_c − a_c, its IDM acceleration behind its new leader less that behind
    its leader now. The *incentive criterion*: it exceeds Δa_th = MOBIL_GAIN."""
    return acc_new - acc_now


def mobil_safety_criterion(acc_new, acc_follower_new, has_follower):
    """MOBIL's *safety criterion*: the new follower (if any) would brake no harder than b_safe
    = MOBIL_SAFE_BRAKE, ã_n ≥ −b_safe; beyond MOBIL, neither would the changing vehicle, ã_c ≥
    −b_safe, which rules out moving in beside or just behind another vehicle."""
    b_safe = MOBIL_SAFE_BRAKE
    return (acc_new >= -b_safe) & (~has_follower | (acc_follower_new >= -b_safe))


def mobil_gain(x, v, v0, lane, occupancy, idle, lanes, direction, acc_now):
    """(B, n): each vehicle's gain from moving one lane in `direction` (-1 right, +1 left) now:
    MOBIL's incentive where its safety criterion holds, -inf where the move is not allowed (no
    lane there, not `idle`) or not safe. Per vehicle (B, n): x, v, v0, lane, occupancy (bit k:
    it occupies lane k) and acc_now, its IDM acceleration in its lane."""
    target = lane + direction
    allowed = idle & (target >= 0) & (target < lanes)
    # in_target[b, i, j]: vehicle j occupies the lane vehicle i would move to.
    in_target = ((occupancy[:, None, :] >> np.maximum(target, 0)[:, :, None]) & 1) == 1
    dx = x[:, None, :] - x[:, :, None]   # dx[b, i, j] = x_j − x_i
    ahead = np.where(in_target & (dx > 0.0), dx, np.inf)
    behind = np.where(in_target & (dx <= 0.0), -dx, np.inf)
    # The new leader and follower there (none: vehicle 0 at an infinite gap, no interaction),
    # and IDM's accelerations behind the new leader (ã_c) and of the new follower (ã_n).
    lead, follower = np.argmin(ahead, axis=2), np.argmin(behind, axis=2)
    b, i = np.arange(len(x))[:, None], np.arange(x.shape[1])
    acc_new = idm_acceleration(v, v0, ahead[b, i, lead] - CAR_LENGTH, v[b, lead])
    behind_gap = behind[b, i, follower]
    acc_follower = idm_acceleration(v[b, follower], v0[b, follower], behind_gap - CAR_LENGTH, v)
    safe = mobil_safety_criterion(acc_new, acc_follower, ~np.isinf(behind_gap))
    return np.where(allowed & safe, mobil_incentive(acc_new, acc_now), -np.inf)


def smoothstep(p):
    """Lateral profile of a lane change: 0 → 1 with zero slope at both ends."""
    return p * p * (3.0 - 2.0 * p)


# ---------- The paper's reward and the observation's extras (see the module docstring)
def paper_reward(v, v_min, v_max, active, change_decided, violation, passed, collided):
    """One decision step's reward and its terms (REWARD_TERMS), each (B,), 0 where not `active`,
    from the egos' speeds v, the set-speed band [v_min, v_max], and per episode a LEFT / RIGHT
    decision that changes lanes or is a `violation`, the vehicles `passed`, `collided`."""
    longitudinal = np.clip((v - v_min) / (v_max - v_min), 0.0, 1.0)
    terms = {"reward_longitudinal": np.where(active, longitudinal, 0.0),
             "reward_lane_change": np.where(change_decided, -0.5, 0.0),
             "reward_overtake": 0.5 * passed,
             "reward_violation": np.where(violation, -0.1, 0.0),
             "reward_collision": np.where(collided, -10.0, 0.0)}
    return sum(terms[key] for key in REWARD_TERMS), terms   # added in REWARD_TERMS' order


def observation_extras(x, v, occupancy, lane, lanes, lidar_range, v_max):
    """The six extras of the observation, (E, 6), in E episodes with `lanes` lanes, from each
    vehicle's (ego first) position x, speed v and `occupancy` (bit k set: it occupies lane k),
    each (E, n), and `lane`, the lane that holds the ego's centre (E,)."""
    occ = occupancy[:, 1:]
    dx = x[:, 1:] - x[:, :1]
    # The vehicle ahead in the ego's lane: bumper gap and speed.
    ahead = np.where(((occ >> lane[:, None]) & 1 == 1) & (dx > 0.0), dx, np.inf)
    if x.shape[1] > 1:
        j = np.argmin(ahead, axis=1)
        gap = ahead.min(axis=1) - CAR_LENGTH
        v_ahead = v[np.arange(len(x)), 1 + j]
    else:
        gap, v_ahead = np.full(len(x), np.inf), np.zeros(len(x))
    seen = gap < lidar_range
    # Side warnings: no lane there, or a vehicle in it within the zone a change of about 2 s
    # needs: a car length + 3 m either side, stretched by 2 s of any closing speed.
    dv = v[:, 1:] - v[:, :1]
    near = ((dx > -(CAR_LENGTH + 3.0 + 2.0 * np.maximum(dv, 0.0)))
            & (dx < CAR_LENGTH + 3.0 + 2.0 * np.maximum(-dv, 0.0)))
    near_lanes = np.bitwise_or.reduce(np.where(near, occ, 0), axis=1)
    left = (lane + 1 >= lanes) | (((near_lanes >> (lane + 1)) & 1) == 1)
    right = (lane == 0) | (((near_lanes >> np.maximum(lane - 1, 0)) & 1) == 1)
    return np.stack([
        left, right, gap < IDM_MIN_GAP + IDM_TIME_GAP * v[:, 0],          # the warnings
        np.where(seen, np.maximum(gap, 0.0) / lidar_range, 1.0),         # forward distance
        np.where(seen, np.minimum(v_ahead / v_max, 1.0), 1.0),            # forward speed
        np.minimum(v[:, 0] / v_max, 1.0)], axis=1)                       # own speed


# The pymunk this file runs on: the pose sync uses pymunk.batch (7.0, experimental: it may change
# in any minor release) and get_body_layout (7.4). setup.cfg installs this range.
PYMUNK_VERSIONS = ">=7.4,<7.5"
PYMUNK_CALLS = ("batch.get_body_layout", "batch.get_space_bodies", "batch.set_space_bodies",
                "batch.Buffer", "batch.BodyFields", "Space.on_collision")


def pymunk_problem():
    """None where the installed pymunk has every call this file makes; otherwise one line that
    names the version, what it lacks and the versions that work."""
    missing = [f"pymunk.{name}" for name in PYMUNK_CALLS if functools.reduce(
        lambda owner, part: getattr(owner, part, None), name.split("."), pymunk) is None]
    if not missing:
        return None
    return (f"pymunk {getattr(pymunk, 'version', '?')} lacks {', '.join(missing)}: the highway "
            f"runs on pymunk{PYMUNK_VERSIONS} (pip install 'pymunk{PYMUNK_VERSIONS}')")


# ---------- The environment: B episodes stepped together (`HighwayBatch`), and one (`Highway`)
class HighwayBatch:
    """``size`` (1 to MAX_BATCH) independent episodes of the highway, stepped in lockstep: the
    only implementation of the dynamics (`Highway` is a batch of one). The numpy state has a
    leading episode axis (``x[b, i]``: vehicle i, 0 the ego, of episode b); each episode has its
    own pymunk space and generator. An episode that ends stays ended, its rows frozen, until it
    is reset (`done`). Every keyword of ``DEFAULTS`` can be given; ``render_mode``: None or
    ``"ansi"``."""

    metadata = {"render_modes": ["ansi"]}

    # ------------------------------------------------------------------ the state
    def __init__(self, size, render_mode=None, **config):
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        problem = pymunk_problem()
        if problem:
            raise RuntimeError(problem)
        self.render_mode = render_mode
        self.config = c = dict(DEFAULTS, **config)
        self.size = check_config(c, size)   # every size, before anything is built
        self.lanes, self.n_vehicles = int(c["lanes"]), int(c["vehicles"])
        self.substeps = int(c["physics_hz"]) // int(c["decision_hz"])
        self.dt, self.lane_width = 1.0 / int(c["physics_hz"]), float(c["lane_width"])
        self.v_min, self.v_max = c["speed_min_kmh"] * KMH, c["speed_max_kmh"] * KMH
        self.lidar = Lidar(int(c["n_rays"]), float(c["lidar_range"]))
        self.max_steps = int(round(c["episode_seconds"] * int(c["decision_hz"])))
        self.mobil_every = int(c["decision_hz"])   # MOBIL once a second, as in highway-env

        self.action_space = Discrete(len(ACTION_NAMES))
        self.observation_space = Box(0.0, 1.0, (self.lidar.n_rays + len(OBSERVATION_EXTRAS),))
        self.np_random = [np.random.default_rng() for _ in range(self.size)]

        B, n = self.size, self.n_vehicles + 1
        self.x = np.zeros((B, n))                          # m along the road
        self.y = np.zeros((B, n))                          # m across it
        self.v = np.zeros((B, n))                          # m/s
        self.v0 = np.zeros((B, n))                         # IDM desired speeds (see set_speed)
        self.heading = np.zeros((B, n))                    # rad
        self.lane_from = np.zeros((B, n), dtype=np.int64)  # the lane a vehicle is in ...
        self.lane_to = np.zeros((B, n), dtype=np.int64)    # ... and the one it moves to
        self.lane_change_progress = np.ones((B, n))        # 0 to 1; 1 = not changing lanes
        self._lead = np.zeros((B, n), dtype=np.int64)      # each vehicle's leader (see below)
        self._has_lead = np.zeros((B, n), dtype=bool)
        self.steps = np.zeros(B, dtype=np.int64)           # decision steps since the reset
        self.time = np.zeros(B)                            # s since the reset
        self.counted_lane = np.zeros(B, dtype=np.int64)    # the ego's lane as last counted
        self.counters = {key: np.zeros(B, dtype=np.int64) for key in (
            "lane_changes", "lane_change_decisions", "overtakes", "violations")}
        self.counters["collision"] = np.zeros(B, dtype=bool)
        self.done = np.ones(B, dtype=bool)                 # needs a reset
        self._ever_reset = np.zeros(B, dtype=bool)
        self._obs = np.zeros((B,) + self.observation_space.shape, dtype=np.float32)
        # Rails long enough for the longest episode at top speed, and the traffic beyond it.
        rail_length = (c["episode_seconds"] * self.v_max + c["traffic_ahead"]
                       + self.lidar.max_range + 1000.0)
        self.world = PymunkWorld(B, self.n_vehicles, self.lanes * self.lane_width, rail_length,
                                 self.dt)

    @property
    def set_speed(self):
        """(B,) the egos' cruise set-speeds (m/s), which ACCELERATE and DECELERATE change: the
        egos' column of `v0` (IDM's desired speeds), a view."""
        return self.v0[:, 0]

    # ------------------------------------------------------------------ reset
    def reset(self, seeds=None, options=None):
        """Start every episode, b from ``seeds[b]`` (None continues its generator), with the
        same ``options`` (see `reset_episode`). Returns ``(observations (B, n_obs) float32,
        info)``, info a dict of (B,) arrays."""
        seeds = [None] * self.size if seeds is None else list(seeds)
        if len(seeds) != self.size:
            raise ValueError(f"seeds must hold one seed per episode ({self.size}); "
                             f"got {len(seeds)}")
        for b, seed in enumerate(seeds):
            self.reset_episode(b, seed=seed, options=options, observe=False)
        everyone = np.arange(self.size)
        self._obs[everyone] = self._observations(everyone)
        return self._obs.copy(), self._info(everyone, self._zero_terms())

    def reset_episode(self, b, *, seed=None, options=None, observe=True):
        """Start episode b alone; its ``(observation, info)`` if ``observe``. ``seed`` re-seeds
        its generator (None continues it; the first draws one from the OS, as gymnasium does).
        ``options``: ``ego_lane`` (default: random), ``ego_speed_kmh`` (its speed and set-speed;
        default ``start_speed_kmh``), ``traffic``: a hand-built scene of exactly ``vehicles``
        ``(lane, x, speed_kmh)``, x in m from the ego, each at its desired speed (for tests and
        exercises). All is checked before the episode changes."""
        if seed is not None:
            seed = number_in(int, 0).check("seed", seed)    # or None
        rng = self.np_random[b] if seed is None else np.random.default_rng(seed)
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict or None, got {options!r:.60}")
        options, allowed = dict(options or {}), ["ego_lane", "ego_speed_kmh", "traffic"]
        unknown = [key for key in options if key not in allowed]
        if unknown:
            raise ValueError(f"unknown reset options {unknown!r:.100}; allowed: {allowed}")
        c = self.config
        lane = options.get("ego_lane")
        ego_lane = int(rng.integers(self.lanes)) if lane is None else _as_action(lane, self.lanes)
        if ego_lane is None:
            raise ValueError(f"ego_lane must be a lane in 0..{self.lanes - 1}, got {lane!r}")
        ego_speed = options.get("ego_speed_kmh", c["start_speed_kmh"])
        number_in(float, c["speed_min_kmh"], c["speed_max_kmh"]).check("ego_speed_kmh", ego_speed)

        x, lane_from, v0 = reset_traffic(c, rng, ego_lane, ego_speed, options.get("traffic"))
        self.np_random[b] = rng
        self.x[b], self.lane_from[b], self.v0[b] = x, lane_from, v0
        self.lane_to[b], self.v[b], self.lane_change_progress[b], self.heading[b] = \
            lane_from, v0, 1.0, 0.0
        self.y[b] = self._lateral_position(b)
        self.steps[b], self.time[b], self.counted_lane[b] = 0, 0.0, ego_lane
        for counter in self.counters.values():
            counter[b] = 0
        self.world.sync([b], self.x, self.y, self.heading)
        self.world.touched[b], self.done[b], self._ever_reset[b] = False, False, True
        if observe:
            episodes = np.array([b])
            self._obs[b] = self._observations(episodes)[0]
            return self._obs[b].copy(), self._info(episodes, self._zero_terms())
        return None

    # ------------------------------------------------------------------ whole episodes
    def run_episodes(self, act, seeds, max_steps=None):
        """Episode b from ``seeds[b]`` for every b, in lockstep until each has ended or taken
        ``max_steps`` steps: the one batched episode loop (training, DAgger, evaluation).
        ``act(observations (B, n_obs), running (B,)) -> actions (B,)`` decides each step (the
        actions of episodes not running are ignored). Returns ``(observations (B, T, n_obs),
        actions (B, T), rewards (B, T), infos, lengths (B,))``: episode b is its first
        ``lengths[b]`` steps, ``infos[t]`` step t's info (`info_of`: one episode's)."""
        obs, _ = self.reset(seeds)
        running, lengths = ~self.done, np.zeros(self.size, dtype=np.int64)
        observations, actions, rewards, infos = [], [], [], []
        while running.any():
            action = np.asarray(act(obs, running))
            observations.append(obs)
            actions.append(action)
            obs, reward, _, _, info = self.step(action)
            rewards.append(reward)
            infos.append(info)
            lengths += running
            running &= ~self.done
            if max_steps is not None:
                running &= lengths < max_steps
        return (np.stack(observations, axis=1), np.stack(actions, axis=1),
                np.stack(rewards, axis=1), infos, lengths)

    # ---------------------------------- a decision step: the five phases, each with its helpers
    def step(self, actions):
        """Advance every running episode one decision step with ``actions`` (B,) (those of ended
        episodes are ignored). Returns ``(observations, rewards, terminated, truncated, info)``,
        each (B, ...); an ended episode's row repeats its last observation, reward 0, flags
        False. The five phases follow, in order."""
        active = ~self.done                    # the episodes that take this step
        if not active.any():
            raise RuntimeError("call reset() before step(), and again after an episode ends "
                               "(terminated or truncated)")
        actions = _checked_actions(actions, active)
        change_decided, violation = self._supervisor_decision(active, actions)
        self._traffic_decisions(active)
        collided, passed = self._physics(active)
        reward, terms, terminated, truncated = self._outcome(active, change_decided, violation,
                                                             passed, collided)
        episodes = np.flatnonzero(active)
        self._obs[episodes] = self._observations(episodes)
        return self._obs.copy(), reward, terminated, truncated, self._info(np.arange(self.size),
                                                                          terms)

    def _supervisor_decision(self, active, actions):
        """Phase 1, the paper's decision: each ego's ADAS command changes its set-speed or starts,
        continues or aborts a lane change. Returns the (B,) masks of the LEFT/RIGHT decisions
        that are lane changes and of those that are violations (towards a road edge)."""
        step = self.config["speed_step_kmh"] * KMH
        set_speed = self.set_speed   # a view: writing to it sets the egos' set-speeds
        faster, slower = active & (actions == ACCELERATE), active & (actions == DECELERATE)
        set_speed[faster] = np.minimum(set_speed[faster] + step, self.v_max)
        set_speed[slower] = np.maximum(set_speed[slower] - step, self.v_min)
        commands = active & (actions >= LEFT)   # LEFT or RIGHT
        accepted = self._command_lane_changes(commands, np.where(actions == LEFT, 1, -1))
        change_decided, violation = commands & accepted, commands & ~accepted
        self.counters["lane_change_decisions"] += change_decided
        self.counters["violations"] += violation
        return change_decided, violation

    def _command_lane_changes(self, commands, direction):
        """Start, continue or abort the lane change of each ego with a command (direction +1
        left, -1 right). False where the command is a violation (towards a road edge)."""
        ego_from, ego_to = self.lane_from[:, 0].copy(), self.lane_to[:, 0].copy()
        changing = ego_to != ego_from
        # Abort: steer back. Swapping the lanes and mirroring the progress keeps the lateral
        # position where it is; the manoeuvre then runs back to the old lane.
        abort = commands & changing & (np.sign(ego_to - ego_from) != direction)
        self.lane_from[abort, 0], self.lane_to[abort, 0] = ego_to[abort], ego_from[abort]
        self.lane_change_progress[abort, 0] = 1.0 - self.lane_change_progress[abort, 0]
        target = ego_from + direction
        start = commands & ~changing & (target >= 0) & (target < self.lanes)
        self.lane_to[start, 0] = target[start]
        self.lane_change_progress[start, 0] = 0.0
        return changing | start

    def _traffic_decisions(self, active):
        """Phase 2, the other drivers: traffic that left the window comes back, every vehicle
        finds its leader (IDM follows it), and MOBIL picks lane changes once a second."""
        self._recycle_traffic(active)
        self._find_leaders(slice(None) if active.all() else np.flatnonzero(active))
        self._traffic_lane_changes(active & (self.steps % self.mobil_every == 0))

    def _recycle_traffic(self, active):
        """Move vehicles that left the traffic window to its other end, where there is room."""
        c = self.config
        rel = self.x[:, 1:] - self.x[:, :1]
        far = active[:, None] & ((rel < -c["traffic_behind"]) | (rel > c["traffic_ahead"]))
        lo, hi = c["traffic_kmh"]
        for b in np.flatnonzero(far.any(axis=1)):
            rng = self.np_random[b]
            x, lane_from, lane_to = self.x[b], self.lane_from[b], self.lane_to[b]
            for i in np.flatnonzero(far[b]) + 1:
                if x[i] < x[0]:
                    x_new = x[0] + c["traffic_ahead"] - rng.uniform(0.0, RESPAWN_SPREAD)
                else:
                    x_new = x[0] - c["traffic_behind"] + rng.uniform(0.0, RESPAWN_SPREAD)
                for lane in rng.permutation(self.lanes):
                    in_lane = (lane_from == lane) | (lane_to == lane)
                    in_lane[i] = False
                    if np.all(np.abs(x[in_lane] - x_new) >= RESPAWN_GAP):
                        x[i] = x_new
                        lane_from[i] = lane_to[i] = lane
                        self.lane_change_progress[b, i] = 1.0
                        self.v0[b, i] = rng.uniform(lo, hi) * KMH
                        self.v[b, i] = self.v0[b, i]
                        break
                # No free lane: the vehicle stays where it is and is tried again next step.
            self.y[b] = self._lateral_position(b)

    def _find_leaders(self, episodes=slice(None)):
        """Each vehicle's leader in `episodes` (default all), the nearest vehicle ahead in one of
        its lanes (O(n²) in numpy): at each decision step and when a lane change starts or ends
        (in between, occupancy does not change and IDM keeps every vehicle behind its leader)."""
        occ, x = self._occupancy(episodes), self.x[episodes]
        dx = x[:, None, :] - x[:, :, None]  # dx[b, i, j] = x_j − x_i
        dx[((occ[:, None, :] & occ[:, :, None]) == 0) | (dx <= 0.0)] = np.inf
        self._lead[episodes] = np.argmin(dx, axis=2)
        self._has_lead[episodes] = np.isfinite(dx.min(axis=2))

    def _occupancy(self, episodes=slice(None)):
        """Bit mask of the lanes each vehicle occupies, in `episodes` (default all): its
        lane, and during a lane change also the lane it is moving to (bit k set = lane k)."""
        return (1 << self.lane_from[episodes]) | (1 << self.lane_to[episodes])

    def _traffic_lane_changes(self, due):
        """MOBIL for every other vehicle not changing lanes, in the episodes where it is `due`:
        each moves to the side where its gain (`mobil_gain`) is larger, if that exceeds
        MOBIL_GAIN."""
        idle = self.lane_to == self.lane_from
        idle[:, 0] = False  # the ego is the supervisor's
        episodes = np.flatnonzero(due & idle.any(axis=1))
        if len(episodes) == 0:
            return
        x, v, v0 = self.x[episodes], self.v[episodes], self.v0[episodes]
        lane, occupancy = self.lane_from[episodes], self._occupancy(episodes)
        acc_now = idm_acceleration(v, v0, *self._leader_gaps(episodes))
        gain = np.stack([mobil_gain(x, v, v0, lane, occupancy, idle[episodes], self.lanes,
                                    direction, acc_now)
                         for direction in (-1, +1)], axis=1)   # (B', 2, n): right, left
        side = np.argmax(gain, axis=1)  # 0 right, 1 left; ties go right (keep-right habit)
        start = gain.max(axis=1) > MOBIL_GAIN   # MOBIL's incentive criterion on the better side
        self.lane_to[episodes] = np.where(start, lane + 2 * side - 1, self.lane_to[episodes])
        self.lane_change_progress[episodes] = np.where(start, 0.0,
                                                       self.lane_change_progress[episodes])
        self._find_leaders(episodes[start.any(axis=1)])

    def _physics(self, active):
        """Phase 3, the substeps of IDM and the lane changes, with pymunk's collision detection
        (an episode whose ego touches another vehicle moves no further). Returns (B,): which
        collided, and how many vehicles each ego passed."""
        ahead_before = self.x[:, 1:] > self.x[:, :1]
        running = active.copy()     # not yet touched another vehicle in this decision step
        for substep in range(self.substeps):
            self._physics_substep(running)
            synced = np.flatnonzero(running & self._sync_needed(substep == self.substeps - 1))
            self.world.sync(synced, self.x, self.y, self.heading)
            if self.world.touched.any():     # pymunk saw an ego touch another vehicle
                running &= ~self.world.touched
                if not running.any():
                    break
        collided = active & self.world.touched
        passed = np.count_nonzero(ahead_before & (self.x[:, 1:] <= self.x[:, :1]), axis=1)
        return collided, np.where(active, passed, 0)

    def _physics_substep(self, running):
        """One physics substep in the episodes that are `running`: IDM for every vehicle, then
        the lane changes' lateral manoeuvres, then the poses. The other episodes are kept as
        they are."""
        dt = self.dt
        frozen = ~running[:, None]   # (B, 1): the episodes whose vehicles stay where they are
        acc = idm_acceleration(self.v, self.v0, *self._leader_gaps())
        v = np.maximum(self.v + acc * dt, 0.0)
        self.v = np.where(frozen, self.v, v)
        self.x = np.where(frozen, self.x, self.x + v * dt)
        changing = self.lane_to != self.lane_from
        if changing.any():
            duration = self.config["lane_change_seconds"]
            progress = np.where(changing,
                                np.minimum(self.lane_change_progress + dt / duration, 1.0), 1.0)
            arrived = changing & (progress >= 1.0) & running[:, None]   # manoeuvres completed
            self.lane_from = np.where(arrived, self.lane_to, self.lane_from)
            lateral_speed = ((self.lane_to - self.lane_from) * self.lane_width
                             * 6.0 * progress * (1.0 - progress) / duration)
            heading = np.arctan2(lateral_speed, np.maximum(v, 0.1))
            self.lane_change_progress = np.where(frozen, self.lane_change_progress, progress)
            self.heading = np.where(frozen, self.heading, heading)
            if arrived.any():
                self._find_leaders(np.flatnonzero(arrived.any(axis=1)))
        elif self.heading.any():
            # No lane change anywhere: every progress is 1 and every heading 0.
            self.heading = np.where(frozen, self.heading, 0.0)
        self.y = np.where(frozen, self.y, self._lateral_position())
        self.time = np.where(running, self.time + dt, self.time)

    def _leader_gaps(self, episodes=slice(None)):
        """Bumper gap to (inf: none) and speed of each vehicle's leader, in `episodes` or all."""
        x, v, lead = self.x[episodes], self.v[episodes], self._lead[episodes]
        b = np.arange(len(x))[:, None]
        gap = np.where(self._has_lead[episodes], x[b, lead] - x - CAR_LENGTH, np.inf)
        return gap, v[b, lead]

    def _lateral_position(self, episodes=slice(None)):
        """Each vehicle's y in `episodes` (an episode index, indices or, by default, all)."""
        w = self.lane_width
        y_from = (self.lane_from[episodes] + 0.5) * w
        y_to = (self.lane_to[episodes] + 0.5) * w
        return y_from + (y_to - y_from) * smoothstep(self.lane_change_progress[episodes])

    def _sync_needed(self, last_substep):
        """(B,) bool: the episodes whose space gets this substep's poses: all after the last (for
        the LIDAR), before it those with a vehicle within CONTACT_RADIUS of the ego (pymunk sees
        a contact only between boxes that overlap: skipping the others changes nothing)."""
        if last_substep:
            return np.ones(self.size, dtype=bool)
        dx = self.x[:, 1:] - self.x[:, :1]
        dy = self.y[:, 1:] - self.y[:, :1]
        return np.any(dx * dx + dy * dy < CONTACT_RADIUS ** 2, axis=1)

    def _outcome(self, active, change_decided, violation, passed, collided):
        """Phase 4: the counters, the reward (`paper_reward`), and the ends: terminated by a
        collision, truncated by the limits. Returns (reward, terms, terminated, truncated)."""
        c = self.config
        self.steps += active
        self.counters["overtakes"] += passed
        lane = self._ego_lanes()
        changed = active & (lane != self.counted_lane)   # a lane change is counted here
        self.counters["lane_changes"] += changed
        self.counted_lane = np.where(changed, lane, self.counted_lane)
        self.counters["collision"] |= collided
        reward, terms = paper_reward(self.v[:, 0], self.v_min, self.v_max, active,
                                     change_decided, violation, passed, collided)
        limit = self.steps >= self.max_steps
        if c["episode_distance"] is not None:   # the distance from x = 0 at the reset
            limit = limit | (self.x[:, 0] >= c["episode_distance"])
        truncated = active & ~collided & limit   # terminated: collided
        self.done |= collided | truncated
        return reward, terms, collided, truncated

    def _ego_lanes(self, episodes=slice(None)):
        """The lane that holds each ego's centre, in `episodes` (default all)."""
        lanes = (self.y[episodes, 0] // self.lane_width).astype(np.int64)
        return np.minimum(np.maximum(lanes, 0), self.lanes - 1)

    def _observations(self, episodes):
        """Phase 5, the observations (len(episodes), n_obs) float32 of `episodes` (see the module
        docstring): a LIDAR scan in each episode's own space, then the six extras."""
        obs = np.empty((len(episodes),) + self.observation_space.shape, dtype=np.float32)
        r = self.lidar.max_range
        ranges = self.lidar.scan_many([self.world.spaces[b] for b in episodes],
                                      np.stack([self.x[episodes, 0], self.y[episodes, 0]], axis=1),
                                      self.heading[episodes, 0], exclude=CAT_EGO)
        obs[:, :-6] = ranges / r
        which = slice(None) if len(episodes) == self.size else episodes   # all: no copies
        obs[:, -6:] = observation_extras(self.x[which], self.v[which], self._occupancy(which),
                                         self._ego_lanes(which), self.lanes, r, self.v_max)
        return obs

    def _info(self, episodes, terms):
        """The info of `episodes`, a dict of arrays (see the module docstring)."""
        info = {key: value[episodes] for key, value in terms.items()}
        info.update({key: value[episodes].copy() for key, value in self.counters.items()})
        info.update(speed=self.v[episodes, 0] / KMH, set_speed=self.set_speed[episodes] / KMH,
                    lane=self._ego_lanes(episodes), distance=self.x[episodes, 0],
                    time=self.time[episodes].copy())
        return info

    def _zero_terms(self):
        return {key: np.zeros(self.size) for key in REWARD_TERMS}

    def info_of(self, b, info):
        """Episode b's entries of a batch info dict, as plain Python numbers (as `Highway`'s)."""
        return {key: value[b].item() for key, value in info.items()}

    def render(self, b=0):
        """A top-down text picture of episode b, or None without render_mode: lanes as rows
        (leftmost on top), 2 m a character, 40 m behind to 100 m ahead of the ego: ``E`` the
        ego, ``#`` the others, ``=`` the guard rails."""
        if self.render_mode != "ansi":
            return None
        if not self._ever_reset[b]:
            raise RuntimeError("call reset() before render()")
        metres_per_char, behind, ahead = 2.0, 40.0, 100.0
        width = int((behind + ahead) / metres_per_char)
        rows = [[" "] * width for _ in range(self.lanes)]
        x, y = self.x[b], self.y[b]
        for i in range(len(x) - 1, -1, -1):  # the ego last, on top
            rel = x[i] - x[0]
            if not -behind <= rel < ahead:
                continue
            lane = int(np.clip(y[i] // self.lane_width, 0, self.lanes - 1))
            col0 = int((rel - CAR_LENGTH / 2 + behind) / metres_per_char)
            for col in range(max(col0, 0), min(col0 + 3, width)):
                rows[self.lanes - 1 - lane][col] = "E" if i == 0 else "#"
        rail = "=" * (width + 2)
        lines = [rail] + ["|" + "".join(r) + "|" for r in rows] + [rail]
        c = {key: value[b] for key, value in self.counters.items()}
        lines.append(f"t {self.time[b]:5.1f} s  speed {self.v[b, 0] / KMH:5.1f} km/h "
                     f"(set {self.set_speed[b] / KMH:5.1f})  lane {self._ego_lanes()[b]}  "
                     f"lane changes {c['lane_changes']}  overtakes {c['overtakes']}  "
                     f"violations {c['violations']}" + ("  COLLISION" if c["collision"] else ""))
        return "\n".join(lines)

    def close(self):
        pass

    def __reduce__(self):
        # Pickling keeps the configuration, not the episodes: the copy must be reset first
        # (pymunk spaces are not copied bit-exactly; rebuilding keeps runs deterministic).
        return functools.partial(HighwayBatch, self.size, self.render_mode, **self.config), ()


class PymunkWorld:
    """PLUMBING: the pymunk side of a batch, a space an episode with the rails and a box a
    vehicle (0 the ego). numpy holds the state; `sync` copies poses in and steps each space: at
    zero velocity nothing moves, but the cached bounding boxes (the LIDAR's) are refreshed and
    collision detection sets ``touched[b]`` when episode b's ego touches another vehicle. The
    ego is a dynamic body (chipmunk collides only pairs with one) with a sensor shape."""

    def __init__(self, size, n_vehicles, road_width, rail_length, dt):
        self.dt, self.n_bodies = dt, n_vehicles + 1
        self.spaces, self.bodies, self.shapes, self._pose_buffers = [], [], [], []
        self.touched = np.zeros(size, dtype=bool)
        rail_filter = pymunk.ShapeFilter(categories=CAT_RAIL)
        fields = pymunk.batch.BodyFields
        self._pose_fields = pose_fields = fields.ANGLE | fields.POSITION
        layout = pymunk.batch.get_body_layout(pose_fields)
        self._col_angle, self._col_x = layout[fields.ANGLE][0], layout[fields.POSITION][0]
        for b in range(size):
            space = pymunk.Space()
            for y in (0.0, road_width):
                rail = pymunk.Segment(space.static_body, (-1.0e4, y), (rail_length, y), 0.0)
                rail.filter = rail_filter
                space.add(rail)
            bodies, shapes = [], []
            for i in range(self.n_bodies):
                body = (pymunk.Body(1.0, math.inf) if i == 0
                        else pymunk.Body(body_type=pymunk.Body.KINEMATIC))
                shape = pymunk.Poly.create_box(body, (CAR_LENGTH, CAR_WIDTH))
                shape.filter = pymunk.ShapeFilter(categories=CAT_EGO if i == 0 else CAT_VEHICLE)
                shape.collision_type = CAT_EGO if i == 0 else CAT_VEHICLE
                shape.sensor = i == 0
                body.position = (0.0, -100.0 - 10.0 * i)  # parked off the road until reset
                space.add(body, shape)
                bodies.append(body)
                shapes.append(shape)
            space.on_collision(CAT_EGO, CAT_VEHICLE, begin=functools.partial(self._on_touch, b))
            # The batch API writes records in pymunk's body order: ours first (as in pymunk 7.4),
            # then the rails' static body, so that `sync` writes every pose in three operations.
            ids = pymunk.batch.Buffer()
            pymunk.batch.get_space_bodies(space, fields.BODY_ID, ids)
            native = list(memoryview(ids.int_buf()).cast("P"))
            if native[:self.n_bodies] != [body.id for body in bodies]:
                raise RuntimeError(f"this pymunk's batch API lists the bodies in another order; "
                                   f"the highway runs on pymunk{PYMUNK_VERSIONS}")
            current = pymunk.batch.Buffer()
            pymunk.batch.get_space_bodies(space, pose_fields, current)
            if b == 0:  # every episode's pose records, in one array (B, bodies, fields)
                self._pose = np.zeros((size, len(native), layout.float_stride))
            self._pose[b] = np.frombuffer(current.float_buf(), dtype=np.float64).reshape(
                len(native), layout.float_stride)
            buffer = pymunk.batch.Buffer()
            buffer.set_float_buf(self._pose[b])   # pymunk reads episode b's rows from here
            self.spaces.append(space)
            self.bodies.append(bodies)
            self.shapes.append(shapes)
            self._pose_buffers.append(buffer)

    def sync(self, episodes, x, y, heading):
        """Copy the poses (x, y, heading: (B, vehicles + 1) arrays) into the spaces of
        `episodes`, then step each."""
        n = self.n_bodies
        self._pose[:, :n, self._col_x] = x
        self._pose[:, :n, self._col_x + 1] = y
        self._pose[:, :n, self._col_angle] = heading
        for b in episodes:
            pymunk.batch.set_space_bodies(self.spaces[b], self._pose_fields, self._pose_buffers[b])
            self.spaces[b].step(self.dt)

    def _on_touch(self, b, arbiter, space, data):
        self.touched[b] = True


def _row(name):
    """A property of `Highway` that is row 0 of the batch's array `name` (a view: writing to
    it writes to the batch)."""
    return property(lambda self: getattr(self.batch, name)[0],
                    doc=f"Episode 0's {name} (one value per vehicle, the ego first).")


class Highway:
    """The highway environment, gymnasium-style: one episode, a `HighwayBatch` of one. Every
    keyword of ``DEFAULTS`` can be given (``Highway(lanes=4, vehicles=50)``); ``render_mode``:
    None or ``"ansi"``; ``batch_of(size)``: a `HighwayBatch` of the same configuration."""

    metadata = HighwayBatch.metadata
    x, y, v, v0 = _row("x"), _row("y"), _row("v"), _row("v0")
    heading, lane_change_progress = _row("heading"), _row("lane_change_progress")
    lane_from, lane_to = _row("lane_from"), _row("lane_to")

    def __init__(self, render_mode=None, **config):
        self.batch = batch = HighwayBatch(1, render_mode=render_mode, **config)
        self.render_mode, self.config = batch.render_mode, batch.config
        self.lanes, self.n_vehicles = batch.lanes, batch.n_vehicles
        self.lane_width = batch.lane_width
        self.substeps, self.dt, self.max_steps = batch.substeps, batch.dt, batch.max_steps
        self.v_min, self.v_max, self.lidar = batch.v_min, batch.v_max, batch.lidar
        self.action_space, self.observation_space = batch.action_space, batch.observation_space
        self.space, self.bodies, self.shapes = (batch.world.spaces[0], batch.world.bodies[0],
                                                batch.world.shapes[0])

    @property
    def np_random(self):
        """The episode's random generator (re-made by ``reset(seed=...)``)."""
        return self.batch.np_random[0]

    def batch_of(self, size):
        """A `HighwayBatch` of ``size`` episodes with this env's configuration."""
        return HighwayBatch(size, render_mode=self.render_mode, **self.config)

    def reset(self, *, seed=None, options=None):
        """Start an episode. Returns ``(observation, info)``; see `HighwayBatch.reset_episode`
        for ``seed`` and ``options``."""
        obs, info = self.batch.reset_episode(0, seed=seed, options=options)
        return obs, self.batch.info_of(0, info)

    def step(self, action):
        """Advance one decision step. Returns ``(obs, reward, terminated, truncated, info)``."""
        obs, reward, terminated, truncated, info = self.batch.step([action])
        return (obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                self.batch.info_of(0, info))

    def render(self):
        """A top-down text picture (see `HighwayBatch.render`), or None without render_mode."""
        return self.batch.render(0)

    def close(self):
        pass

    def __reduce__(self):   # as HighwayBatch's: the configuration, not the episode
        return functools.partial(Highway, self.render_mode, **self.config), ()


# ---------- PLUMBING: the highway in gymnasium's registry, where gymnasium is installed
# (nothing above needs it; its classes are made on first use).
GYMNASIUM_ID = "ailrs/Highway-v0"


def register_gymnasium():
    """Register ``ailrs/Highway-v0`` in gymnasium's registry (once): ``gymnasium.make`` makes a
    `gymnasium_env`, ``gymnasium.make_vec`` a `gymnasium_vector_env` (gymnasium 1.1 and later).
    Importing this module after gymnasium calls it, and gymnasium 0.26 to 0.29 call it on import
    (setup.cfg's plugin entry point); ``import highway; import gymnasium`` needs this call."""
    import gymnasium.vector
    from gymnasium.envs.registration import register, registry   # loaded while plugins load
    if GYMNASIUM_ID not in registry:
        vector = "highway:gymnasium_vector_env" if hasattr(gymnasium.vector, "AutoresetMode") \
            else None
        register(GYMNASIUM_ID, entry_point="highway:gymnasium_env", vector_entry_point=vector)


# The one thing this module does at import, as env packages do (highway-env, ale-py).
if "gymnasium" in sys.modules:
    register_gymnasium()


def gymnasium_env(render_mode=None, **config):
    """`Highway` as a ``gymnasium.Env`` (``ailrs/Highway-v0``'s entry point): gymnasium's spaces,
    ``np_random`` the episode's generator, the highway's ``batch_of``; DEFAULTS' keywords."""
    return _gymnasium_classes()[0](render_mode=render_mode, **config)


def gymnasium_vector_env(num_envs, render_mode=None, **config):
    """A ``gymnasium.vector.VectorEnv`` of ``num_envs`` highways stepped as one `HighwayBatch`
    (``ailrs/Highway-v0``'s vector entry point) with NEXT_STEP autoreset: the step after an
    episode ends resets it (continuing its generator), ignoring its action; step for step
    ``SyncVectorEnv`` of `gymnasium_env`'s. ``reset(seed=s)`` seeds episode b with s + b."""
    CONFIG_RANGES["size"].check("num_envs", num_envs)   # before gymnasium builds anything
    vector_class = _gymnasium_classes()[1]
    if vector_class is None:
        import gymnasium
        raise RuntimeError(f"the highway's vector env needs gymnasium 1.1 or later (its "
                           f"AutoresetMode); this is gymnasium {gymnasium.__version__}")
    return vector_class(num_envs, render_mode=render_mode, **config)


@functools.cache
def _gymnasium_classes():
    """(the single env's class, the vector env's class), made on first use."""
    import gymnasium
    from gymnasium import spaces

    def single_spaces(env):
        return (spaces.Box(0.0, 1.0, env.observation_space.shape, np.float32),
                spaces.Discrete(env.action_space.n))

    class HighwayEnv(Highway, gymnasium.Env):
        """`Highway` with gymnasium's spaces, as a gymnasium.Env (see `gymnasium_env`)."""

        metadata = {"render_modes": ["ansi"], "render_fps": DEFAULTS["decision_hz"]}
        np_random = gymnasium.Env.np_random   # gymnasium's, with its setter; see reset

        def __init__(self, render_mode=None, **config):
            super().__init__(render_mode=render_mode, **config)
            self.metadata = dict(self.metadata, render_fps=self.config["decision_hz"])
            self.observation_space, self.action_space = single_spaces(self)

        def reset(self, *, seed=None, options=None):
            gymnasium.Env.reset(self, seed=seed)
            obs, info = Highway.reset(self, seed=seed, options=options)
            self._np_random = self.batch.np_random[0]   # the generator the episode draws from
            return obs, info

        def __reduce__(self):   # as Highway's: the configuration, not the episode
            return functools.partial(gymnasium_env, self.render_mode, **self.config), ()

    if not hasattr(gymnasium.vector, "AutoresetMode"):   # before gymnasium 1.1
        return HighwayEnv, None

    class HighwayVectorEnv(gymnasium.vector.VectorEnv):
        """`HighwayBatch` as a gymnasium.vector.VectorEnv (see `gymnasium_vector_env`)."""

        metadata = {"render_modes": ["ansi"], "render_fps": DEFAULTS["decision_hz"],
                    "autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

        def __init__(self, num_envs, render_mode=None, **config):
            self.batch = HighwayBatch(num_envs, render_mode=render_mode, **config)
            self.num_envs, self.render_mode = self.batch.size, render_mode
            self.metadata = dict(self.metadata, render_fps=self.batch.config["decision_hz"])
            self.single_observation_space, self.single_action_space = single_spaces(self.batch)
            self.observation_space, self.action_space = (gymnasium.vector.utils.batch_space(
                space, self.num_envs) for space in single_spaces(self.batch))
            self._autoreset = np.zeros(self.num_envs, dtype=bool)   # ended at the last step

        def reset(self, *, seed=None, options=None):
            super().reset(seed=int(seed) if isinstance(seed, (int, np.integer)) else None)
            if seed is None or isinstance(seed, (int, np.integer)):
                seeds = [None if seed is None else int(seed) + b for b in range(self.num_envs)]
            else:
                seeds = list(seed)
            obs, info = self.batch.reset(seeds=seeds, options=options)
            self._autoreset[:] = False
            return obs, self._masked(info)

        def step(self, actions):
            n, resets = self.num_envs, np.flatnonzero(self._autoreset)
            if len(resets) < n:      # the batch leaves the ended episodes, and their actions, be
                obs, rewards, terminated, truncated, info = self.batch.step(actions)
            else:
                obs, info = np.empty((n,) + self.single_observation_space.shape, np.float32), {}
                rewards, terminated, truncated = np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)
            for b in resets:
                obs[b], reset_info = self.batch.reset_episode(int(b))
                for key, value in reset_info.items():
                    info.setdefault(key, np.empty(n, value.dtype))[b] = value[0]
            self._autoreset = terminated | truncated
            return obs, rewards, terminated, truncated, self._masked(info)

        def render(self):
            return tuple(self.batch.render(b) for b in range(self.num_envs))

        def _masked(self, info):
            """gymnasium's vector info: each key's (B,) array and a mask "_key", all True."""
            masks = {f"_{key}": np.ones(self.num_envs, dtype=bool) for key in info}
            return {**info, **masks}

    return HighwayEnv, HighwayVectorEnv


# ---------- The command line, and the helpers of expert.py's and ailrs.py's
def simple_policy(obs):
    """A deliberately naive driver for the demo: speed up, pass slow cars on a free side."""
    left, right, front = obs[-6], obs[-5], obs[-4]
    if front:
        if not left:
            return LEFT
        if not right:
            return RIGHT
        return DECELERATE
    return ACCELERATE if obs[-1] < 0.95 else KEEP


def episode(env, policy, seed):
    """One episode of ``policy`` (obs → action) from ``env.reset(seed=seed)``: yields (obs,
    action, reward, info) a step, the observation acted on and what the step gave back. The
    episode loop of `play` and `expert.run_episode` (`ailrs.rollout` has Algorithm 1's own)."""
    obs, _ = env.reset(seed=seed)
    while True:
        action = policy(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        yield obs, action, reward, info
        if terminated or truncated:
            return
        obs = next_obs


def play(env, policy, *, seed, fps, label):
    """Drive one episode of ``policy`` (obs → action) in an ``ansi`` env, printing a frame a
    decision (``fps`` frames a second, 0 for no pause); returns the last step's info."""
    for _, action, _, info in episode(env, policy, seed):
        clear = "\x1b[H\x1b[2J" if fps and sys.stdout.isatty() else "\n"
        print(f"{clear}{env.render()}\n{label}: {ACTION_NAMES[action]}", flush=True)
        if fps:
            time.sleep(1.0 / fps)
    return info


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error message (and exit code 2), no usage dump."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


# One rule for the seeds of every command line, 0 to SEED_MAX (an episode seed plus an episode
# index, or a training seed, then always fits numpy's int64).
SEED_MAX = 2**32 - 1
SEED = number_in(int, 0, SEED_MAX)


def frames_per_second(text):
    """An argparse type for --fps: 0 (no pause between frames) or from 0.1 to 1000."""
    value = number_in(float, 0.0, 1000.0)(text)
    if 0.0 < value < 0.1:
        raise argparse.ArgumentTypeError(f"{text!r} is not 0 (no pause) or from 0.1 to 1000")
    return value


class Terminated(KeyboardInterrupt):
    """SIGTERM, or SIGHUP (the terminal closed), raised like Ctrl-C's KeyboardInterrupt so that
    the same code cleans up; `signum` says which."""

    def __init__(self, signum=signal.SIGTERM):
        super().__init__(int(signum))
        self.signum = int(signum)


def run_command_line(prog, main, argv=None):
    """Run a command line's ``main(argv)`` so that it never ends in a traceback for a signal or
    the file system: Ctrl-C exits 130, SIGTERM 143, SIGHUP 129, each with one line; an OSError
    exits 1 with one line naming the path; so does a pymunk this file cannot run on. Printing
    never fails on an output encoding without θ or ± (they print as "?").

    A stop is raised only outside pymunk's Python code: pymunk's finalizers and C callbacks
    drop an exception raised in them, or crash (a segfault freeing a body during garbage
    collection), so one that lands there, or that another finalizer dropped
    (`sys.unraisablehook`), is raised again 1 ms later (SIGALRM)."""
    for stream in (sys.stdout, sys.stderr):   # any output encoding: "?" for what it lacks
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="replace")
    problem = pymunk_problem()
    if problem:
        print(f"{prog}: error: {problem}", file=sys.stderr)
        return 1
    pending, inside_pymunk = [], os.path.dirname(pymunk.__file__) + os.sep

    def later(stop):
        pending.append(stop)
        signal.setitimer(signal.ITIMER_REAL, 0.001)

    def on_signal(signum, frame):
        if signum == signal.SIGALRM and not pending:
            return
        stop = (pending.pop() if signum == signal.SIGALRM else KeyboardInterrupt()
                if signum == signal.SIGINT else Terminated(signum))
        while frame is not None and not frame.f_code.co_filename.startswith(inside_pymunk):
            frame = frame.f_back
        if frame is not None:
            return later(stop)
        raise stop

    def on_unraisable(unraisable):
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            return hook(unraisable)
        later(unraisable.exc_value)

    stops = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGALRM)
    previous = {signum: signal.signal(signum, on_signal) for signum in stops}
    hook, sys.unraisablehook = sys.unraisablehook, on_unraisable
    try:
        return main(argv)
    except Terminated as stop:
        how = "" if stop.signum == signal.SIGTERM else f" ({signal.Signals(stop.signum).name})"
        print(f"\n{prog}: terminated{how}", file=sys.stderr)
        return 128 + stop.signum
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted", file=sys.stderr)
        return 130
    except OSError as error:
        print(f"{prog}: error: {describe_os_error(error)}", file=sys.stderr)
        return 1
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        sys.unraisablehook = hook
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def describe_os_error(error):
    """One line for an OSError: the path(s) it names, then what is wrong."""
    where = " and ".join(repr(name) for name in (error.filename, error.filename2) if name)
    what = error.strerror or str(error)
    return f"{where}: {what}" if where else what


def main(argv=None):
    parser = OneLineParser(prog="highway.py", description="Watch a short drive on the highway.")
    parser.add_argument("--seconds", type=number_in(float, 0.0, 3600.0, above=True),
                        default=20.0, help="how long to drive (at most 3600)")
    parser.add_argument("--seed", type=SEED, default=0, help=f"episode seed (0 to {SEED_MAX})")
    parser.add_argument("--fps", type=frames_per_second, default=8.0,
                        help="frames a second (0: no pause; else 0.1 to 1000)")
    args = parser.parse_args(argv)
    env = Highway(render_mode="ansi", episode_seconds=args.seconds)
    info = play(env, simple_policy, seed=args.seed, fps=args.fps, label="simple policy")
    print(f"episode over: {'collision' if info['collision'] else 'time limit'}, "
          f"{info['distance']:.0f} m at {info['distance'] / max(info['time'], 1e-9) * 3.6:.0f} "
          f"km/h on average, {info['lane_changes']} lane changes, {info['overtakes']} overtakes")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_command_line("highway.py", main))
