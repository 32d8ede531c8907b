"""The expert driver, its demonstrations, and the project's one file writer and .npz reader.

`Expert` decides from **the observation the learner sees**, never the simulator's state, so a
learner can match it and "what would the expert do here?" can be asked on any state. By
priority (`Expert.act`): pass a slower car where the side's warning is off and the LIDAR sees
that lane clearer (MOBIL's incentive and safety test); boxed in, follow; keep right where the
LIDAR sees that lane free far enough (32 rays see 26 m into it: too short, it stays; 360 rays
do); else cruise near the top speed. Mid-change (`lateral_offset`) it lets the change run on.

Demonstrations (`record`, `save`, `load`): one `.npz` of plain arrays, read without pickle.
`write_atomic` and `read_npz` are the project's one file writer and one .npz reader.

    python expert.py --episodes 20 --n-rays 16 --out demos.npz  # demonstrations for ailrs.py
    python expert.py --watch                          # watch the expert drive
    python expert.py --compare 50                     # expert vs keep-lane vs random table
"""

import contextlib
import dataclasses
import json
import math
import os
import shlex
import stat
import tempfile
import time

import numpy as np

from highway import (ACCELERATE, ACTION_NAMES, DECELERATE, DEFAULTS, KEEP, LEFT, MAX_RAYS,
                     OBSERVATION_EXTRAS, RIGHT, SEED, SEED_MAX, Highway, OneLineParser, episode,
                     frames_per_second, number_in, play, run_command_line)

VERSION = "0.1.0"
DEMOS_FORMAT = "ailrs-demonstrations-v2"   # v2: metadata as UTF-8 bytes, no digest
_NOFOLLOW, _NONBLOCK = getattr(os, "O_NOFOLLOW", 0), getattr(os, "O_NONBLOCK", 0)


# ---------- The expert
class Expert:
    """A rule-based driver reading only the observation; ``config`` is the highway's, for the
    sensor's calibration. A slower vehicle ahead within 10 m + ``block_seconds`` of the ego's
    speed is worth passing into a lane clear ``pass_margin`` m further ahead; it accelerates
    below ``cruise_fraction`` of the top speed."""

    def __init__(self, config=None, *, block_seconds=2.5, pass_margin=10.0,
                 cruise_fraction=0.97):
        c = dict(DEFAULTS, **(config or {}))
        self.n_rays, self.lidar_range = int(c["n_rays"]), float(c["lidar_range"])
        self.lane_width = w = float(c["lane_width"])
        self.road_width, self.speed_max = int(c["lanes"]) * w, float(c["speed_max_kmh"]) / 3.6
        self.block_seconds, self.pass_margin, self.cruise_fraction = map(
            float, (block_seconds, pass_margin, cruise_fraction))
        angles = 2.0 * np.pi * np.arange(self.n_rays) / self.n_rays
        self._cos, self._sin = np.cos(angles), np.abs(np.sin(angles))
        # Forward-facing rays towards each side (0 < α < 90° on the left).
        self._left = np.flatnonzero((np.sin(angles) > 1e-6) & (self._cos > 1e-6))
        self._right = np.flatnonzero((np.sin(angles) < -1e-6) & (self._cos > 1e-6))
        self._abeam_left = int(np.argmin(np.abs(angles - np.pi / 2)))   # they see the rails
        self._abeam_right = int(np.argmin(np.abs(angles - 3 * np.pi / 2)))
        # How far ahead the rays see the next lane with no blind stretch: ray k crosses its band
        # from ½w/tan α_k to (1½w − 0.4)/tan α_k ahead; walk from abeam while the bands touch.
        horizon = 0.0
        for k in sorted(self._left, key=lambda k: self._cos[k]):
            tan = self._sin[k] / self._cos[k]
            if horizon and 0.5 * self.lane_width / tan > horizon:   # a blind stretch begins
                break
            horizon = max(horizon, min((1.5 * self.lane_width - 0.4) / tan,
                                       self.lidar_range * self._cos[k]))
        self.side_horizon = horizon

    @classmethod
    def for_env(cls, env, **kwargs):
        return cls(env.config, **kwargs)

    def lateral_offset(self, obs):
        """The ego's offset (m) from its lane's centre, off the guard rails seen abeam, or None:
        from both if they add up to the road's width, else (a vehicle beside hides one) from the
        side nearer a lane centre (a vehicle's near side lies 0.875 m off any)."""
        to_left = obs[self._abeam_left] * self.lidar_range * self._sin[self._abeam_left]
        to_right = obs[self._abeam_right] * self.lidar_range * self._sin[self._abeam_right]
        if abs(to_left + to_right - self.road_width) < 0.4:
            return self._offset(0.5 * (to_right + self.road_width - to_left))
        best = min((self._offset(y) for y in (to_right, self.road_width - to_left)), key=abs)
        return best if abs(best) < 0.3 else None

    def _offset(self, y):
        """Offset of a lateral position y (m from the right rail) from its lane's centre."""
        return float(y - (math.floor(y / self.lane_width) + 0.5) * self.lane_width)

    def side_clearance(self, obs, rays):
        """Metres ahead that the next lane on one side is seen clear (inf if no hit there): a
        hit is in it if it lands ½w to 1½w − 0.4 m to the side (a car there spans w ∓ 1 m)."""
        d = obs[rays].astype(np.float64) * self.lidar_range
        lateral = d * self._sin[rays]
        in_lane = ((d < self.lidar_range - 1e-6) & (lateral >= 0.5 * self.lane_width)
                   & (lateral <= 1.5 * self.lane_width - 0.4))
        return float(np.min(d[in_lane] * self._cos[rays][in_lane])) if in_lane.any() else math.inf

    def act(self, obs):
        """The expert's action (an int of `highway`'s action set) for one observation."""
        obs = np.asarray(obs)
        if obs.shape != (self.n_rays + len(OBSERVATION_EXTRAS),):
            raise ValueError(f"observation must have shape ({self.n_rays + 6},); got {obs.shape}")
        left_warning, right_warning, front_warning, forward, forward_speed, own_speed = obs[-6:]
        gap = forward * self.lidar_range if forward < 1.0 else math.inf
        offset = self.lateral_offset(obs)
        settled = offset is not None and abs(offset) < 0.3
        block_distance = 10.0 + self.block_seconds * (own_speed * self.speed_max)
        blocked = front_warning or (gap < block_distance and forward_speed < self.cruise_fraction)
        if settled and blocked:   # 1. pass where the side is safe (warning off) and clearer
            if not left_warning and self.side_clearance(obs, self._left) > gap + self.pass_margin:
                return LEFT
            if not right_warning and self.side_clearance(obs, self._right) > gap + self.pass_margin:
                return RIGHT
        if blocked:   # 2. boxed in (or mid-change): follow, slowing to its speed if warned
            return DECELERATE if front_warning and own_speed > forward_speed + 0.01 else KEEP
        if (settled and not right_warning
                and self.side_horizon >= min(block_distance, 0.9 * self.lidar_range)
                and self.side_clearance(obs, self._right) == math.inf):
            return RIGHT   # 3. keep right where the LIDAR sees that lane free far enough
        # 4. Cruise near the top of the band (mid-change, this lets the manoeuvre run on).
        return ACCELERATE if own_speed < self.cruise_fraction else KEEP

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


METRICS = ("speed", "lane_changes", "lane_change_decisions", "lane_change_reward", "overtakes",
           "violations", "collision", "return", "length", "distance")


def episode_metrics(infos, rewards):
    """Per-episode metrics from its step infos and rewards: speed (km/h) is distance over time,
    lane_change_reward the sum of the lane-change terms (the paper's), return the env return."""
    last = infos[-1]
    return {"speed": last["distance"] / max(last["time"], 1e-9) * 3.6,
            **{k: last[k] for k in ("lane_changes", "lane_change_decisions")},
            "lane_change_reward": float(sum(i["reward_lane_change"] for i in infos)),
            "overtakes": last["overtakes"], "violations": last["violations"],
            "collision": float(last["collision"]), "distance": last["distance"],
            "return": float(sum(rewards)), "length": len(rewards)}


def run_episodes(env, policy, seeds):
    """[(obs, actions, metrics)] of ``policy`` from env seeds ``seeds`` in one batch of ``env``'s
    configuration, as `run_episode` gives them. ``policy`` has ``act_batch`` (observations (B, n)
    → actions (B,)) or is a callable obs → action without state (not `RandomPolicy`)."""
    act_batch = getattr(policy, "act_batch", None)

    def act(obs, running):   # a callable's actions as it gives them (the highway refuses 3.9)
        if act_batch is not None:
            return np.asarray(act_batch(obs), dtype=np.int64)
        return np.array([policy(o) if r else 0 for o, r in zip(obs, running)])

    batch = env.batch_of(len(seeds))
    observations, actions, rewards, infos, lengths = batch.run_episodes(act, list(seeds))
    return [(observations[b, :n].astype(np.float32), actions[b, :n].astype(np.int64),
             episode_metrics([batch.info_of(b, info) for info in infos[:n]],
                             [float(r) for r in rewards[b, :n]]))
            for b, n in enumerate(lengths)]


def run_episode(env, policy, seed):
    """One episode of ``policy`` (a callable obs → action): (obs, actions, metrics). The actions
    go to env.step as the policy gives them (3.9 is refused there, never truncated)."""
    observations, actions, rewards, infos = zip(*episode(env, policy, seed))
    return np.array(observations, dtype=np.float32), np.array(actions, dtype=np.int64), \
        episode_metrics(infos, rewards)


# ---------- Files: the project's one way to write a file, and its one .npz reader
def write_atomic(path, write, *, exclusive=False):
    """Write ``path``: ``write(f)`` fills a new temporary file (binary; mkstemp's O_EXCL) in its
    folder, fsynced and ``os.replace``d onto ``path``, which so holds the old file or the whole
    new one (a link there is replaced, never written through). ``exclusive``: ``path`` is first
    created with O_CREAT|O_EXCL|O_NOFOLLOW, so any existing path (a link, a folder) is refused
    with FileExistsError, untouched. On a failure the temporary file and that placeholder are
    removed; an OSError names ``path``. The mode is open()'s (0666 less the umask)."""
    path = os.fspath(path)
    folder, name = os.path.split(os.path.abspath(path))
    placeholder = tmp = None
    try:
        if exclusive:
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW, 0o666))
            placeholder = path
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name[:100]}.tmp-")
        umask = os.umask(0o022)   # read the umask (only by setting it), then restore it
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = placeholder = None
    except BaseException as error:
        for leftover in filter(None, (tmp, placeholder)):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(leftover)
        if isinstance(error, OSError) and error.filename != path:
            raise OSError(error.errno, f"cannot write ({error.strerror or error})", path) from None
        raise


def read_npz(path):
    """{name: array} of the .npz ``path``: opened O_NONBLOCK (a fifo never blocks), fstat-checked
    regular, read with ``allow_pickle=False``. Any problem (missing, not a regular file, damaged,
    truncated, an object array, ...): a ValueError of one line naming ``path``."""
    path = os.fspath(path)
    try:
        fd = os.open(path, os.O_RDONLY | _NONBLOCK | getattr(os, "O_BINARY", 0))
    except OSError as error:
        raise ValueError(f"{path!r}: {error.strerror}") from None
    kind = stat.S_IFMT(os.fstat(fd).st_mode)
    if kind != stat.S_IFREG:
        os.close(fd)
        kind = {stat.S_IFDIR: "a folder", stat.S_IFIFO: "a fifo"}.get(kind, "not a regular file")
        raise ValueError(f"{path!r} is {kind}, not an .npz file")
    with os.fdopen(fd, "rb") as f:
        try:
            archive = np.load(f, allow_pickle=False)
            if not isinstance(archive, np.lib.npyio.NpzFile):
                raise ValueError("one .npy array, not an .npz archive of them")
            with archive:
                return {key: archive[key] for key in archive.files}
        except Exception as error:   # not a zip, truncated, an object array, pickled, ...
            reason = " ".join(f"{type(error).__name__}: {error}".split())
            raise ValueError(f"{path!r} is not a readable .npz file ({reason:.200})") from None


# ---------- Demonstrations
@dataclasses.dataclass
class Demonstrations:
    """Recorded episodes, concatenated, like imitation's trajectories: episode e is rows
    ``starts[e]:starts[e] + lengths[e]`` of `observations` (the states acted on) and `actions`."""

    observations: np.ndarray   # (T, obs_dim) float32 in [0, 1]
    actions: np.ndarray        # (T,) int64 in the highway's action set
    lengths: np.ndarray        # (E,) int64, each >= 1, summing to T
    seeds: np.ndarray          # (E,) int64, each episode's env seed
    collided: np.ndarray       # (E,) bool, True where it ended by collision
    metrics: dict              # name → (E,) float64 (see METRICS)
    meta: dict                 # JSON-able: env config, observation layout, action names, ...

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
    """`Demonstrations` of ``policy`` (obs → action) over ``episodes`` episodes, episode i from
    env seed ``seed + i``, calling ``progress(i, metrics)`` after each. Assumes valid input
    (episodes >= 1, a seed in SEED's range): checked where it enters (the CLI, ailrs's Config)."""
    runs = []
    for i in range(episodes):
        runs.append(run_episode(env, policy, int(seed) + i))
        if progress is not None:
            progress(i, runs[-1][2])
    observations, actions, per_episode = zip(*runs)
    config = {k: list(v) if isinstance(v, tuple) else v for k, v in env.config.items()}
    return Demonstrations(
        observations=np.concatenate(observations), actions=np.concatenate(actions),
        lengths=np.array([len(a) for a in actions], dtype=np.int64),
        seeds=np.arange(int(seed), int(seed) + episodes, dtype=np.int64),
        collided=np.array([m["collision"] > 0 for m in per_episode]),
        metrics={k: np.array([m[k] for m in per_episode], dtype=np.float64) for k in METRICS},
        meta=dict(format=DEMOS_FORMAT, version=VERSION, env_config=config,
                  observation_layout=[f"lidar_{k}" for k in range(env.lidar.n_rays)]
                  + list(OBSERVATION_EXTRAS), action_names=list(ACTION_NAMES),
                  policy=getattr(policy, "__name__", type(policy).__name__)))


# A demonstrations file's arrays and their dtype kinds (meta: JSON text as uint8 bytes).
_DTYPES = dict(meta="u", observations="f", actions="iu", lengths="iu", seeds="iu", collided="b",
               **{f"metric_{k}": "f" for k in METRICS})

# The highway settings that give observations and actions their meaning (demonstrations are
# used only on a highway that agrees on them; episode length and traffic may differ).
SAME_MEANING = ("n_rays", "lidar_range", "lanes", "lane_width", "physics_hz", "decision_hz",
                "speed_min_kmh", "speed_max_kmh", "speed_step_kmh", "lane_change_seconds")


def save(path, demos):
    """Write ``demos`` to the new file ``path`` (.npz; an existing path: FileExistsError)."""
    arrays = dict(observations=demos.observations, actions=demos.actions, lengths=demos.lengths,
                  seeds=demos.seeds, collided=demos.collided,
                  **{f"metric_{k}": v for k, v in demos.metrics.items()})
    meta = np.frombuffer(json.dumps(demos.meta).encode("utf-8"), dtype=np.uint8)
    write_atomic(path, lambda f: np.savez(f, meta=meta, **arrays), exclusive=True)


def load(path, env=None):
    """The `Demonstrations` `save` wrote to ``path``, checked: arrays, dtypes, shapes, lengths
    (>= 1) summing to T, observations in [0, 1], actions in range; with ``env``, its observation
    size and SAME_MEANING settings. Any problem: a ValueError of one line naming ``path``."""
    path = os.fspath(path)
    arrays, bad = read_npz(path), lambda what: ValueError(f"{path!r}: {what}")
    if any(key not in arrays for key in _DTYPES):
        raise bad(f"not a demonstrations file (no {[k for k in _DTYPES if k not in arrays]})")
    try:
        meta = json.loads(arrays["meta"].tobytes().decode("utf-8"))
    except (ValueError, RecursionError):   # not UTF-8, not JSON
        raise bad("its metadata is not JSON text") from None
    if not (isinstance(meta, dict) and meta.get("format") == DEMOS_FORMAT and isinstance(
            meta.get("env_config"), dict) and isinstance(meta.get("observation_layout"), list)):
        raise bad(f"not a {DEMOS_FORMAT} file (its metadata)")
    obs, actions, lengths = arrays["observations"], arrays["actions"], arrays["lengths"]
    if lengths.dtype.kind not in "iu" or lengths.ndim != 1 or not len(lengths) or lengths.min() < 1:
        raise bad("lengths must hold each episode's length, a whole number >= 1")
    t, n = int(lengths.sum()), len(lengths)
    shapes = dict(meta=arrays["meta"].shape[:1], observations=(t, len(meta["observation_layout"])),
                  actions=(t,), lengths=(n,), seeds=(n,), collided=(n,))
    for key, kinds in _DTYPES.items():
        shape = shapes.get(key, (n,))   # metric_*: one an episode
        if arrays[key].dtype.kind not in kinds or arrays[key].shape != shape:
            raise bad(f"{key} is {arrays[key].dtype} {arrays[key].shape}, expected shape {shape} "
                      f"(from the {n} episode lengths and the layout) of dtype kind {kinds}")
    if not np.all((obs >= 0.0) & (obs <= 1.0)):   # NaN fails too
        raise bad("observations outside [0, 1] (or NaN)")
    if actions.min() < 0 or actions.max() >= len(ACTION_NAMES):
        raise bad(f"actions outside 0..{len(ACTION_NAMES) - 1}")
    if env is not None:   # the same highway: SAME_MEANING's settings, the observation size
        recorded, width, want = meta["env_config"], obs.shape[1], env.config
        wrong = [key for key in SAME_MEANING if recorded.get(key, want[key]) != want[key]]
        if width != env.observation_space.shape[0] or "n_rays" in wrong:
            had, seeds = recorded.get("n_rays", width - 6), arrays["seeds"]
            again = f"python expert.py --n-rays {want['n_rays']}"
            if np.all(np.diff(seeds) == 1):
                again += f" --episodes {len(seeds)} --seed {int(seeds[0])}"
            name = shlex.quote(f"{os.path.splitext(os.path.basename(path))[0]}-"
                               f"{want['n_rays']}-rays.npz")
            raise bad(f"observations have {width} values (n_rays={had}) but the env in use "
                      f"produces {env.observation_space.shape[0]} (n_rays={want['n_rays']}); "
                      f"record the same episodes with {again} --out {name} and give that file, "
                      f"or use --n-rays {had}")
        if wrong:
            raise bad(f"recorded on a highway with {wrong[0]}={recorded[wrong[0]]!r}; the env "
                      f"in use has {wrong[0]}={want[wrong[0]]!r}, so states and actions would "
                      "not mean the same")
    return Demonstrations(obs.astype(np.float32), actions.astype(np.int64),
                          lengths.astype(np.int64), arrays["seeds"].astype(np.int64),
                          arrays["collided"].astype(bool),
                          {k: arrays[f"metric_{k}"].astype(np.float64) for k in METRICS}, meta)


# ---------- Comparison table and command line
TABLE_METRICS = (("speed", "mean speed km/h"), ("lane_changes", "lane changes"),
                 ("overtakes", "overtakes"), ("violations", "violations"),
                 ("collision", "collisions /100 ep"), ("return", "env return"))


def summarize(metrics):
    """{name: (mean, std)} over episodes; collisions as a rate per 100 episodes."""
    scaled = {key: np.asarray(metrics[key], dtype=np.float64) * (100.0 if key == "collision" else 1)
              for key, _ in TABLE_METRICS}
    return {key: (float(values.mean()), float(values.std())) for key, values in scaled.items()}


def format_table(rows):
    """rows: list of (name, summarize(...) dict) → a text table with mean ± std cells."""
    lines = [f"{'policy':14s}" + "".join(f"{label:>22s}" for _, label in TABLE_METRICS)]
    lines += [f"{name:14s}" + "".join(f"{s[k][0]:>13.2f} ± {s[k][1]:<6.2f}"
                                      for k, _ in TABLE_METRICS) for name, s in rows]
    return "\n".join(lines)


def main(argv=None):
    parser = OneLineParser(prog="expert.py", description="Record, watch or measure the expert.")
    add = parser.add_argument
    add("--episodes", type=number_in(int, 1, 10**4), help="episodes to record (default 20)")
    add("--out", help="the new file to record to (default demos.npz; never replaced)")
    add("--seed", type=SEED, default=0, help=f"episode i uses env seed SEED + i (0 to {SEED_MAX})")
    add("--n-rays", type=number_in(int, 1, MAX_RAYS), default=DEFAULTS["n_rays"],
        help=f"LIDAR rays (default {DEFAULTS['n_rays']}; ailrs.py's experiment uses 16)")
    add("--watch", action="store_true", help="show the expert driving instead")
    add("--fps", type=frames_per_second, help="frames a second for --watch (default 8; 0: none)")
    add("--compare", type=number_in(int, 1, 10**4), metavar="N", help="expert vs baselines, N ep.")
    args = parser.parse_args(argv)
    # Each way of running takes its own flags, and none that it would ignore.
    mode = "--watch" if args.watch else "--compare" if args.compare is not None else "recording"
    uses = {"--watch": ["fps"], "--compare": ["compare"], "recording": ["episodes", "out"]}[mode]
    ignored = [f"--{key}" for key in ("episodes", "out", "compare", "fps")
               if getattr(args, key) is not None and key not in uses]
    if ignored:
        parser.error(f"{mode} takes no {' or '.join(ignored)} (it would be ignored)")
    env = Highway(render_mode="ansi" if args.watch else None, n_rays=args.n_rays)
    if args.watch:
        play(env, Expert.for_env(env), seed=args.seed, fps=8.0 if args.fps is None else args.fps,
             label="expert")
        return 0
    if args.compare is not None:
        rows = [(name, summarize(record(env, policy, args.compare, args.seed).metrics))
                for name, policy in (("expert", Expert.for_env(env)), ("keep lane", keep_lane),
                                     ("random", RandomPolicy(args.seed)))]
        print(f"{args.compare} episodes each, env seeds {args.seed}..{args.seed + args.compare - 1}"
              f", default highway ({env.config['episode_seconds']:g} s episodes"
              + (f", {args.n_rays} rays)" if args.n_rays != DEFAULTS["n_rays"] else ")"),
              format_table(rows), sep="\n")
        return 0

    out, episodes = "demos.npz" if args.out is None else args.out, args.episodes or 20
    if os.path.lexists(out):
        parser.error(f"--out {out!r} exists and is never replaced; give a new file name")
    if not os.path.basename(out) or not os.path.isdir(os.path.dirname(os.path.abspath(out))):
        parser.error(f"cannot write --out {out!r}: name a new file in a folder that exists")
    start = time.perf_counter()

    def progress(i, m):
        print(f"episode {i + 1:3d}/{episodes}  seed {args.seed + i}  steps {m['length']:3d}  speed "
              f"{m['speed']:5.1f} km/h  lane changes {m['lane_changes']:2d}  overtakes "
              f"{m['overtakes']:2d}  {'COLLISION' if m['collision'] else 'ok'}", flush=True)

    demos = record(env, Expert.for_env(env), episodes, args.seed, progress=progress)
    try:
        save(out, demos)
    except FileExistsError:
        parser.error(f"--out {out!r} appeared while recording and is never replaced; run again")
    s = summarize(demos.metrics)
    print(f"saved {len(demos)} episodes, {len(demos.actions)} (state, action) pairs to "
          f"{out} in {time.perf_counter() - start:.1f} s: mean speed {s['speed'][0]:.1f} "
          f"km/h, {s['lane_changes'][0]:.1f} lane changes and {s['overtakes'][0]:.1f} overtakes "
          f"an episode, {s['collision'][0]:.1f} collisions per 100 episodes")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_command_line("expert.py", main))
