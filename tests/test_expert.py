"""The expert: safe on hand-built scenes, good on real traffic; demonstrations round-trip and
bad files are rejected; the project's one file writer and one .npz reader."""

import json
import os
import signal
import stat

import numpy as np
import pytest

import expert
from expert import (DEMOS_FORMAT, METRICS, Expert, keep_lane, load, read_npz, record, save,
                    write_atomic)
from highway import ACCELERATE, DECELERATE, KEEP, LEFT, RIGHT, Highway
from in_process import run_here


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
    true = env.y[0] - (int(env.batch._ego_lanes()[0]) + 0.5) * env.lane_width
    assert ex.lateral_offset(obs) == pytest.approx(true, abs=0.1)


def test_bad_observation_shape():
    ex = Expert()
    with pytest.raises(ValueError, match="shape"):
        ex(np.zeros(10))


# ------------------------------------------------------------------ quality on real traffic
def test_expert_is_safe_and_faster_than_keeping_the_lane():
    env = Highway()
    demos = record(env, Expert.for_env(env), 4, seed=1000)
    baseline = record(env, keep_lane, 4, seed=1000)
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
    back = load(path, env=Highway(vehicles=8))
    for name in ("observations", "actions", "lengths", "seeds", "collided"):
        np.testing.assert_array_equal(getattr(back, name), getattr(demos, name))
        assert getattr(back, name).dtype == getattr(demos, name).dtype
    for k in METRICS:
        np.testing.assert_array_equal(back.metrics[k], demos.metrics[k])
    assert back.meta == json.loads(json.dumps(demos.meta)) and back.meta["format"] == DEMOS_FORMAT
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.npz"]   # no temporary file
    with np.load(path, allow_pickle=False) as f:   # plain arrays, the metadata as bytes
        assert f["meta"].dtype == np.uint8 and f["observations"].dtype == np.float32


def test_save_never_replaces(demos, tmp_path):
    path = tmp_path / "demos.npz"
    path.write_bytes(b"notes")
    with pytest.raises(FileExistsError):
        save(path, demos)
    assert path.read_bytes() == b"notes"


def demo_arrays(demos, **changes):
    """The arrays `save` writes for `demos`, with `changes` (None deletes an array)."""
    arrays = dict(observations=demos.observations, actions=demos.actions, lengths=demos.lengths,
                  seeds=demos.seeds, collided=demos.collided,
                  meta=np.frombuffer(json.dumps(demos.meta).encode(), np.uint8),
                  **{f"metric_{k}": v for k, v in demos.metrics.items()})
    arrays.update(changes)
    return {k: v for k, v in arrays.items() if v is not None}


def changed(demos, change):
    obs, actions = demos.observations.copy(), demos.actions.copy()
    if change == "missing":
        return dict(actions=None)
    if change == "obs_int":
        return dict(observations=obs.astype(np.int64))
    if change in ("nan", "range"):
        obs[3, 2] = np.nan if change == "nan" else 1.5
        return dict(observations=obs)
    if change == "bad_action":
        actions[1] = 7
        return dict(actions=actions)
    return dict(
        lengths=dict(lengths=demos.lengths + 1),
        zero_length=dict(lengths=np.array([0, *demos.lengths[1:]])),
        seeds=dict(seeds=demos.seeds[:2]), short_actions=dict(actions=demos.actions[:-1]),
        meta_text=dict(meta=np.frombuffer(b"{not json", np.uint8)),
        format=dict(meta=np.frombuffer(json.dumps({"format": "other"}).encode(), np.uint8)),
    )[change]


@pytest.mark.parametrize("change,match", [
    ("missing", r"not a demonstrations file \(no \['actions'\]\)"),
    ("obs_int", "observations is int64"), ("nan", "NaN"),
    ("range", "outside \\[0, 1\\]"), ("bad_action", "actions outside"),
    ("lengths", "observations is float32"), ("zero_length", "lengths must"),
    ("seeds", r"seeds is int64 \(2,\)"), ("short_actions", "actions is int64"),
    ("meta_text", "not JSON"), ("format", "not a ailrs-demonstrations-v2 file"),
])
def test_bad_contents_are_rejected(demos, tmp_path, change, match):
    path = tmp_path / "bad.npz"
    np.savez(path, **demo_arrays(demos, **changed(demos, change)))
    with pytest.raises(ValueError, match=match) as error:
        load(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_observation_size_must_match_the_env(demos, tmp_path):
    path = tmp_path / "demos.npz"
    save(path, demos)
    with pytest.raises(ValueError, match="env in use.*record the same episodes with python "
                       "expert.py --n-rays 16 --episodes 3 --seed 5 --out demos-16-rays.npz"):
        load(path, env=Highway(n_rays=16))
    with pytest.raises(ValueError, match="lanes=5.*lanes=4"):
        load(path, env=Highway(lanes=4))


# ------------------------------------------------------------------ write_atomic and read_npz
def writing(data):
    return lambda f: f.write(data)


def test_write_atomic_writes_and_replaces(tmp_path):
    path = tmp_path / "f.bin"
    write_atomic(path, writing(b"one"))
    write_atomic(path, writing(b"two"))
    assert path.read_bytes() == b"two" and os.listdir(tmp_path) == ["f.bin"]
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask   # open()'s mode, not mkstemp's


def existing(path, kind, target):
    """Make `path` an existing thing of `kind` (a link points at `target`, which holds b"keep")."""
    target.write_bytes(b"keep")
    if kind == "file":
        path.write_bytes(b"keep")
    elif kind == "folder":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    else:
        path.symlink_to(target if kind == "symlink" else target.parent / "nowhere")


@pytest.mark.parametrize("kind", ["file", "symlink", "dangling symlink", "folder"])
def test_write_atomic_exclusive_refuses_any_existing_path(tmp_path, kind):
    target, path = tmp_path / "target", tmp_path / "out"
    existing(path, kind, target)
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(FileExistsError) as error:
        write_atomic(path, writing(b"new"), exclusive=True)
    assert error.value.filename == str(path)
    assert sorted(os.listdir(tmp_path)) == before and target.read_bytes() == b"keep"
    if kind == "file":
        assert path.read_bytes() == b"keep"
    else:
        assert path.is_symlink() if kind.endswith("symlink") else path.is_dir()


def test_write_atomic_replaces_a_symlink_itself_never_its_target(tmp_path):
    target, link = tmp_path / "target", tmp_path / "link"
    target.write_bytes(b"keep")
    link.symlink_to(target)
    write_atomic(link, writing(b"new"))
    assert not link.is_symlink() and link.read_bytes() == b"new"
    assert target.read_bytes() == b"keep"


@pytest.mark.parametrize("exclusive", [False, True])
def test_a_failing_write_leaves_the_old_file_and_no_temporary_file(tmp_path, exclusive):
    path = tmp_path / ("new" if exclusive else "old")
    if not exclusive:
        path.write_bytes(b"old")

    def fails(f):
        f.write(b"partial")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        write_atomic(path, fails, exclusive=exclusive)
    assert os.listdir(tmp_path) == ([] if exclusive else ["old"])
    assert exclusive or path.read_bytes() == b"old"


@pytest.mark.parametrize("where", ["a missing folder", "a folder"])
def test_write_atomic_errors_name_the_path(tmp_path, where):
    if where == "a folder":
        path = tmp_path / "d"
        path.mkdir()
    else:
        path = tmp_path / "missing-folder" / "f.bin"
    with pytest.raises(OSError) as error:
        write_atomic(path, writing(b"x"))
    assert error.value.filename == str(path)
    assert os.listdir(tmp_path) == ([] if where == "a missing folder" else ["d"])


def test_read_npz_reads_every_array(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, x=np.arange(3), y=np.eye(2))
    arrays = read_npz(path)
    assert sorted(arrays) == ["x", "y"] and arrays["y"].tolist() == [[1, 0], [0, 1]]


@pytest.mark.parametrize("kind,match", [
    ("missing", "No such file"), ("fifo", "a fifo"), ("folder", "a folder"),
    ("truncated", "not a readable .npz"), ("pickled", "not a readable .npz"),
    ("not a zip", "not a readable .npz"), ("npy", "not a readable .npz"),
])
def test_read_npz_refuses_in_one_line_naming_the_path(tmp_path, kind, match):
    path = tmp_path / "x.npz"
    if kind == "fifo":
        os.mkfifo(path)                  # no writer: an open that waited would block for ever
    elif kind == "folder":
        path.mkdir()
    elif kind == "truncated":
        np.savez(path, x=np.arange(1000))
        path.write_bytes(path.read_bytes()[:-300])
    elif kind == "pickled":
        np.savez(path, x=np.array([object(), 1], dtype=object))
    elif kind == "not a zip":
        path.write_bytes(b"this is not a zip file at all")
    elif kind == "npy":
        with open(path, "wb") as f:
            np.save(f, np.arange(3))
    def blocked(signum, frame):
        raise TimeoutError("read_npz blocked")

    previous = signal.signal(signal.SIGALRM, blocked)
    signal.setitimer(signal.ITIMER_REAL, 10)     # an open that blocks fails the test
    try:
        with pytest.raises(ValueError, match=match) as error:
            read_npz(path)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


# ------------------------------------------------------------------ command line
def run_cli_here(*args):
    """`python expert.py ARGS`, in this process (its output, exit code and one-line errors)."""
    return run_here("expert.py", *args)


def test_cli_records_with_progress(tmp_path):
    out = tmp_path / "d.npz"
    r = run_cli_here("--episodes", "2", "--out", str(out), "--seed", "3")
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


@pytest.mark.parametrize("kind", ["file", "symlink", "fifo", "folder"])
def test_cli_never_overwrites_an_existing_out(tmp_path, kind):
    out, target = tmp_path / "d.npz", tmp_path / "target"
    existing(out, kind, target)
    before = sorted(os.listdir(tmp_path))
    r = run_cli_here("--episodes", "1", "--out", str(out))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "exists and is never replaced" in r.stderr and r.stdout == ""
    assert sorted(os.listdir(tmp_path)) == before and target.read_bytes() == b"keep"
    assert kind != "file" or out.read_bytes() == b"keep"


def test_cli_out_appearing_while_recording_is_not_replaced(tmp_path, monkeypatch):
    out = tmp_path / "d.npz"

    def record_then_someone_writes(*args, **kwargs):
        demos = record(*args, **kwargs)
        out.write_bytes(b"theirs")
        return demos

    monkeypatch.setattr(expert, "record", record_then_someone_writes)
    r = run_cli_here("--episodes", "1", "--out", str(out))
    assert r.returncode == 2 and "appeared while recording" in r.stderr
    assert out.read_bytes() == b"theirs" and os.listdir(tmp_path) == ["d.npz"]


def test_cli_watch():
    r = run_cli_here("--watch", "--fps", "0")
    assert r.returncode == 0 and "expert:" in r.stdout and "E" in r.stdout
