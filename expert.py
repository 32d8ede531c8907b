"""The expert driver and its demonstrations.

Imitation is only as good as the driver it imitates. `Expert` is a rule-based supervisor that
decides from **the same observation the learner sees** (the LIDAR ranges and the six extras of
`highway.py`), never from the simulator's state. So a learner can in principle match it, and
"would the expert have chosen this action here?" can be asked on any state a learner visits.

How it drives, in order of priority (see `Expert.act`):

1. Blocked (a vehicle within `block_distance` ahead in its lane, or the front warning on): pass
   it. Change to the left lane if the left warning is off and the LIDAR shows that lane clear
   for at least `pass_margin` metres further than the current lane; otherwise the same on the
   right. That is MOBIL's incentive (is the other lane better?) and safety test (the warning:
   no vehicle beside, none closing in from behind) read off the observation.
2. Still blocked (no lane to pass in): follow, and slow down (lower the set-speed) when the
   front warning is on and the ego is faster than the vehicle ahead.
3. Otherwise keep right: return to the right lane when its warning is off and the LIDAR sees
   it free as far ahead as a slower car would matter (`block_seconds`). The default 32 rays see
   only about 26 m into the next lane (`Expert.side_horizon`), too short for that, so with
   them the expert does not return right; with the paper's 360 rays it does.
4. Otherwise cruise near the top of the speed band: accelerate below `cruise_fraction` of the
   top speed, else keep.

It never starts a change into a car or a road edge: the side warnings flag both, and a warning
forbids the change. It has no memory; it tells that a lane change is under way from where the
guard rails are (`Expert.lateral_offset`): away from a lane's centre, or with a rail hidden by a
vehicle beside, it decides no lane change and lets the manoeuvre under way run on.

The LIDAR's reach into a side lane: a ray at angle α crosses the next lane's band (lateral
offset ½ to 1½ lane widths) only between ½w/tan α and 1½w/tan α ahead, so with 32 rays a car in
the next lane is seen up to about 26 m ahead and no further; more rays see further.

Demonstrations (`record`, `save`, `load`) follow imitation's trajectories: per-episode
observations and actions, each episode's seed and whether it ended by collision, plus the
per-episode metrics. Files are one `.npz` of plain arrays with a JSON metadata record, written
atomically, checked by a SHA-256 digest and loaded with ``allow_pickle=False``.

    python expert.py --episodes 20 --n-rays 16 --out demos.npz  # demonstrations for ailrs.py
    python expert.py --watch                          # watch the expert drive
    python expert.py --compare 50                     # expert vs keep-lane vs random table
"""

import contextlib
import dataclasses
import errno
import glob
import hashlib
import json
import math
import os
import re
import shlex
import stat
import sys
import tempfile
import time
import zipfile

import numpy as np

from highway import (ACCELERATE, ACTION_NAMES, DECELERATE, DEFAULTS, KEEP, LEFT, OBSERVATION_EXTRAS,
                     RIGHT, SEED, SEED_MAX, Highway, OneLineParser, episode, frames_per_second,
                     number_in, play, run_command_line)

VERSION = "0.1.0"
DEMOS_FORMAT = "ailrs-demonstrations-v1"


# ----------------------------------------------------------------------------------------------
# The expert
# ----------------------------------------------------------------------------------------------
class Expert:
    """A rule-based highway driver reading only the observation.

    Args:
        config: the highway's config (``env.config``): the expert needs the sensor's calibration
            (``n_rays``, ``lidar_range``, ``lane_width``, ``speed_max_kmh``), not its state.
        block_seconds: s; a slower vehicle ahead within 10 m + this many seconds of the ego's
            speed is worth passing (the cruise control would settle about 1.5 s behind it).
        pass_margin: m; change lanes only if the other lane is clear this much further ahead.
        cruise_fraction: accelerate while slower than this fraction of the top speed.
    """

    def __init__(self, config=None, *, block_seconds=2.5, pass_margin=10.0,
                 cruise_fraction=0.97):
        c = dict(DEFAULTS, **(config or {}))
        self.n_rays = int(c["n_rays"])
        self.lidar_range = float(c["lidar_range"])
        self.lane_width = float(c["lane_width"])
        self.road_width = int(c["lanes"]) * self.lane_width
        self.speed_max = float(c["speed_max_kmh"]) / 3.6
        self.block_seconds = float(block_seconds)
        self.pass_margin = float(pass_margin)
        self.cruise_fraction = float(cruise_fraction)
        angles = 2.0 * np.pi * np.arange(self.n_rays) / self.n_rays
        self._cos = np.cos(angles)
        self._sin = np.abs(np.sin(angles))
        # Forward-facing rays towards each side (0 < α < 90° on the left).
        self._left = np.flatnonzero((np.sin(angles) > 1e-6) & (self._cos > 1e-6))
        self._right = np.flatnonzero((np.sin(angles) < -1e-6) & (self._cos > 1e-6))
        # The rays nearest straight left and right: they find the guard rails. (Exactly
        # abeam when n_rays is a multiple of 4; a ray at 90° reads the rail's distance over
        # cos ψ, within 0.4 % for the ≤ 5° headings of a lane change.)
        self._abeam_left = int(np.argmin(np.abs(angles - np.pi / 2)))
        self._abeam_right = int(np.argmin(np.abs(angles - 3 * np.pi / 2)))
        # How far ahead the rays see the next lane without a blind stretch: ray k crosses
        # that lane's band (see `side_clearance`) from ½w/tan α_k to (1½w − 0.4)/tan α_k
        # ahead; walk the rays from abeam towards straight ahead while the bands touch.
        horizon = 0.0
        for k in sorted(self._left, key=lambda k: self._cos[k]):
            tan = self._sin[k] / self._cos[k]
            near = 0.5 * self.lane_width / tan
            far = min((1.5 * self.lane_width - 0.4) / tan, self.lidar_range * self._cos[k])
            if horizon and near > horizon:
                break
            horizon = max(horizon, far)
        self.side_horizon = horizon

    @classmethod
    def for_env(cls, env, **kwargs):
        return cls(env.config, **kwargs)

    def lateral_offset(self, obs):
        """The ego's offset (m) from its lane's centre, read off the guard rails, or None.

        The rays abeam read the distance to each guard rail unless a vehicle beside hides it.
        If the two distances add up to the road's width, the position across the road is
        known from both. If not, one of them hit a vehicle; each side alone then gives a
        position, and the one nearer a lane centre is taken: a vehicle's near side, seen
        from a centred ego, lies 1 m inside a lane line, i.e. 0.875 m off any lane centre,
        so it never passes for a centred ego. None if neither side looks like a rail.
        An offset well away from 0 means a lane change is under way.
        """
        to_left = obs[self._abeam_left] * self.lidar_range * self._sin[self._abeam_left]
        to_right = obs[self._abeam_right] * self.lidar_range * self._sin[self._abeam_right]
        if abs(to_left + to_right - self.road_width) < 0.4:
            return self._offset(0.5 * (to_right + self.road_width - to_left))
        offsets = [self._offset(y) for y in (to_right, self.road_width - to_left)]
        best = min(offsets, key=abs)
        return best if abs(best) < 0.3 else None

    def _offset(self, y):
        """Offset of a lateral position y (m from the right rail) from its lane's centre."""
        return float(y - (math.floor(y / self.lane_width) + 0.5) * self.lane_width)

    def side_clearance(self, obs, rays):
        """Metres ahead that the next lane on one side is seen clear (inf if no hit there).

        A ray's hit is in the next lane if it lands between ½ lane width and 1½ lane widths
        minus 0.4 m to the side: the near and far sides of a car centred in that lane lie at
        w − 1 m and w + 1 m, a guard rail beyond it at 1½ w. The clearance is the nearest such
        hit's distance ahead.
        """
        d = obs[rays].astype(np.float64) * self.lidar_range
        hit = d < self.lidar_range - 1e-6
        lateral = d * self._sin[rays]
        in_lane = (hit & (lateral >= 0.5 * self.lane_width)
                   & (lateral <= 1.5 * self.lane_width - 0.4))
        if not in_lane.any():
            return math.inf
        return float(np.min(d[in_lane] * self._cos[rays][in_lane]))

    def act(self, obs):
        """The expert's action (an int of `highway`'s action set) for one observation."""
        obs = np.asarray(obs)
        if obs.shape != (self.n_rays + len(OBSERVATION_EXTRAS),):
            raise ValueError(f"observation must have shape ({self.n_rays + 6},) for "
                             f"n_rays={self.n_rays}; got {obs.shape}")
        left_warning, right_warning, front_warning, forward, forward_speed, own_speed = obs[-6:]
        gap = forward * self.lidar_range if forward < 1.0 else math.inf
        speed = own_speed * self.speed_max
        offset = self.lateral_offset(obs)
        settled = offset is not None and abs(offset) < 0.3
        block_distance = 10.0 + self.block_seconds * speed
        blocked = front_warning or (gap < block_distance and forward_speed < self.cruise_fraction)
        if settled and blocked:
            # 1. Pass: the side lane must be safe now (warning off) and better (clearer ahead).
            if not left_warning and self.side_clearance(obs, self._left) > gap + self.pass_margin:
                return LEFT
            if not right_warning and self.side_clearance(obs, self._right) > gap + self.pass_margin:
                return RIGHT
        if blocked:
            # 2. Boxed in (or mid-change behind a car): follow it, slowing down to its speed
            #    when the front warning is on.
            if front_warning and own_speed > forward_speed + 0.01:
                return DECELERATE
            return KEEP
        if (settled and not right_warning
                and self.side_horizon >= min(block_distance, 0.9 * self.lidar_range)
                and self.side_clearance(obs, self._right) == math.inf):
            # 3. Keep right when the right lane is safe and seen free as far as a slower car
            #    would matter. (With few rays the LIDAR does not see that far into the next
            #    lane: then the expert stays where it is rather than weave back and forth.)
            return RIGHT
        # 4. Cruise near the top of the band. (During a lane change this also lets the
        #    manoeuvre run on: only the opposite direction would stop it.)
        if own_speed < self.cruise_fraction:
            return ACCELERATE
        return KEEP

    __call__ = act


def keep_lane(obs):
    """Baseline: always keep the lane (the cruise control stays at the start speed)."""
    return KEEP


class RandomPolicy:
    """Baseline: a uniformly random action, from its own seeded generator."""

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs):
        return int(self.rng.integers(len(ACTION_NAMES)))


# ----------------------------------------------------------------------------------------------
# Metrics of an episode
# ----------------------------------------------------------------------------------------------
METRICS = ("speed", "lane_changes", "lane_change_decisions", "lane_change_reward", "overtakes",
           "violations", "collision", "return", "length", "distance")


def episode_metrics(infos, rewards):
    """Per-episode metrics from the episode's step infos and rewards.

    speed is the mean speed in km/h (distance over time); lane_change_reward the sum of the
    lane-change reward terms (the paper's "rewards of lane changes"); return the env return.
    """
    last = infos[-1]
    return dict(
        speed=last["distance"] / max(last["time"], 1e-9) * 3.6,
        lane_changes=last["lane_changes"],
        lane_change_decisions=last["lane_change_decisions"],
        lane_change_reward=float(sum(i["reward_lane_change"] for i in infos)),
        overtakes=last["overtakes"],
        violations=last["violations"],
        collision=float(last["collision"]),
        distance=last["distance"],
        **{"return": float(sum(rewards)), "length": len(rewards)},
    )


def run_episodes(env, policy, seeds):
    """Episodes of ``policy`` from env seeds ``seeds``, all at once in a batch of ``env``'s
    configuration (`highway.HighwayBatch`). Returns [(obs, actions, metrics)], one an episode,
    the same as `run_episode` would give one by one.

    ``policy`` has ``act_batch(observations (B, n)) → actions (B,)`` (as `ailrs.LinearPolicy`
    has), or is a callable obs → action, called on each running episode's observation in turn;
    it must not keep state between calls (`RandomPolicy` does: record it with `run_episode`).
    """
    act_batch = getattr(policy, "act_batch", None)

    def act(obs, running):
        if act_batch is not None:
            return np.asarray(act_batch(obs), dtype=np.int64)
        # as the policy gives them: the highway refuses 3.9 or True, never truncates them
        return np.array([policy(o) if r else 0 for o, r in zip(obs, running)])

    batch = env.batch_of(len(seeds))
    observations, actions, rewards, infos, lengths = batch.run_episodes(act, list(seeds))
    episodes = []
    for b, length in enumerate(lengths):
        episode_infos = [batch.info_of(b, info) for info in infos[:length]]
        episodes.append((observations[b, :length].astype(np.float32),
                         actions[b, :length].astype(np.int64),
                         episode_metrics(episode_infos, [float(r) for r in rewards[b, :length]])))
    return episodes


def run_episode(env, policy, seed):
    """One episode of ``policy`` (a callable obs → action). Returns (obs, actions, metrics)."""
    # the actions as the policy gives them, checked by env.step: 3.9 is refused, not truncated
    observations, actions, rewards, infos = zip(*episode(env, policy, seed))
    return np.array(observations, dtype=np.float32), np.array(actions, dtype=np.int64), \
        episode_metrics(infos, rewards)


# ----------------------------------------------------------------------------------------------
# Files: the project's one atomic write, its checked open, its file lock and its header-only
# .npz check
# ----------------------------------------------------------------------------------------------
# The demonstrations here, and ailrs.py's run folders (its checkpoint, policy, config and
# results), are written and read through these: this is the lowest module that writes files,
# and imports go one way (ailrs -> expert -> highway -> lidar). A file they read or replace is a
# regular file: a symbolic link is never followed, a fifo never opened for long enough to block.

_O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)      # 0 where the platform lacks it (Windows): lstat
_O_NONBLOCK = getattr(os, "O_NONBLOCK", 0)


def _kind(mode):
    """What a file that is not a regular file is, in words."""
    for test, words in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISDIR, "a folder"),
                        (stat.S_ISFIFO, "a fifo"), (stat.S_ISSOCK, "a socket"),
                        (stat.S_ISCHR, "a device"), (stat.S_ISBLK, "a device")):
        if test(mode):
            return words
    return "of an unknown kind"


def _not_regular(path, mode):
    return OSError(errno.EINVAL, f"is {_kind(mode)}, not a regular file, so it is neither read "
                   "nor replaced", os.fspath(path))


def check_regular(path):
    """None if nothing is at ``path``, its lstat if a regular file; any other kind (a symbolic
    link, even to a regular file, a folder, a fifo, a device): OSError naming ``path``."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    if not stat.S_ISREG(st.st_mode):
        raise _not_regular(path, st.st_mode)
    return st


def open_regular(path, flags=os.O_RDONLY, *, follow_symlinks=False):
    """A binary file object on the regular file ``path``, opened without following a symbolic
    link (O_NOFOLLOW; unless ``follow_symlinks``, for a file the user names to be read) or
    waiting on a fifo (O_NONBLOCK); ``flags`` as os.open's (with O_CREAT it is made with mode
    0666 less the umask). Anything else there: OSError naming ``path``."""
    path = os.fspath(path)
    if not _O_NOFOLLOW and not follow_symlinks:
        check_regular(path)
    how = flags | _O_NONBLOCK | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, how if follow_symlinks else how | _O_NOFOLLOW, 0o666)
    except OSError as error:
        if error.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO, errno.EMLINK) \
                and not follow_symlinks:
            check_regular(path)     # names the kind (a symlink: ELOOP, a folder: EISDIR)
        if error.errno in (errno.EISDIR, errno.ENXIO):
            raise OSError(error.errno, "is not a regular file, so it is neither read nor "
                          "replaced", path) from None
        raise
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise _not_regular(path, st.st_mode)
    if _O_NONBLOCK:
        os.set_blocking(fd, True)
    return os.fdopen(fd, "rb" if flags & (os.O_WRONLY | os.O_RDWR) == 0 else
                     "ab" if flags & os.O_APPEND else "r+b")


def read_regular(path, max_bytes, what="the file"):
    """The bytes of the regular file ``path`` (see `open_regular`): ValueError naming it if it
    holds more than ``max_bytes``."""
    with open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        data = f.read(max_bytes + 1)
    if max(size, len(data)) > max_bytes:
        raise ValueError(f"{os.fspath(path)}: {max(size, len(data))} bytes, more than "
                         f"{what} may take ({max_bytes})")
    return data


def append_regular(path, data):
    """Append ``data`` (bytes) to the regular file ``path``, made if absent (`open_regular`)."""
    with open_regular(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT) as f:
        f.write(data)


def write_atomic(path, write):
    """Write a file atomically: ``write(f)`` fills a temporary file beside ``path`` (binary
    mode), which is synced and renamed over ``path``, so ``path`` always holds either the old
    file or the complete new one, even if the process dies while writing.

    ``path`` must be absent or a regular file: a folder, a device such as /dev/null, a pipe or
    a symbolic link is never replaced (OSError). The file gets the mode open() would give it
    (0666 less the umask), not mkstemp's 0600. Temporary files that a dead process left behind
    for the same ``path`` are removed first (a live process's are its own: the temporary
    file's name holds its pid). An OSError while writing (a full disk, say) names ``path``.
    """
    path = os.fspath(path)
    folder, name = os.path.split(os.path.abspath(path))
    check_regular(path)
    prefix = f".{name[:100]}.tmp-"   # short enough for any name the file system allows
    for stale in glob.glob(os.path.join(glob.escape(folder), glob.escape(prefix) + "*")):
        owner = os.path.basename(stale)[len(prefix):].split("-")[0]
        if owner.isdigit() and _process_exists(int(owner)) or os.path.isdir(stale):
            continue      # a live writer's, or a folder: not a temporary file of ours
        try:
            os.unlink(stale)
        except FileNotFoundError:
            pass
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f"{prefix}{os.getpid()}-")
    try:
        mask = os.umask(0o022)   # read the umask (only by setting it), then restore it
        os.umask(mask)
        os.fchmod(fd, 0o666 & ~mask)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        check_regular(path)      # nothing but a regular file is replaced, even one made meanwhile
        os.replace(tmp, path)
    except OSError as error:
        _unlink_if_there(tmp)
        if error.filename == path:
            raise
        raise OSError(error.errno, f"cannot write it ({error.strerror or error})",
                      path) from None
    except BaseException:
        _unlink_if_there(tmp)
        raise


def _unlink_if_there(path):
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _process_exists(pid):
    """Whether a process with this pid exists (on this machine)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:     # another user's
        return True
    return True


# What file_lock writes into its lock file: "<pid> (<program>)\n". An existing lock file that
# holds anything else (or more than a line) is not a lock of ours: it is neither taken nor removed.
_LOCK_TEXT = re.compile(rb"(\d+ \([^\n]*\)\n)?")
_LOCK_BYTES = 4096


@contextlib.contextmanager
def file_lock(path, what):
    """Hold the lock file ``path`` for the block, or raise an OSError naming the process that
    holds it: one writer at a time for ``what`` (a run folder, a demonstrations file).

    The lock is the operating system's (fcntl.flock on the open lock file), so it dies with its
    process: a lock file a killed process left is stale, and is taken over. The file holds the
    owner's pid and command line, for the message. Removed as the block ends. A lock file that
    is not a regular file (a symbolic link, a fifo, a folder) or holds something else than a
    lock of ours is refused (OSError) and left as it is. Where fcntl is missing (Windows), the
    block runs unlocked.
    """
    try:
        import fcntl
    except ImportError:
        yield
        return
    path = os.fspath(path)
    while True:
        f = open_regular(path, os.O_RDWR | os.O_CREAT)
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            with f:
                owner = f.read(200).decode("utf-8", "replace").strip() or "another process"
            raise OSError(errno.EBUSY, f"{what} is being written by process {owner}; wait "
                          "for it to end, or stop it", path) from None
        except BaseException:
            f.close()
            raise
        try:
            same = os.path.samestat(os.fstat(f.fileno()), os.lstat(path))
        except FileNotFoundError:   # its owner removed it meanwhile: lock the new one
            same = False
        if same:
            break
        f.close()
    with f:
        text = f.read(_LOCK_BYTES + 1)
        if len(text) > _LOCK_BYTES or not _LOCK_TEXT.fullmatch(text):
            raise OSError(errno.EEXIST, "is not a lock file of ours, so it is neither taken "
                          "nor removed", path)
        try:
            f.seek(0)
            f.truncate()
            program = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "python"
            f.write(f"{os.getpid()} ({program.replace(chr(10), ' ')})\n".encode(
                "utf-8", "replace"))
            f.flush()
            yield
        finally:
            try:        # removed only while it is still the file this process locked
                if os.path.samestat(os.fstat(f.fileno()), os.lstat(path)):
                    os.unlink(path)
            except FileNotFoundError:
                pass


def shell_word(text):
    """`text` as one word of a shell command that survives any terminal: quoted as it is when
    it is printable ASCII, else as bash's $'...' with its bytes as \\xNN (a name that is not
    UTF-8, or that an ASCII terminal would print as "?")."""
    data = os.fsencode(text)
    if all(32 <= byte < 127 for byte in data):
        return shlex.quote(text)
    return "$'" + "".join(chr(b) if 32 <= b < 127 and b not in b"'\\" else f"\\x{b:02x}"
                          for b in data) + "'"


def parse_json(text, what):
    """json.loads(text), every way a text can fail as a ValueError saying ``what`` it is: not
    JSON, not UTF-8, a number past Python's digit limit, nesting past the recursion limit, a
    key given twice in one object (which json.loads would settle by keeping the last)."""
    def one_each(pairs):
        seen = {}
        for key, value in pairs:
            if key in seen:
                raise ValueError(f"the key {key!r:.60} appears twice in one object")
            seen[key] = value
        return seen

    try:
        return json.loads(text, object_pairs_hook=one_each)
    except (ValueError, RecursionError) as error:   # JSONDecodeError is a ValueError
        reason = str(error) if not isinstance(error, RecursionError) else \
            "nested deeper than Python can read"
        raise ValueError(f"{what} is not valid JSON ({reason:.120})") from None


def npz_headers(path, max_bytes):
    """{name: (shape, dtype)} of every array in a .npz file (a path or an open binary file),
    read from the .npy headers alone.

    No array data is read, so a hostile file costs milliseconds, not its inflated size. Refused
    with ValueError: a member that is not a .npy array, an object array (it would need pickle),
    a header that disagrees with the size stored in the zip, or arrays that would take more
    than ``max_bytes`` together.
    """
    headers, total = {}, 0
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            name = info.filename[:-4] if info.filename.endswith(".npy") else None
            if name is None:
                raise ValueError(f"member {info.filename!r} is not a .npy array")
            with archive.open(info) as f:
                version = np.lib.format.read_magic(f)
                read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                        else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read(f)
                header_bytes = f.tell()
            if dtype.hasobject:
                raise ValueError(f"array {name!r} holds Python objects (it would need pickle)")
            size = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
            if info.file_size != header_bytes + size:
                raise ValueError(f"array {name!r} declares {shape} {dtype} ({size} bytes) but "
                                 f"stores {info.file_size - header_bytes}")
            total += size
            if total > max_bytes:
                raise ValueError(f"the arrays would take more than {max_bytes} bytes")
            headers[name] = (tuple(shape), dtype)
    return headers


# ----------------------------------------------------------------------------------------------
# Demonstrations
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Demonstrations:
    """Recorded episodes, concatenated, like a list of imitation's trajectories.

    Episode e holds rows ``starts[e]:starts[e] + lengths[e]`` of `observations` (the states the
    policy acted on, not the final one) and `actions`.

    Fields:
        observations: (T, obs_dim) float32 in [0, 1].
        actions: (T,) int64 in the highway's action set.
        lengths: (E,) int64 episode lengths, each >= 1, summing to T.
        seeds: (E,) int64 env seed of each episode.
        collided: (E,) bool, True where the episode ended by collision (else by the limit).
        metrics: dict name → (E,) float64 per-episode metrics (see `METRICS`).
        meta: dict, JSON-able: env config, observation layout, action names, version.
    """

    observations: np.ndarray
    actions: np.ndarray
    lengths: np.ndarray
    seeds: np.ndarray
    collided: np.ndarray
    metrics: dict
    meta: dict

    @property
    def starts(self):
        return np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)

    def episodes(self):
        """Yield (observations, actions) for each episode."""
        for start, length in zip(self.starts, self.lengths):
            yield self.observations[start:start + length], self.actions[start:start + length]

    def __len__(self):
        return len(self.lengths)


def record(env, policy, episodes, seed, progress=None):
    """Roll ``policy`` out for ``episodes`` episodes; episode i uses env seed ``seed + i``.

    ``policy`` is a callable obs → action (an `Expert`, `keep_lane`, ...). ``progress``, if
    given, is called after each episode with (index, metrics). Returns `Demonstrations`.
    """
    episodes = number_in(int, 1, 10**4).check("episodes", episodes)
    seed = SEED.check("seed", seed)
    all_obs, all_actions, per_episode = [], [], []
    for i in range(episodes):
        obs, actions, metrics = run_episode(env, policy, int(seed) + i)
        all_obs.append(obs)
        all_actions.append(actions)
        per_episode.append(metrics)
        if progress is not None:
            progress(i, metrics)
    return Demonstrations(
        observations=np.concatenate(all_obs),
        actions=np.concatenate(all_actions),
        lengths=np.array([len(a) for a in all_actions], dtype=np.int64),
        seeds=np.arange(int(seed), int(seed) + episodes, dtype=np.int64),
        collided=np.array([m["collision"] > 0 for m in per_episode]),
        metrics={k: np.array([m[k] for m in per_episode], dtype=np.float64) for k in METRICS},
        meta=dict(format=DEMOS_FORMAT, version=VERSION, env_config=_jsonable(env.config),
                  observation_layout=[f"lidar_{k}" for k in range(env.lidar.n_rays)]
                  + list(OBSERVATION_EXTRAS),
                  action_names=list(ACTION_NAMES),
                  policy=getattr(policy, "__name__", type(policy).__name__)),
    )


def _jsonable(config):
    return {k: list(v) if isinstance(v, tuple) else v for k, v in config.items()}


def _arrays_digest(arrays):
    """SHA-256 over every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _demo_arrays(demos):
    arrays = dict(observations=demos.observations, actions=demos.actions, lengths=demos.lengths,
                  seeds=demos.seeds, collided=demos.collided)
    arrays.update({f"metric_{k}": v for k, v in demos.metrics.items()})
    return arrays


def save(path, demos):
    """Write ``demos`` to ``path`` (.npz) atomically (see `write_atomic`)."""
    arrays = _demo_arrays(demos)
    meta = dict(demos.meta, digest=_arrays_digest(arrays))
    write_atomic(path, lambda f: np.savez(f, meta=np.array(json.dumps(meta)), **arrays))


_DTYPES = dict(observations="f", actions="iu", lengths="iu", seeds="iu", collided="b")
_KIND_NAMES = {"f": "float", "iu": "int", "b": "bool"}

# At most this many bytes of arrays in a demonstrations file (about 10 000 episodes of 40 s at
# 360 rays), and this many episodes, checked from the .npy headers before any data is read.
MAX_DEMO_BYTES = 2**30
MAX_DEMO_EPISODES = 10**6


def load(path, env=None, *, follow_symlinks=True):
    """Read demonstrations written by `save`; every problem raises ValueError naming it.

    The sizes and dtypes every array declares are checked against each other and against
    MAX_DEMO_BYTES before its data is read (`npz_headers`), so a small file that would
    inflate to gigabytes is refused in milliseconds. With ``env`` given, the observation size
    must match that env's. The file is opened once (`open_regular`): a regular file, reached
    through a symbolic link only if ``follow_symlinks`` (a run folder's demos.npz is not).
    """
    path = os.fspath(path)
    try:
        file = open_regular(path, follow_symlinks=follow_symlinks)
    except FileNotFoundError:
        raise ValueError(f"demonstrations file {path!r} does not exist") from None
    except OSError as error:
        raise ValueError(f"demonstrations file {path!r} {error.strerror}") from None
    with file:
        return _load(path, file, env)


def _load(path, file, env):
    try:
        headers = npz_headers(file, MAX_DEMO_BYTES)
    except Exception as e:  # not a zip, truncated, an object array, too big, ...
        raise ValueError(f"{path!r} is not a readable demonstrations .npz ({type(e).__name__}: "
                         f"{e})") from None
    required = ["meta", *_DTYPES, *(f"metric_{k}" for k in METRICS)]
    missing = [k for k in required if k not in headers]
    if missing:
        raise ValueError(f"{path!r} is missing keys {missing}")
    shape, dtype = headers["meta"]
    if shape != () or dtype.kind != "U":
        raise ValueError(f"{path!r}: meta must be one JSON text; got {shape} {dtype}")
    for key, kinds in _DTYPES.items():
        if headers[key][1].kind not in kinds:
            raise ValueError(f"{path!r}: {key} has dtype {headers[key][1]}, expected "
                             f"{_KIND_NAMES[kinds]}")
    try:
        file.seek(0)
        with np.load(file, allow_pickle=False) as f:   # a .npz reads each array when asked
            meta = parse_json(str(f["meta"]), f"{path!r}: its metadata")
            if not isinstance(meta, dict) or meta.get("format") != DEMOS_FORMAT:
                raise ValueError(f"{path!r}: not a {DEMOS_FORMAT} file (format "
                                 f"{meta.get('format') if isinstance(meta, dict) else None!r})")
            _check_meta(path, meta)
            lengths = _read_lengths(path, f, headers)
            layout = meta["observation_layout"]
            _check_declared_shapes(path, headers, int(lengths.sum()), len(lengths), len(layout))
            raw = {k: f[k] for k in required if k != "meta"}
    except (OSError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path!r} is not a readable demonstrations .npz ({type(e).__name__}: "
                         f"{e})") from None
    if meta.get("digest") != _arrays_digest(raw):
        raise ValueError(f"{path!r}: arrays do not match their recorded SHA-256 digest "
                         "(the file is corrupted or was edited)")
    obs, actions = raw["observations"], raw["actions"]
    if not np.all(np.isfinite(obs)):
        raise ValueError(f"{path!r}: observations contain NaN or inf")
    if obs.size and (obs.min() < 0.0 or obs.max() > 1.0):
        raise ValueError(f"{path!r}: observations outside [0, 1] "
                         f"(min {obs.min():g}, max {obs.max():g})")
    if actions.size and (actions.min() < 0 or actions.max() >= len(ACTION_NAMES)):
        raise ValueError(f"{path!r}: actions outside 0..{len(ACTION_NAMES) - 1}")
    if env is not None and obs.shape[1] != env.observation_space.shape[0]:
        recorded = meta["env_config"].get("n_rays", obs.shape[1] - 6)
        wanted = env.config["n_rays"]
        seeds = raw["seeds"]
        again = (f"python expert.py --n-rays {wanted} --episodes {len(seeds)} --seed "
                 f"{int(seeds[0])} --out " if len(seeds) and np.all(np.diff(seeds) == 1) else
                 f"python expert.py --n-rays {wanted} --out ")
        stem = os.path.splitext(os.path.basename(os.fspath(path)))[0]
        raise ValueError(f"{path!r}: observations have {obs.shape[1]} values (recorded with "
                         f"n_rays={recorded}) but the env in use produces "
                         f"{env.observation_space.shape[0]} (n_rays={wanted}); record the same "
                         f"episodes with {again}{shell_word(f'{stem}-{wanted}-rays.npz')} "
                         f"and give that file, or use --n-rays {recorded}")
    if env is not None:
        recorded = meta["env_config"]
        for key in SAME_MEANING:
            if key in recorded and recorded[key] != env.config[key]:
                raise ValueError(f"{path!r}: recorded on a highway with {key}={recorded[key]!r}; "
                                 f"the env in use has {key}={env.config[key]!r}, so the states "
                                 "and actions would not mean the same")
    return Demonstrations(
        observations=obs.astype(np.float32), actions=actions.astype(np.int64),
        lengths=lengths.astype(np.int64), seeds=raw["seeds"].astype(np.int64),
        collided=raw["collided"].astype(bool),
        metrics={k: raw[f"metric_{k}"].astype(np.float64) for k in METRICS}, meta=meta)


# The highway settings that change what an observation or an action means: demonstrations are
# used only on a highway that agrees on them (episode length and traffic may differ).
SAME_MEANING = ("n_rays", "lidar_range", "lanes", "lane_width", "physics_hz", "decision_hz",
                "speed_min_kmh", "speed_max_kmh", "speed_step_kmh", "lane_change_seconds")


def _check_meta(path, meta):
    """The metadata fields `load` reads, of the types `record` writes (ValueError if not)."""
    for key, kind, noun in (("env_config", dict, "a JSON object"),
                            ("observation_layout", list, "a list of names"),
                            ("action_names", list, "a list of names")):
        value = meta.get(key)
        if not isinstance(value, kind) or (kind is list and
                                           not all(isinstance(v, str) for v in value)):
            raise ValueError(f"{path!r}: metadata {key} must be {noun}; got {value!r:.60}")


def _read_lengths(path, f, headers):
    """The episode lengths, checked: (E,) with 1 <= E <= MAX_DEMO_EPISODES, each >= 1."""
    shape = headers["lengths"][0]
    if len(shape) != 1 or not 1 <= shape[0] <= MAX_DEMO_EPISODES:
        raise ValueError(f"{path!r}: lengths must hold one entry per episode, 1 to "
                         f"{MAX_DEMO_EPISODES}; got shape {shape}")
    lengths = f["lengths"]
    if np.any(lengths < 1):
        raise ValueError(f"{path!r}: episode lengths {lengths.tolist()[:5]}... must each be >= 1")
    return lengths


def _check_declared_shapes(path, headers, steps, episodes, width):
    """Every array's declared shape against the episode lengths and the recorded layout."""
    observed = headers["observations"][0]
    if len(observed) != 2 or observed[1] != width:
        raise ValueError(f"{path!r}: observations have shape {observed}, expected "
                         f"(T, {width}) from the recorded layout")
    if observed[0] != steps:
        raise ValueError(f"{path!r}: episode lengths do not add up to the {observed[0]} "
                         f"observations (they sum to {steps})")
    expected = {"actions": (steps,)}
    expected.update({key: (episodes,) for key in
                     ("seeds", "collided", *(f"metric_{k}" for k in METRICS))})
    for key, shape in expected.items():
        if headers[key][0] != shape:
            what = "one per episode" if shape == (episodes,) else "one per observation"
            raise ValueError(f"{path!r}: {key} have shape {headers[key][0]}, expected {shape} "
                             f"({what})")


# ----------------------------------------------------------------------------------------------
# Comparison table and command line
# ----------------------------------------------------------------------------------------------
TABLE_METRICS = (("speed", "mean speed km/h"), ("lane_changes", "lane changes"),
                 ("overtakes", "overtakes"), ("violations", "violations"),
                 ("collision", "collisions /100 ep"), ("return", "env return"))


def summarize(metrics):
    """{name: (mean, std)} over episodes; collisions as a rate per 100 episodes."""
    out = {}
    for key, _ in TABLE_METRICS:
        values = np.asarray(metrics[key], dtype=np.float64)
        if key == "collision":
            values = 100.0 * values
        out[key] = (float(values.mean()), float(values.std()))
    return out


def format_table(rows):
    """rows: list of (name, summarize(...) dict) → a text table with mean ± std cells."""
    header = f"{'policy':14s}" + "".join(f"{label:>22s}" for _, label in TABLE_METRICS)
    lines = [header]
    for name, summary in rows:
        cells = "".join(f"{summary[k][0]:>13.2f} ± {summary[k][1]:<6.2f}" for k, _ in TABLE_METRICS)
        lines.append(f"{name:14s}{cells}")
    return "\n".join(lines)


def ours_to_replace(path):
    """Whether ``path`` may take new demonstrations: nothing is there (None), or a file of ours
    (its lstat): a regular file that `load` reads whole, of format DEMOS_FORMAT with arrays that
    match their SHA-256 digest, and not the demonstrations of an ailrs.py run (a state.npz
    beside it pins them by digest). Anything else (a symbolic link, a fifo, a folder, an empty
    or damaged file, another .npz, a user's notes) is not replaced: ValueError naming it."""
    try:
        st = check_regular(path)
    except OSError as error:
        raise ValueError(f"--out {path!r} {error.strerror}; give a file name such as "
                         "demos.npz") from None
    if st is None:
        return None
    if os.path.lexists(os.path.join(os.path.dirname(os.path.abspath(path)), "state.npz")):
        raise ValueError(f"--out {path!r} is in a run folder (beside its state.npz), whose "
                         "run trained on it, so it is not replaced; give another --out")
    try:
        load(path, follow_symlinks=False)
    except ValueError:
        raise ValueError(f"--out {path!r} exists and is not a demonstrations file of ours, so "
                         "it is not replaced; remove it or give another --out") from None
    return st


def main(argv=None):
    parser = OneLineParser(prog="expert.py", description="Record, watch or measure the expert.")
    parser.add_argument("--episodes", type=number_in(int, 1, 10**4), default=None,
                        help="episodes to record (1 to 10000; default 20)")
    parser.add_argument("--out", default=None,
                        help="where to write the demonstrations (default demos.npz); an "
                        "existing file is replaced only if it holds demonstrations")
    parser.add_argument("--seed", type=SEED, default=0,
                        help=f"episode i uses env seed SEED + i (SEED from 0 to {SEED_MAX})")
    parser.add_argument("--n-rays", type=number_in(int, 1, 3600), default=DEFAULTS["n_rays"],
                        help=f"LIDAR rays of the highway (default {DEFAULTS['n_rays']}; "
                        "python ailrs.py's experiment uses 16)")
    parser.add_argument("--watch", action="store_true", help="show the expert driving instead")
    parser.add_argument("--fps", type=frames_per_second, default=None,
                        help="frames a second for --watch (default 8; 0: no pause; else 0.1 "
                        "to 1000)")
    parser.add_argument("--compare", type=number_in(int, 1, 10**4), metavar="N",
                        help="measure expert, keep-lane and random over N episodes")
    args = parser.parse_args(argv)
    highway = dict(n_rays=args.n_rays)
    # Each way of running takes its own flags, and none that it would ignore.
    mode = "--watch" if args.watch else "--compare" if args.compare is not None else None
    uses = {"--watch": ["--fps"], "--compare": ["--compare"], None: ["--episodes", "--out"]}
    given = {"--episodes": args.episodes, "--out": args.out, "--compare": args.compare,
             "--fps": args.fps}
    ignored = [flag for flag, value in given.items() if value is not None
               and flag not in uses[mode]]
    if ignored:
        parser.error(f"{mode or 'recording'} takes no {' or '.join(ignored)} ("
                     f"{'it' if len(ignored) == 1 else 'they'} would be ignored)")

    if args.watch:
        env = Highway(render_mode="ansi", **highway)
        play(env, Expert.for_env(env), seed=args.seed, fps=8.0 if args.fps is None else args.fps,
             label="expert")
        return 0

    if args.compare is not None:
        env = Highway(**highway)
        rows = []
        for name, policy in (("expert", Expert.for_env(env)), ("keep lane", keep_lane),
                             ("random", RandomPolicy(args.seed))):
            demos = record(env, policy, args.compare, args.seed)
            rows.append((name, summarize(demos.metrics)))
        print(f"{args.compare} episodes each, env seeds {args.seed}..{args.seed + args.compare - 1}"
              f", default highway ({env.config['episode_seconds']:g} s episodes"
              + (f", {args.n_rays} rays)" if args.n_rays != DEFAULTS["n_rays"] else ")"))
        print(format_table(rows))
        return 0

    out = "demos.npz" if args.out is None else args.out
    episodes = 20 if args.episodes is None else args.episodes
    if not out or out.endswith(os.sep):
        parser.error(f"--out {out!r} must name a file, such as demos.npz")
    if os.path.isdir(out):
        parser.error(f"--out {out!r} is a folder; give a file name such as demos.npz")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        parser.error(f"cannot write --out {out!r}: folder {folder!r} is missing or "
                     "not writable")
    try:
        found = ours_to_replace(out)
    except ValueError as error:
        parser.error(str(error))
    env = Highway(**highway)
    expert = Expert.for_env(env)
    start = time.perf_counter()

    def progress(i, m):
        print(f"episode {i + 1:3d}/{episodes}  seed {args.seed + i}  steps {m['length']:3d}"
              f"  speed {m['speed']:5.1f} km/h  lane changes {m['lane_changes']:2d}  "
              f"overtakes {m['overtakes']:2d}  {'COLLISION' if m['collision'] else 'ok'}",
              flush=True)

    with file_lock(out + ".lock", out):   # one writer at a time
        demos = record(env, expert, episodes, args.seed, progress=progress)
        now = check_regular(out)            # still what was checked to be ours (or nothing)
        if (now is None) != (found is None) or (now is not None and (
                now.st_ino, now.st_size, now.st_mtime_ns) != (
                found.st_ino, found.st_size, found.st_mtime_ns)):
            parser.error(f"--out {out!r} changed while the episodes were recorded, so it is "
                         "not replaced; run again")
        save(out, demos)
    s = summarize(demos.metrics)
    print(f"saved {len(demos)} episodes, {len(demos.actions)} (state, action) pairs to "
          f"{out} in {time.perf_counter() - start:.1f} s: mean speed {s['speed'][0]:.1f} "
          f"km/h, {s['lane_changes'][0]:.1f} lane changes and {s['overtakes'][0]:.1f} overtakes "
          f"an episode, {s['collision'][0]:.1f} collisions per 100 episodes")
    return 0


# TEMP-CONTRACT (h1): replaced by h2's expert.py at merge
_replace_atomically = write_atomic


def write_atomic(path, write, *, exclusive=False):
    """The contract's write_atomic: exclusive=True refuses any existing path (O_EXCL)."""
    if not exclusive:
        return _replace_atomically(path, write)
    os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_NOFOLLOW))
    try:
        _replace_atomically(path, write)
    except BaseException:
        _unlink_if_there(path)
        raise


def read_npz(path):
    """The contract's read_npz: every array of a regular .npz file; any problem one ValueError."""
    path = os.fspath(path)
    try:
        fd = os.open(path, os.O_RDONLY | _O_NONBLOCK)
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error.strerror})") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ValueError(f"{path}: not a regular file")
    with os.fdopen(fd, "rb") as f:
        try:
            with np.load(f, allow_pickle=False) as data:
                return {key: data[key] for key in data.files}
        except Exception as error:
            raise ValueError(f"{path}: not a readable .npz file ({type(error).__name__}: "
                             f"{error})") from None


if __name__ == "__main__":
    raise SystemExit(run_command_line("expert.py", main))
