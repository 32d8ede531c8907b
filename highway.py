"""A multi-lane highway for lane-change decision making, on pymunk.

The paper's agent is a *supervisor*: a few times a second it picks which driver-assistance
(ADAS) function the car runs, and those functions drive the car between decisions. This module
is that world, self-contained: a straight highway with guard rails, traffic driven by IDM and
MOBIL, a LIDAR, and gymnasium's ``reset`` / ``step`` API (without importing gymnasium).

Coordinates: x (metres) runs along the road, y (metres) across it, y = 0 at the right-hand
guard rail. Lanes are numbered from the right: lane 0 is the rightmost (slow) lane, lane
``lanes - 1`` the leftmost, and lane k's centre is at y = (k + ½)·lane_width. "Left" means
towards higher lane numbers.

Actions (one a decision step, ``decision_hz`` times a second)::

    KEEP        0  keep the lane and the cruise set-speed
    ACCELERATE  1  raise the cruise set-speed by speed_step_kmh (capped at speed_max_kmh)
    DECELERATE  2  lower the cruise set-speed by speed_step_kmh (floored at speed_min_kmh)
    LEFT        3  change one lane to the left
    RIGHT       4  change one lane to the right

Between decisions, ``physics_hz / decision_hz`` physics substeps run the ADAS functions:

* Longitudinal: adaptive cruise control, i.e. IDM towards the set-speed behind the nearest
  vehicle ahead in any lane the ego occupies, so keeping the lane never rear-ends anyone.
* Lateral: a lane change is a smooth manoeuvre of ``lane_change_seconds`` (several decision
  steps). While it runs, KEEP / ACCELERATE / DECELERATE let it continue, the same direction
  continues it, and the opposite direction aborts it and steers back to where it came from.
  A lane change towards a road edge is a *violation*: it is counted and does nothing else.

A lane change is *counted* (``info["lane_changes"]``) when the lane that holds the ego's centre
differs from the previous decision step's, as in the paper's simulator; the lane-change reward
is paid per LEFT / RIGHT *decision*. So an aborted change costs reward but counts nothing.

Observation: float32 vector of ``n_rays + 6`` values, each in [0, 1]::

    [0, n_rays)   LIDAR ranges / lidar_range, ray k at heading + 2πk / n_rays
                  (k = 0 ahead, n_rays/4 left, n_rays/2 behind, 3·n_rays/4 right)
    n_rays + 0    left warning:  1 if changing left now is unsafe (a vehicle in the left lane
                  near the ego, see `_side_warnings`, or no lane to the left), else 0
    n_rays + 1    right warning: the same on the right
    n_rays + 2    front warning: 1 if the gap to the vehicle ahead in the ego's lane is below
                  5 m + 1.5 s of the ego's speed, else 0
    n_rays + 3    forward distance: bumper gap to the vehicle ahead in the ego's lane
                  / lidar_range, 1 if none within range
    n_rays + 4    forward vehicle speed / speed_max, 1 if none within range
    n_rays + 5    own speed / speed_max

The lanes are the lanes that hold the ego's centre. Warnings and the forward vehicle come from
the simulator's state (the paper's simulator provides them the same way); the rest is LIDAR.

Reward (for evaluation only; imitation never sees it), per decision step::

    longitudinal  (v − v_min) / (v_max − v_min), clipped to [0, 1]
    lane change   −0.5 per LEFT / RIGHT decision that is not a violation
    overtake      +0.5 per vehicle the ego passed during the step
    violation     −0.1 per lane change towards a road edge
    collision     −10 when the ego touches another vehicle (pymunk shape query)

``info`` holds those terms (``reward_longitudinal``, ``reward_lane_change``,
``reward_overtake``, ``reward_violation``, ``reward_collision``) and running counters since
the reset: ``lane_changes``, ``lane_change_decisions``, ``overtakes``, ``violations``,
``collision`` (bool), ``distance`` (m), ``speed`` (km/h), ``set_speed`` (km/h), ``lane``, ``time``.

Traffic keeps a constant density around the ego: a vehicle more than ``traffic_behind`` metres
behind the ego is moved ahead to the far end of the window, one more than ``traffic_ahead``
ahead is moved behind, each only into a lane where it overlaps no one. Both ends lie beyond the
LIDAR's range, so nobody pops up in view, and slowing down does not empty the road.

Run ``python highway.py`` to watch a short drive in the terminal.
"""

import argparse
import math
import sys
import time

import numpy as np
import pymunk
import pymunk.batch

from lidar import Lidar

KEEP, ACCELERATE, DECELERATE, LEFT, RIGHT = 0, 1, 2, 3, 4
ACTION_NAMES = ("keep", "accelerate", "decelerate", "left", "right")

OBSERVATION_EXTRAS = ("left_warning", "right_warning", "front_warning",
                      "forward_distance", "forward_speed", "own_speed")
REWARD_TERMS = ("reward_longitudinal", "reward_lane_change", "reward_overtake",
                "reward_violation", "reward_collision")

KMH = 1.0 / 3.6          # one km/h in m/s
CAR_LENGTH = 5.0         # m, every vehicle (ego included) is a 5 m × 2 m box
CAR_WIDTH = 2.0

# IDM (longitudinal) and MOBIL (lane change) parameters: highway-env's defaults.
IDM_ACC_MAX = 3.0        # a_max, m/s²
IDM_COMFORT_BRAKE = 5.0  # b, m/s²
IDM_TIME_GAP = 1.5       # T, s
IDM_MIN_GAP = 5.0        # s₀, m bumper to bumper (highway-env's 10 m centre to centre)
IDM_DELTA = 4.0          # δ
MAX_BRAKE = 8.0          # m/s², physical limit on any deceleration
MOBIL_GAIN = 0.2         # m/s², minimum acceleration gain to change lane (politeness 0)
MOBIL_SAFE_BRAKE = 2.0   # m/s², the new follower may not have to brake harder than this

# Spacing of traffic at reset and on recycling (centre to centre, same lane).
SPAWN_SPACING = 20.0     # m between reset slots (each jittered by at most ±SPAWN_JITTER)
SPAWN_JITTER = 5.0
RESPAWN_GAP = 25.0       # m free on both sides of a recycled vehicle in its new lane

# pymunk shape-filter categories.
CAT_EGO, CAT_VEHICLE, CAT_RAIL = 0b001, 0b010, 0b100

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


# ----------------------------------------------------------------------------------------------
# Tiny stand-ins for gymnasium.spaces.Discrete and Box.
# ----------------------------------------------------------------------------------------------
class Discrete:
    """The integers {0, ..., n − 1}, like ``gymnasium.spaces.Discrete``."""

    def __init__(self, n, seed=None):
        self.n = int(n)
        self.shape = ()
        self.dtype = np.int64
        self.np_random = np.random.default_rng(seed)

    def seed(self, seed=None):
        self.np_random = np.random.default_rng(seed)

    def sample(self):
        return int(self.np_random.integers(self.n))

    def contains(self, x):
        return _as_action(x, self.n) is not None

    def __repr__(self):
        return f"Discrete({self.n})"


class Box:
    """A box [low, high]^shape of floats, like ``gymnasium.spaces.Box``."""

    def __init__(self, low, high, shape, dtype=np.float32, seed=None):
        self.low, self.high = float(low), float(high)
        self.shape = tuple(shape)
        self.dtype = np.dtype(dtype)
        self.np_random = np.random.default_rng(seed)

    def seed(self, seed=None):
        self.np_random = np.random.default_rng(seed)

    def sample(self):
        return self.np_random.uniform(self.low, self.high, self.shape).astype(self.dtype)

    def contains(self, x):
        x = np.asarray(x)
        return (x.shape == self.shape and np.can_cast(x.dtype, self.dtype, "same_kind")
                and bool(np.all((x >= self.low) & (x <= self.high))))

    def __repr__(self):
        return f"Box({self.low}, {self.high}, {self.shape}, {self.dtype})"


def _as_action(action, n):
    """``action`` as a plain int if it is a whole number in [0, n), else None."""
    if isinstance(action, (bool, np.bool_)):
        return None
    if isinstance(action, np.ndarray) and action.shape == () and action.dtype.kind in "iu":
        action = action.item()
    if isinstance(action, (int, np.integer)) and 0 <= action < n:
        return int(action)
    return None


def idm_acceleration(v, v0, gap, v_lead):
    """IDM acceleration (m/s²), vectorised: a_max [1 − (v/v₀)^δ − (s*/s)²].

    s* = s₀ + max(0, v T + v Δv / (2√(a_max b))) with Δv = v − v_lead. ``gap`` is the bumper
    gap s to the leader (``inf`` with no leader, which drops the interaction term). The
    result is clipped to [−MAX_BRAKE, a_max].
    """
    free = (v / np.maximum(v0, 0.1)) ** IDM_DELTA
    s_star = IDM_MIN_GAP + np.maximum(0.0, v * (IDM_TIME_GAP + (v - v_lead) * _IDM_DV_SCALE))
    interaction = (s_star / np.maximum(gap, 0.1)) ** 2  # 0 when gap is inf
    return np.maximum(np.minimum(IDM_ACC_MAX * (1.0 - free - interaction), IDM_ACC_MAX),
                      -MAX_BRAKE)


_IDM_DV_SCALE = 1.0 / (2.0 * math.sqrt(IDM_ACC_MAX * IDM_COMFORT_BRAKE))


def smoothstep(p):
    """Lateral profile of a lane change: 0 → 1 with zero slope at both ends."""
    return p * p * (3.0 - 2.0 * p)


# ----------------------------------------------------------------------------------------------
# The environment
# ----------------------------------------------------------------------------------------------
class Highway:
    """The highway environment, gymnasium-style (see the module docstring).

    Every keyword of ``DEFAULTS`` can be given: ``Highway(lanes=4, vehicles=50, ...)``.
    ``render_mode`` is None or ``"ansi"`` (``render()`` then returns a text picture).
    """

    metadata = {"render_modes": ["ansi"]}

    # ------------------------------------------------------------------ the config and the road
    def __init__(self, render_mode=None, **config):
        unknown = sorted(set(config) - set(DEFAULTS))
        if unknown:
            raise ValueError(f"unknown config keys {unknown}; allowed: {sorted(DEFAULTS)}")
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.render_mode = render_mode
        self.config = dict(DEFAULTS, **config)
        self._validate_config()
        c = self.config
        self.lanes = int(c["lanes"])
        self.n_vehicles = int(c["vehicles"])
        self.substeps = int(c["physics_hz"]) // int(c["decision_hz"])
        self.dt = 1.0 / int(c["physics_hz"])
        self.lane_width = float(c["lane_width"])
        self.v_min = c["speed_min_kmh"] * KMH
        self.v_max = c["speed_max_kmh"] * KMH
        self.lidar = Lidar(int(c["n_rays"]), float(c["lidar_range"]))
        self.max_steps = int(round(c["episode_seconds"] * int(c["decision_hz"])))
        # Other drivers reconsider their lane once a second, as in highway-env.
        self.mobil_every = int(c["decision_hz"])

        self.action_space = Discrete(len(ACTION_NAMES))
        self.observation_space = Box(0.0, 1.0, (self.lidar.n_rays + len(OBSERVATION_EXTRAS),))
        self.np_random = np.random.default_rng()
        self._build_space()
        self._needs_reset = True

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed=None, options=None):
        """Start an episode. Returns ``(observation, info)``.

        ``seed`` re-seeds the env's generator (``np_random``); None continues it (the first
        reset without a seed draws one from the OS, as gymnasium does). ``options`` may hold:

        * ``ego_lane``: the ego's starting lane (default: drawn at random);
        * ``ego_speed_kmh``: its starting speed and set-speed (default ``start_speed_kmh``);
        * ``traffic``: a hand-built scene instead of random traffic, a list of exactly
          ``vehicles`` entries ``(lane, x, speed_kmh)``: x in metres relative to the ego,
          each vehicle starting at its desired speed. Used by tests and exercises.
        """
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be a whole number >= 0 or None, got {seed!r}")
            self.np_random = np.random.default_rng(int(seed))
        rng = self.np_random
        options = dict(options or {})
        allowed = ["ego_lane", "ego_speed_kmh", "traffic"]
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; allowed: {allowed}")
        c = self.config
        ego_lane = options.get("ego_lane")
        if ego_lane is None:
            ego_lane = int(rng.integers(self.lanes))
        elif _as_action(ego_lane, self.lanes) is None:
            raise ValueError(f"ego_lane must be a lane in 0..{self.lanes - 1}, got {ego_lane!r}")
        ego_lane = int(ego_lane)
        ego_speed = options.get("ego_speed_kmh", c["start_speed_kmh"])
        if not (isinstance(ego_speed, (int, float, np.number))
                and c["speed_min_kmh"] <= ego_speed <= c["speed_max_kmh"]):
            raise ValueError(f"ego_speed_kmh must lie in [{c['speed_min_kmh']}, "
                             f"{c['speed_max_kmh']}], got {ego_speed!r}")

        n = self.n_vehicles + 1
        self._index = np.arange(n)
        self.x = np.zeros(n)
        self.lane_from = np.zeros(n, dtype=np.int64)
        self.lane_from[0] = ego_lane
        self.v0 = np.empty(n)               # desired speeds; the ego's is its set-speed
        self.v0[0] = ego_speed * KMH
        if options.get("traffic") is not None:
            self._place_scene(options["traffic"])
        else:
            slots = self._reset_slots(self.lanes, ego_lane)
            chosen = rng.choice(len(slots), size=self.n_vehicles, replace=False)
            for i, s in enumerate(chosen, start=1):
                self.lane_from[i], self.x[i] = slots[s]
            self.x[1:] += rng.uniform(-SPAWN_JITTER, SPAWN_JITTER, self.n_vehicles)
            lo, hi = c["traffic_kmh"]
            self.v0[1:] = rng.uniform(lo, hi, self.n_vehicles) * KMH
        self.lane_to = self.lane_from.copy()
        self.progress = np.ones(n)          # 1 = not changing lanes
        self.v = self.v0.copy()
        self.heading = np.zeros(n)
        self.y = self._lateral_position()

        self.steps = 0
        self.time = 0.0
        self.start_x = 0.0
        self.counters = dict(lane_changes=0, lane_change_decisions=0, overtakes=0,
                             violations=0, collision=False)
        self.ego_lane = ego_lane
        self._sync_space()
        self._touched = False
        self._needs_reset = False
        obs = self._observation()
        return obs, self._info(dict.fromkeys(REWARD_TERMS, 0.0))

    def _reset_slots(self, lanes, ego_lane):
        """Candidate (lane, x) places for traffic at reset, relative to an ego at x = 0.

        Slots are SPAWN_SPACING apart in each lane; none lies within 40 m ahead / 30 m behind
        the ego in its own lane, nor within 12 m of it in any lane, so the ego starts with room.
        """
        c = self.config
        xs = np.arange(-c["traffic_behind"] + SPAWN_JITTER, c["traffic_ahead"] - SPAWN_JITTER,
                       SPAWN_SPACING)
        slots = []
        for lane in range(lanes):
            for x in xs:
                if abs(x) < 12.0 or (lane == ego_lane and -30.0 < x < 40.0):
                    continue
                slots.append((lane, float(x)))
        return slots

    def _place_scene(self, traffic):
        """Put the other vehicles where a hand-built scene says (see `reset`)."""
        try:
            rows = [(int(lane), float(x), float(kmh)) for lane, x, kmh in traffic]
        except (TypeError, ValueError):
            raise ValueError("traffic must be a list of (lane, x, speed_kmh) triples, "
                             f"got {traffic!r}") from None
        if len(rows) != self.n_vehicles:
            raise ValueError(f"traffic has {len(rows)} vehicles but the env was built with "
                             f"vehicles={self.n_vehicles}")
        for i, (lane, x, kmh) in enumerate(rows, start=1):
            if not (0 <= lane < self.lanes and math.isfinite(x) and math.isfinite(kmh)
                    and kmh >= 0):
                raise ValueError(f"traffic entry {i - 1} {rows[i - 1]}: lane must be in "
                                 f"0..{self.lanes - 1}, x finite, speed_kmh >= 0")
            self.lane_from[i], self.x[i], self.v0[i] = lane, x, kmh * KMH
        for lane in range(self.lanes):  # the ego (x = 0) included
            xs = np.sort(self.x[self.lane_from == lane])
            if np.any(np.diff(xs) < CAR_LENGTH):
                raise ValueError(f"traffic: two vehicles (or one and the ego) overlap in "
                                 f"lane {lane}")

    # ------------------------------------------------------------------ step
    def step(self, action):
        """Advance one decision step. Returns ``(obs, reward, terminated, truncated, info)``."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step(), and again after an episode ends "
                               "(terminated or truncated)")
        a = _as_action(action, len(ACTION_NAMES))
        if a is None:
            valid = ", ".join(f"{i} {name.upper()}" for i, name in enumerate(ACTION_NAMES))
            raise ValueError(f"action must be one of the ints {valid}; got {action!r}")
        c = self.config

        # The supervisor's decision: set-speed or lane-change command for the ego.
        lane_change = violation = False
        if a == ACCELERATE:
            self.v0[0] = min(self.v0[0] + c["speed_step_kmh"] * KMH, self.v_max)
        elif a == DECELERATE:
            self.v0[0] = max(self.v0[0] - c["speed_step_kmh"] * KMH, self.v_min)
        elif a in (LEFT, RIGHT):
            if self._command_lane_change(+1 if a == LEFT else -1):
                self.counters["lane_change_decisions"] += 1
                lane_change = True
            else:
                self.counters["violations"] += 1
                violation = True

        self._recycle_traffic()
        self._find_leaders()
        if self.steps % self.mobil_every == 0:
            self._traffic_lane_changes()
        ahead_before = self.x[1:] > self.x[0]
        for _ in range(self.substeps):
            self._physics_substep()
            self._sync_space()
            if self._touched:  # pymunk saw the ego touch another vehicle
                break
        collided = self._touched
        self.steps += 1

        passed = int(np.count_nonzero(ahead_before & (self.x[1:] <= self.x[0])))
        self.counters["overtakes"] += passed
        lane = self._ego_lane()
        if lane != self.ego_lane:
            self.counters["lane_changes"] += 1
            self.ego_lane = lane
        if collided:
            self.counters["collision"] = True
        terms = self._reward_terms(lane_change, violation, passed, collided)
        terminated = collided
        distance = self.x[0] - self.start_x
        truncated = not terminated and (
            self.steps >= self.max_steps
            or (c["episode_distance"] is not None and distance >= c["episode_distance"]))
        self._needs_reset = terminated or truncated
        reward = float(sum(terms.values()))
        return self._observation(), reward, terminated, truncated, self._info(terms)

    # ------------------------------------------------------------------ ADAS, traffic, physics
    def _command_lane_change(self, direction):
        """Start, continue or abort the ego's lane change. False if it is a violation."""
        changing = self.lane_to[0] != self.lane_from[0]
        if changing:
            if np.sign(self.lane_to[0] - self.lane_from[0]) != direction:
                # Abort: steer back. Swapping the lanes and mirroring the progress keeps the
                # lateral position where it is; the manoeuvre then runs back to the old lane.
                self.lane_from[0], self.lane_to[0] = self.lane_to[0], self.lane_from[0]
                self.progress[0] = 1.0 - self.progress[0]
            return True
        target = self.lane_from[0] + direction
        if not 0 <= target < self.lanes:
            return False
        self.lane_to[0] = target
        self.progress[0] = 0.0
        return True

    def _physics_substep(self):
        """IDM for every vehicle, then the lateral manoeuvres, then the poses."""
        dt = self.dt
        acc = idm_acceleration(self.v, self.v0, *self._leader_gaps())
        self.v = np.maximum(self.v + acc * dt, 0.0)
        self.x = self.x + self.v * dt
        changing = self.lane_to != self.lane_from
        if changing.any():
            duration = self.config["lane_change_seconds"]
            self.progress = np.where(changing, np.minimum(self.progress + dt / duration, 1.0), 1.0)
            done = changing & (self.progress >= 1.0)
            if done.any():
                self.lane_from = np.where(done, self.lane_to, self.lane_from)
                self._find_leaders()
            p = self.progress
            lateral_speed = ((self.lane_to - self.lane_from) * self.lane_width
                             * 6.0 * p * (1.0 - p) / duration)
            self.heading = np.arctan2(lateral_speed, np.maximum(self.v, 0.1))
        elif self.heading.any():
            self.heading = np.zeros_like(self.x)
        self.y = self._lateral_position()
        self.time += dt

    def _lateral_position(self):
        w = self.lane_width
        y_from = (self.lane_from + 0.5) * w
        y_to = (self.lane_to + 0.5) * w
        return y_from + (y_to - y_from) * smoothstep(self.progress)

    def _occupancy(self):
        """Bit mask of the lanes each vehicle occupies: its lane, and during a lane change
        also the lane it is moving to (bit k set = lane k)."""
        return (1 << self.lane_from) | (1 << self.lane_to)

    def _find_leaders(self):
        """Find each vehicle's leader: the nearest vehicle ahead occupying one of its lanes.

        O(n²) in numpy, n ≈ 30: cheaper than sorting per lane in Python. Called at the start
        of each decision step and whenever a lane change starts or completes. In between the
        leaders cannot change: occupancy only changes then, and IDM keeps every vehicle
        behind its leader in a lane they share.
        """
        occ = self._occupancy()
        dx = self.x[None, :] - self.x[:, None]  # dx[i, j] = x_j − x_i
        dx[((occ[None, :] & occ[:, None]) == 0) | (dx <= 0.0)] = np.inf
        self._lead = np.argmin(dx, axis=1)
        self._has_lead = np.isfinite(dx[self._index, self._lead])

    def _leader_gaps(self):
        """Bumper gap to (inf if none) and speed of each vehicle's leader."""
        gap = np.where(self._has_lead, self.x[self._lead] - self.x - CAR_LENGTH, np.inf)
        return gap, self.v[self._lead]

    def _traffic_lane_changes(self):
        """MOBIL for every other vehicle not already changing lanes (politeness 0).

        A vehicle moves to the side lane that gives the largest gain in its own IDM
        acceleration, if that gain exceeds MOBIL_GAIN and neither it nor its new follower
        would have to brake harder than MOBIL_SAFE_BRAKE (which also rules out any overlap
        with a vehicle in that lane). Both sides are evaluated at once: row r < n of the
        matrices below is vehicle r looking right, row n + r the same vehicle looking left.
        """
        n = len(self.x)
        idle = self.lane_to == self.lane_from
        idle[0] = False  # the ego is the supervisor's
        if not idle.any():
            return
        acc_now = idm_acceleration(self.v, self.v0, *self._leader_gaps())
        target = np.concatenate([self.lane_from - 1, self.lane_from + 1])
        me = np.concatenate([self._index, self._index])
        ok = np.tile(idle, 2) & (target >= 0) & (target < self.lanes)
        in_target = ((self._occupancy()[None, :] >> np.maximum(target, 0)[:, None]) & 1) == 1
        dx = self.x[None, :] - self.x[me][:, None]  # dx[r, j] = x_j − x_(vehicle of row r)
        ahead = np.where(in_target & (dx > 0.0), dx, np.inf)
        behind = np.where(in_target & (dx <= 0.0), -dx, np.inf)
        rows = np.arange(2 * n)
        lead = np.argmin(ahead, axis=1)
        follower = np.argmin(behind, axis=1)
        v, v0 = self.v[me], self.v0[me]
        acc_new = idm_acceleration(v, v0, ahead[rows, lead] - CAR_LENGTH, self.v[lead])
        acc_follower = idm_acceleration(self.v[follower], self.v0[follower],
                                        behind[rows, follower] - CAR_LENGTH, v)
        safe = (acc_new >= -MOBIL_SAFE_BRAKE) & (
            np.isinf(behind[rows, follower]) | (acc_follower >= -MOBIL_SAFE_BRAKE))
        gain = np.where(ok & safe, acc_new - np.tile(acc_now, 2), -np.inf).reshape(2, n)
        side = np.argmax(gain, axis=0)  # 0 right, 1 left; ties go right (keep-right habit)
        start = gain[side, self._index] > MOBIL_GAIN
        if start.any():
            self.lane_to = np.where(start, self.lane_from + 2 * side - 1, self.lane_to)
            self.progress = np.where(start, 0.0, self.progress)
            self._find_leaders()

    def _recycle_traffic(self):
        """Move vehicles that left the traffic window to its other end, where there is room."""
        c = self.config
        rel = self.x[1:] - self.x[0]
        far = np.flatnonzero((rel < -c["traffic_behind"]) | (rel > c["traffic_ahead"])) + 1
        rng = self.np_random
        lo, hi = c["traffic_kmh"]
        for i in far:
            if self.x[i] < self.x[0]:
                x_new = self.x[0] + c["traffic_ahead"] - rng.uniform(0.0, 40.0)
            else:
                x_new = self.x[0] - c["traffic_behind"] + rng.uniform(0.0, 40.0)
            for lane in rng.permutation(self.lanes):
                in_lane = (self.lane_from == lane) | (self.lane_to == lane)
                in_lane[i] = False
                if np.all(np.abs(self.x[in_lane] - x_new) >= RESPAWN_GAP):
                    self.x[i] = x_new
                    self.lane_from[i] = self.lane_to[i] = lane
                    self.progress[i] = 1.0
                    self.v0[i] = rng.uniform(lo, hi) * KMH
                    self.v[i] = self.v0[i]
                    break
            # No free lane: the vehicle stays where it is and is tried again next step.
        if len(far):
            self.y = self._lateral_position()

    # ------------------------------------------------------------------ the observation
    def _ego_lane(self):
        """The lane that holds the ego's centre."""
        return min(max(int(self.y[0] // self.lane_width), 0), self.lanes - 1)

    def _observation(self):
        ranges = self.lidar.scan(self.space, (self.x[0], self.y[0]), self.heading[0],
                                 exclude=CAT_EGO)
        lane = self._ego_lane()
        r = self.lidar.max_range
        occ = self._occupancy()[1:]
        dx = self.x[1:] - self.x[0]
        # The vehicle ahead in the ego's lane: bumper gap and speed.
        ahead = np.where(((occ >> lane) & 1 == 1) & (dx > 0.0), dx, np.inf)
        j = int(np.argmin(ahead)) if len(ahead) else 0
        gap = float(ahead[j]) - CAR_LENGTH if len(ahead) else math.inf
        front = 1.0 if gap < IDM_MIN_GAP + IDM_TIME_GAP * self.v[0] else 0.0
        if gap < r:
            forward_distance, forward_speed = max(gap, 0.0) / r, min(self.v[1 + j] / self.v_max, 1.0)
        else:
            forward_distance, forward_speed = 1.0, 1.0
        # Side warnings: no lane there, or a vehicle in that lane inside the zone a lane
        # change of about two seconds needs: a car length plus 3 m either side of the ego,
        # stretched by 2 s of any closing speed (a faster car behind, a slower car ahead).
        dv = self.v[1:] - self.v[0]
        near = ((dx > -(CAR_LENGTH + 3.0 + 2.0 * np.maximum(dv, 0.0)))
                & (dx < CAR_LENGTH + 3.0 + 2.0 * np.maximum(-dv, 0.0)))
        near_lanes = int(np.bitwise_or.reduce(occ[near])) if near.any() else 0
        left = 1.0 if lane + 1 >= self.lanes or (near_lanes >> (lane + 1)) & 1 else 0.0
        right = 1.0 if lane == 0 or (near_lanes >> (lane - 1)) & 1 else 0.0
        obs = np.empty(self.observation_space.shape, dtype=np.float32)
        obs[:-6] = ranges / r
        obs[-6:] = (left, right, front, forward_distance, forward_speed,
                    min(self.v[0] / self.v_max, 1.0))
        return obs

    # ------------------------------------------------------------------ the reward and the info
    def _reward_terms(self, lane_change, violation, passed, collided):
        """The paper's reward terms for one decision step (see the module docstring)."""
        terms = dict.fromkeys(REWARD_TERMS, 0.0)
        terms["reward_longitudinal"] = float(np.clip(
            (self.v[0] - self.v_min) / (self.v_max - self.v_min), 0.0, 1.0))
        if lane_change:
            terms["reward_lane_change"] = -0.5
        if violation:
            terms["reward_violation"] = -0.1
        terms["reward_overtake"] = 0.5 * passed
        if collided:
            terms["reward_collision"] = -10.0
        return terms

    def _info(self, terms):
        info = dict(terms)
        info.update(self.counters)
        info.update(speed=float(self.v[0] / KMH), set_speed=float(self.v0[0] / KMH),
                    lane=self._ego_lane(), distance=float(self.x[0] - self.start_x),
                    time=self.time)
        return info

    # ------------------------------------------------------------------ validation
    def _validate_config(self):
        c = self.config

        def whole(key, low):
            value = c[key]
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{key} must be a whole number >= {low}, got {value!r}")

        def positive(key):
            value = c[key]
            if not (isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
                    and math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a finite number > 0, got {value!r}")

        whole("lanes", 2)
        whole("vehicles", 0)
        whole("physics_hz", 1)
        whole("decision_hz", 1)
        whole("n_rays", 1)
        for key in ("lidar_range", "episode_seconds", "lane_width", "speed_min_kmh",
                    "speed_max_kmh", "speed_step_kmh", "start_speed_kmh",
                    "lane_change_seconds", "traffic_behind", "traffic_ahead"):
            positive(key)
        if c["episode_distance"] is not None:
            positive("episode_distance")
        if c["physics_hz"] % c["decision_hz"]:
            raise ValueError(f"physics_hz ({c['physics_hz']}) must be a whole multiple of "
                             f"decision_hz ({c['decision_hz']})")
        if c["speed_min_kmh"] >= c["speed_max_kmh"]:
            raise ValueError("speed_min_kmh must be below speed_max_kmh, got "
                             f"{c['speed_min_kmh']} and {c['speed_max_kmh']}")
        if not c["speed_min_kmh"] <= c["start_speed_kmh"] <= c["speed_max_kmh"]:
            raise ValueError(f"start_speed_kmh must lie in [speed_min_kmh, speed_max_kmh], "
                             f"got {c['start_speed_kmh']}")
        lo_hi = c["traffic_kmh"]
        if not (len(lo_hi) == 2 and 0 < lo_hi[0] <= lo_hi[1] and math.isfinite(lo_hi[1])):
            raise ValueError(f"traffic_kmh must be (low, high) with 0 < low <= high, got {lo_hi!r}")
        for key in ("traffic_behind", "traffic_ahead"):
            if c[key] <= c["lidar_range"]:
                raise ValueError(f"{key} ({c[key]} m) must exceed lidar_range "
                                 f"({c['lidar_range']} m) so recycled traffic appears out of view")
        capacity = len(self._reset_slots(c["lanes"], 0))
        if c["vehicles"] > capacity:
            raise ValueError(
                f"vehicles={c['vehicles']} do not fit: at most {capacity} for lanes={c['lanes']} "
                f"(one per {SPAWN_SPACING:g} m of lane in the "
                f"{c['traffic_behind'] + c['traffic_ahead']:g} m traffic window, "
                "minus the ego's clearance)")

    # ------------------------------------------------------------------ the pymunk world
    def _build_space(self):
        """One pymunk space for the life of the env: guard rails and one box per vehicle.

        The other vehicles are kinematic bodies, the ego a dynamic one. numpy holds the true
        state; after every substep the poses are copied into pymunk in one batched call and
        the space is stepped, which refreshes the shapes' bounding boxes for the LIDAR and
        runs the collision detection.
        """
        self.space = pymunk.Space()
        road = self.lanes * self.lane_width
        # Rails long enough for the longest episode at top speed, and the traffic beyond it.
        rail_length = (self.config["episode_seconds"] * self.v_max
                       + self.config["traffic_ahead"] + self.lidar.max_range + 1000.0)
        rail_filter = pymunk.ShapeFilter(categories=CAT_RAIL)
        for y in (0.0, road):
            rail = pymunk.Segment(self.space.static_body, (-1.0e4, y), (rail_length, y), 0.0)
            rail.filter = rail_filter
            self.space.add(rail)
        self.bodies = []
        self.shapes = []
        for i in range(self.n_vehicles + 1):  # index 0 is the ego
            if i == 0:
                # The ego is a dynamic body (chipmunk only collides pairs with a dynamic body)
                # with a sensor shape (collisions are reported, never resolved).
                body = pymunk.Body(1.0, math.inf)
            else:
                body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            shape = pymunk.Poly.create_box(body, (CAR_LENGTH, CAR_WIDTH))
            shape.filter = pymunk.ShapeFilter(categories=CAT_EGO if i == 0 else CAT_VEHICLE)
            shape.collision_type = CAT_EGO if i == 0 else CAT_VEHICLE
            shape.sensor = i == 0
            body.position = (0.0, -100.0 - 10.0 * i)  # parked off the road until reset
            self.space.add(body, shape)
            self.bodies.append(body)
            self.shapes.append(shape)
        self._touched = False  # set by pymunk when the ego's box starts touching a vehicle
        self.space.on_collision(CAT_EGO, CAT_VEHICLE, begin=self._on_touch)
        # The batch API writes records in pymunk's own body order: find each vehicle's row.
        fields = pymunk.batch.BodyFields
        ids = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, fields.BODY_ID, ids)
        native = list(memoryview(ids.int_buf()).cast("P"))
        self._rows = np.array([native.index(b.id) for b in self.bodies])
        if np.array_equal(self._rows, np.arange(len(self.bodies))):
            self._rows = slice(0, len(self.bodies))  # same rows, faster to write
        self._pose_fields = fields.ANGLE | fields.POSITION
        layout = pymunk.batch.get_body_layout(self._pose_fields)
        current = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, self._pose_fields, current)
        self._pose = np.frombuffer(current.float_buf(), dtype=np.float64).copy()
        self._pose = self._pose.reshape(len(native), layout.float_stride)
        self._col_angle = layout[fields.ANGLE][0]
        self._col_x = layout[fields.POSITION][0]
        self._pose_buffer = pymunk.batch.Buffer()
        self._pose_buffer.set_float_buf(self._pose)

    def _sync_space(self):
        """Copy the numpy poses into pymunk, then step it.

        Every body has zero velocity, so the step moves nothing. It refreshes each shape's
        cached bounding box (the LIDAR queries use them) and runs pymunk's collision
        detection, which calls `_on_touch` if the ego now touches another vehicle.
        """
        rows = self._rows  # a slice when pymunk's order is ours (it is, in pymunk 7.4)
        self._pose[rows, self._col_x] = self.x
        self._pose[rows, self._col_x + 1] = self.y
        self._pose[rows, self._col_angle] = self.heading
        pymunk.batch.set_space_bodies(self.space, self._pose_fields, self._pose_buffer)
        self.space.step(self.dt)

    def _on_touch(self, arbiter, space, data):
        self._touched = True

    # ------------------------------------------------------------------ rendering
    def render(self):
        """A top-down text picture: lanes as rows (leftmost on top), 2 m a character.

        ``E`` is the ego, ``#`` other vehicles, ``=`` the guard rails; the view spans 40 m
        behind to 100 m ahead of the ego.
        """
        if self.render_mode != "ansi":
            return None
        if self._needs_reset and not hasattr(self, "x"):
            raise RuntimeError("call reset() before render()")
        metres_per_char, behind, ahead = 2.0, 40.0, 100.0
        width = int((behind + ahead) / metres_per_char)
        rows = [[" "] * width for _ in range(self.lanes)]
        for i in range(len(self.x) - 1, -1, -1):  # the ego last, on top
            rel = self.x[i] - self.x[0]
            if not -behind <= rel < ahead:
                continue
            lane = int(np.clip(self.y[i] // self.lane_width, 0, self.lanes - 1))
            col0 = int((rel - CAR_LENGTH / 2 + behind) / metres_per_char)
            for col in range(max(col0, 0), min(col0 + 3, width)):
                rows[self.lanes - 1 - lane][col] = "E" if i == 0 else "#"
        rail = "=" * (width + 2)
        lines = [rail] + ["|" + "".join(r) + "|" for r in rows] + [rail]
        c = self.counters
        lines.append(f"t {self.time:5.1f} s  speed {self.v[0] / KMH:5.1f} km/h "
                     f"(set {self.v0[0] / KMH:5.1f})  lane {self._ego_lane()}  "
                     f"lane changes {c['lane_changes']}  overtakes {c['overtakes']}  "
                     f"violations {c['violations']}" + ("  COLLISION" if c["collision"] else ""))
        return "\n".join(lines)

    def close(self):
        pass

    def __reduce__(self):
        # Pickling keeps the configuration, not the episode: the copy must be reset first.
        # (pymunk spaces are not copied bit-exactly; rebuilding keeps runs deterministic.)
        return (_make_highway, (self.render_mode, self.config))


def _make_highway(render_mode, config):
    return Highway(render_mode=render_mode, **config)


# ----------------------------------------------------------------------------------------------
# The command line, and the helpers the other command lines share (expert.py, ailrs.py)
# ----------------------------------------------------------------------------------------------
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


def play(env, policy, *, seed, fps, label):
    """Drive one episode of ``policy`` (obs → action) in an ``ansi`` env, printing a frame a
    decision (``fps`` frames a second, 0 for no pause); returns the last step's info."""
    obs, info = env.reset(seed=seed)
    done = False
    while not done:
        action = policy(obs)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        clear = "\x1b[H\x1b[2J" if fps and sys.stdout.isatty() else "\n"
        print(f"{clear}{env.render()}\n{label}: {ACTION_NAMES[action]}", flush=True)
        if fps:
            time.sleep(1.0 / fps)
    return info


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error message (and exit code 2), no usage dump."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def main(argv=None):
    parser = OneLineParser(prog="highway.py", description="Watch a short drive on the highway.")
    parser.add_argument("--seconds", type=float, default=20.0, help="how long to drive")
    parser.add_argument("--seed", type=int, default=0, help="episode seed")
    parser.add_argument("--fps", type=float, default=8.0, help="frames a second (0: no pause)")
    args = parser.parse_args(argv)
    if not (args.seconds > 0 and args.fps >= 0 and args.seed >= 0):
        parser.error("--seconds must be > 0, --fps >= 0, --seed >= 0")
    env = Highway(render_mode="ansi", episode_seconds=args.seconds)
    info = play(env, simple_policy, seed=args.seed, fps=args.fps, label="simple policy")
    print(f"episode over: {'collision' if info['collision'] else 'time limit'}, "
          f"{info['distance']:.0f} m at {info['distance'] / max(info['time'], 1e-9) * 3.6:.0f} "
          f"km/h on average, {info['lane_changes']} lane changes, {info['overtakes']} overtakes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
