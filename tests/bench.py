"""Benchmarks: prints figures, asserts nothing (pytest does not collect this file).

    python tests/bench.py            # decision steps per second, one env and a batch of 32,
                                     # and the training loop batched and one by one (one core)
    python tests/bench.py --quick    # shorter runs
    python tests/bench.py --sweep climb --seeds 0 1   # AILRS settings: theta_t's agreement, speed,
                                                 # collisions along training (slow; the figures:
                                                 # EXERCISES.md, search-budget's key)
    python tests/bench.py --dagger               # what agreement the linear policy class can reach
    python tests/bench.py --lidar                # microseconds a LIDAR scan: scan, scan_reference
    python tests/bench.py --signals 300          # Ctrl-C, a SIGTERM to the process group, a
                                                 # SIGKILL to a worker or to the trainer at random
                                                 # moments of training with 2 workers: how many
                                                 # stops hang, how long they take (slow)
    python tests/bench.py --pool                 # ailrs.Workers against ProcessPoolExecutor, and
                                                 # the workers a SIGKILLed trainer leaves behind
    python tests/bench.py --gymnasium            # ailrs/Highway-v0's vector env against
                                                 # gymnasium's SyncVectorEnv (and highway-env's
                                                 # highway-fast-v0 where it is installed)
    python tests/bench.py --curve-table DIR ...  # the runs' learning curve: mean agreement
                                                 # over the seeds at each point, with its 95 %
                                                 # interval, beside the final table's
    python tests/bench.py --seeds-table DIR ...  # the six-seed table from the runs' folders
                                                 # (python ailrs.py --seed S --out DIR): per
                                                 # seed and across seeds, with 95 % intervals
                                                 # and the paper's claims judged

Each speed is the best of three runs of ``--steps`` decision steps with uniformly random
actions (episodes are reset as they end), in this one process; a batch counts the steps of all
its episodes.

What it printed on this project's 2-core machine, shared with other work. Between windows the
same command moved by up to 2x (the training loop's one-by-one figure read 1.52 and 2.97 s an
iteration), so ratios are taken within one window. ``python tests/bench.py``:

    decision steps per second, one process;   one env  batch of 32
    defaults (5 lanes, 12 vehicles, 10/2 Hz, 32 rays)                     1594        12969  (8.1x)
    the experiment's highway (defaults with 16 rays)                      1156        10998  (9.5x)
    paper's LIDAR (defaults with 360 rays)                                 976         2434  (2.5x)
    highway-v0 settings (4 lanes, 50 vehicles, 15/1 Hz, 16 rays)           640         1894  (3.0x)  (121x and 357x highway-v0's 5.3)

    the training loop, one process, N = 16 (32 rollouts an iteration), seconds an iteration:
      one by one 3.127   batched 0.281   (11.1x)

(This recording's label says N = 16, but the loop trains with the experiment's N,
``ailrs.Config.n_directions``, which was 32 when it was recorded, so the figure is most likely
for 64 rollouts an iteration. The label prints the N the loop runs.)

* A batch of 32 against one env: 7.4-9.6x more decision steps a second on the 16- and 32-ray
  highways (the run above and an earlier one). With 360 rays the LIDAR's 360 C calls an
  episode-step dominate and batching buys 2.2-2.5x.
* The training loop: 11.1x faster batched than one by one through the same code in the run
  above (9.5x and 10.6x in two other windows). Against the code before batching (`ailrs.train`
  at N 16, K 8, one process, best of three runs of six iterations, each pair measured in the same
  window): 0.79-1.02 s an iteration there, 0.16-0.19 s batched, 4.5-6.3x.
* The single env is slower than before batching: as a batch of one it pays the batch's masks and
  bookkeeping on every step. At the experiment's 16 rays 1,590-1,720 decision steps a second
  against 2,120-3,160 for the code before batching (best of five runs of 2,000 steps, pairs
  measured in the same window; the table's 1,156 caught a slower moment); the table's 1,594 at
  the default 32 rays is below the 2,000 the unbatched env reached. Everything that runs many
  episodes (training, evaluation, DAgger) batches; demonstrations and ``python highway.py`` run
  one episode at a time.
* Where a batched step's time goes (cProfile, 32 episodes): the LIDAR's segment queries (about
  0.8 us each, 16 an episode, chipmunk's C query made directly), pymunk's pose sync and collision
  step (1.26 syncs an episode-step, through pymunk's public batch API), then the vectorised IDM,
  MOBIL and observation. Before batching a step was mostly numpy call overhead on 13-element
  arrays; batching turns 32 of those calls into one.

``python tests/bench.py --signals 6`` stops a training with 2 workers of the main job's settings
6 times each way, at random moments 0.05-1 s into a run, and counts a stop that takes over 30 s
as hung: a Ctrl-C, a SIGTERM to the process group, a SIGKILL to one worker (`ailrs.train`
stops its workers and the exception comes out at once), and a SIGKILL to the trainer itself
("orphan": how long its workers outlive it; each ends at its pipe's EOF, once it has finished
the share it was computing). On the 2-core machine, shared with other jobs:

    worker-kill   6 worker SIGKILLs: 0 hung (no stop within 30 s); stop took median 0.033 s, 99th percentile 0.061 s, max 0.062 s
    ctrl-c        6 Ctrl-C's: 0 hung (no stop within 30 s); stop took median 0.018 s, 99th percentile 0.035 s, max 0.036 s
    group-sigterm 6 group SIGTERMs: 0 hung (no stop within 30 s); stop took median 0.016 s, 99th percentile 0.021 s, max 0.022 s
    orphan        6 trainer SIGKILLs: 0 hung (no stop within 30 s); stop took median 1.570 s, 99th percentile 2.008 s, max 2.017 s

``python tests/bench.py --pool`` times an iteration's 64 rollouts in `ailrs.Workers` and in the
stdlib's ProcessPoolExecutor, 2 workers each (interleaved; the same rollouts), then SIGKILLs a
trainer of each in the middle of a collect. On the 2-core machine, loaded by other jobs
(load average 4.4), so the speeds are equal within its noise:

    an iteration's 64 rollouts on 2 workers (best / median of 8, interleaved); the same rollouts: True
      ailrs.Workers        1.037 / 2.124 s
      ProcessPoolExecutor  1.135 / 1.934 s
      ours   pool: 0 of 2 workers alive 3 s after their trainer was SIGKILLed
      stdlib pool: 2 of 2 workers alive 3 s after their trainer was SIGKILLed

The stdlib's workers wait on a call queue whose writing end they hold themselves, so they never
see EOF: they stay until killed by hand. BLAS threads (`python ailrs.py --iters 20 --workers 2`,
twice each, interleaved, same load): with OPENBLAS_NUM_THREADS=1 in the environment 32.9 and
35.5 s of CPU (wall 66.6, 55.8 s), without it 41.8 and 43.2 s (wall 54.2, 69.1 s), the code
before this one (which set one BLAS thread in its workers alone) 43.0 s (wall 67.2 s): one BLAS
thread saves about a fifth of the CPU, in the trainer's own BLAS calls (the discriminator's
matrix products), not in the workers'; the wall time moved within the machine's noise.

``python tests/bench.py --gymnasium --steps 2000``: ailrs/Highway-v0's vector env made 1,725 and
3,093 env steps a second at 8 and 32 envs, against gymnasium's ``SyncVectorEnv``'s 379 and 331;
highway-env 1.12.2's highway-fast-v0 in a ``SyncVectorEnv`` of 8: 12. ``--lidar``: EXERCISES.md
(lidar-scan's key) has what it printed.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # the project's modules

from highway import DEFAULTS, Highway, HighwayBatch  # noqa: E402
from wrappers import OneByOne  # noqa: E402

# highway-env's highway-v0: 4 lanes, 50 vehicles, 15 Hz physics, 1 Hz decisions; with
# LidarObservation's 16 cells up to 60 m. highway-v0 itself does about 5.3 decision steps a
# second on this kind of machine (see ../shared/DESIGN.md).
HIGHWAY_V0 = dict(lanes=4, vehicles=50, physics_hz=15, decision_hz=1, n_rays=16, lidar_range=60.0)
HIGHWAY_V0_STEPS_PER_SECOND = 5.3


def steps_per_second(config, steps, seed=0, repeats=3):
    """Best of ``repeats`` runs: decision steps per second with random actions."""
    best = 0.0
    for r in range(repeats):
        env = Highway(**config)
        rng = np.random.default_rng(seed + r)
        env.reset(seed=seed + r)
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            if terminated or truncated:
                env.reset()
        best = max(best, steps / (time.perf_counter() - start))
    return best


def batch_steps_per_second(config, steps, size=32, seed=0, repeats=3):
    """Best of ``repeats`` runs: decision steps per second of a batch of ``size`` episodes with
    random actions, counting every running episode's step; the batch is reset when all end."""
    best = 0.0
    for r in range(repeats):
        batch = HighwayBatch(size, **config)
        rng = np.random.default_rng(seed + r)
        batch.reset(seeds=[seed + r + size * k for k in range(size)])
        done, start = 0, time.perf_counter()
        while done < steps:
            done += int(np.count_nonzero(~batch.done))
            batch.step(rng.integers(0, 5, size))
            if batch.done.all():
                batch.reset()
        best = max(best, done / (time.perf_counter() - start))
    return best


def training_seconds_per_iteration(make_env, iters=6, repeats=3, **settings):
    """Best of ``repeats``: seconds per AILRS iteration in one process (the experiment's
    highway and settings, 5 demonstration episodes), from the second iteration on."""
    import functools

    import ailrs
    from expert import Expert, record

    config = ailrs.Config(**settings)
    env = Highway(**ailrs.env_config(config))
    demos = record(env, Expert.for_env(env), 5, ailrs.DEMO_SEED_BASE)
    best = float("inf")
    for _ in range(repeats):
        _, history = ailrs.train(functools.partial(make_env, **ailrs.env_config(config)), demos,
                                 iters=iters, n_directions=config.n_directions,
                                 top_k=config.top_k, workers=1)
        best = min(best, float(np.mean([r["seconds"] for r in history[1:]])))
    return best


# --sweep NAME trains each setting of SWEEPS[NAME] (Config fields changed from the experiment's
# defaults) at each seed, and evaluates theta_t every `every` iterations on held-out validation
# episodes: env seeds VALIDATION_SEED_BASE + i, disjoint from the demonstrations', the final
# evaluation's and the learning curve's, so settings are never chosen on the episodes the README
# reports.
VALIDATION_SEED_BASE = 2**31 + 3 * 10**6

# The settings that the sweeps compared (EXERCISES.md's key of search-budget has the figures).
# The key has three rows more, measured with options this code does not have because they did
# not help (quadratic discriminator features, a perturbation scale relative to ||theta||, 40-step
# training rollouts).
SWEEPS = {
    "climb": [
        dict(n_directions=16, top_k=8, step_size=0.05),
        dict(n_directions=16, top_k=16, step_size=0.025),
        dict(n_directions=32, top_k=32, step_size=0.025),
        dict(n_directions=32, top_k=32, step_size=0.0125),
        dict(n_directions=32, top_k=32, step_size=0.025, reward="oracle"),
        dict(n_directions=32, top_k=32, step_size=0.025, disc_steps=30),
        dict(n_directions=48, top_k=48, step_size=0.025),
    ],
}


def _sweep_one(job):
    """Train one setting at one seed; evaluate theta_t every `every` iterations."""
    import ailrs
    from expert import Expert

    settings, seed, iters, every, episodes = job
    config = ailrs.Config(**dict(settings, seed=seed, iters=iters))
    env = ailrs.make_highway(config)
    expert = Expert.for_env(env)
    demos = ailrs.record_demonstrations(config)
    curve = []

    def callback(state, record):
        if state.iteration % every == 0:
            m = ailrs.evaluate(env, state.policy(), expert, episodes, VALIDATION_SEED_BASE)
            curve.append((state.iteration, float(m["agreement"].mean()), float(m["speed"].mean()),
                          float(m["lane_changes"].mean()), float(m["overtakes"].mean()),
                          100.0 * float(m["collision"].mean())))

    start = time.perf_counter()
    ailrs.train(ailrs.highway_maker(config), demos, iters=config.iters, workers=1,
                callback=callback, oracle=ailrs.oracle_for(config, expert),
                **ailrs.train_settings(config))
    return settings, seed, curve, time.perf_counter() - start


def sweep(name, iters, seeds, every, episodes, processes):
    """Print agreement / speed / lane changes / overtakes / collisions per 100 of theta_t along
    training, for each setting of SWEEPS[name] at each seed (one process a run)."""
    import multiprocessing

    import ailrs
    from expert import Expert

    config = ailrs.Config()
    env = ailrs.make_highway(config)
    expert = Expert.for_env(env)
    m = ailrs.evaluate(env, expert, expert, episodes, VALIDATION_SEED_BASE)
    print(f"{iters} iterations, seeds {', '.join(map(str, seeds))}; {episodes} validation "
          f"episodes at every {every}th iteration: agreement / speed km/h / lane changes / "
          f"overtakes / collisions per 100. The expert there: {m['speed'].mean():.1f} km/h, "
          f"{m['lane_changes'].mean():.2f} lane changes, {m['overtakes'].mean():.2f} overtakes, "
          f"{100 * m['collision'].mean():.0f} collisions per 100", flush=True)
    jobs = [(settings, seed, iters, every, episodes) for settings in SWEEPS[name]
            for seed in seeds]
    with multiprocessing.Pool(processes) as pool:
        for settings, seed, curve, seconds in pool.imap(_sweep_one, jobs):
            cells = "  ".join(f"{it}: {a:.2f}/{v:.0f}/{lc:.1f}/{ov:.1f}/{c:.0f}"
                              for it, a, v, lc, ov, c in curve)
            print(f"{settings} seed {seed} ({seconds:.0f} s)  {cells}", flush=True)


def dagger(rounds=8, episodes=20):
    """How far the linear policy class can agree with the expert on its own states
    (`ailrs.dagger`), each round's policy evaluated on held-out episodes."""
    import ailrs
    from expert import Expert

    config = ailrs.Config()
    env = ailrs.make_highway(config)
    expert = Expert.for_env(env)
    demos = ailrs.record_demonstrations(config)
    print(f"DAgger on the experiment's highway ({config.n_rays} rays), {episodes} held-out "
          "episodes a round")
    policies, pairs = ailrs.dagger(env, ailrs.expert_oracle(expert), demos, rounds=rounds,
                                   episodes=episodes, bc_steps=config.bc_steps)
    for r, (policy, fitted_on) in enumerate(zip(policies, pairs)):
        held_out = ailrs.evaluate(env, policy, expert, episodes)
        print(f"round {r}: {fitted_on:6d} pairs  on-policy agreement "
              f"{held_out['agreement'].mean():.3f}  speed {held_out['speed'].mean():.1f} km/h  "
              f"collisions/100 {100 * held_out['collision'].mean():.0f}", flush=True)


def lidar_timings(rays=(16, 360), repeats=5, scans=500, seed=0):
    """Microseconds a scan of the ego's LIDAR on the default highway (with `rays` rays): the
    fast `scan` (direct C calls) and `scan_reference` (pymunk's public segment_query_first, the
    lidar-scan exercise), each the best of `repeats` runs of `scans` scans from the same pose."""
    from highway import CAT_EGO

    print(f"microseconds a LIDAR scan on the default highway, best of {repeats} x {scans} scans")
    for n_rays in rays:
        env = Highway(n_rays=n_rays)
        env.reset(seed=seed)
        pose = (env.space, (env.x[0], env.y[0]), 0.0)
        cells = []
        for name in ("scan", "scan_reference"):
            scan, best = getattr(env.lidar, name), float("inf")
            for _ in range(repeats):
                start = time.perf_counter()
                for _ in range(scans):
                    scan(*pose, exclude=CAT_EGO)
                best = min(best, (time.perf_counter() - start) / scans)
            cells.append(f"{name} {1e6 * best:7.1f}")
        print(f"{n_rays:4d} rays: " + "   ".join(cells), flush=True)


SIGNAL_MODES = ("ctrl-c", "group-sigterm", "worker-kill", "orphan")


def _signals_child(mode):
    """--signals' child: train the experiment's highway with 2 workers again and again, each
    time until it is stopped; print "go" as a run starts and "stopped" as the KeyboardInterrupt
    (or, in mode worker-kill, ailrs.WorkerDied) comes out of train. Mode "group-sigterm"
    handles SIGTERM as the command line does."""
    import faulthandler
    import signal

    import ailrs
    import highway
    from expert import Expert, record
    if mode == "group-sigterm":
        def terminate(signum, frame):
            raise highway.Terminated(signum)
        signal.signal(signal.SIGTERM, terminate)
    faulthandler.register(signal.SIGUSR1, all_threads=True)   # a hung stop: where it hangs
    stops = (ailrs.WorkerDied,) if mode == "worker-kill" else (KeyboardInterrupt,)
    config = ailrs.Config()
    env = ailrs.make_highway(config)
    demos = record(env, Expert.for_env(env), 2, seed=0)
    while True:
        print("go", flush=True)
        try:
            ailrs.train(ailrs.highway_maker(config), (demos.observations, demos.actions),
                        iters=10 ** 6, workers=2, **ailrs.train_settings(config))
        except stops:
            print("stopped", flush=True)


def _children(pid):
    """The pids of a process's children (Linux's /proc)."""
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(word) for word in f.read().split()]


def _running(pid):
    """Whether process `pid` exists and is not a zombie (Linux's /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def signals(trials, mode, seed=0, patience=30.0):
    """Stop a child training with 2 workers `trials` times, each a uniform 0.05-1.0 s after a
    run started: by a Ctrl-C (SIGINT) to the child (mode ctrl-c), a SIGTERM to its
    whole process group (group-sigterm: what `timeout`, `kill -- -PGID` or Slurm send), or a
    SIGKILL to one of its workers (worker-kill). A stop that takes longer than `patience`
    seconds counts as hung (the child is then killed and restarted). Mode orphan SIGKILLs the
    child itself and times until both its workers are gone (a new child trains each trial).
    Prints the count and the stop times."""
    import os
    import random
    import signal
    import subprocess
    rng = random.Random(seed)
    child, lines = None, None
    stops, hung = [], 0
    for trial in range(trials):
        if child is None:
            child = subprocess.Popen([sys.executable, __file__, "--signals-child", mode],
                                     stdout=subprocess.PIPE, text=True, start_new_session=True)
            lines = _line_reader(child.stdout)
        if lines.get(timeout=120) != "go":
            raise SystemExit("tests/bench.py: the --signals child did not start a run")
        time.sleep(rng.uniform(0.05, 1.0))
        sent = time.perf_counter()
        if mode == "group-sigterm":
            os.killpg(child.pid, signal.SIGTERM)
        elif mode in ("worker-kill", "orphan"):
            workers = []
            while len(workers) < 2 and time.perf_counter() - sent < patience:
                workers = _children(child.pid)
            sent = time.perf_counter()
            if mode == "orphan":   # the trainer SIGKILLed: how long its workers outlive it
                os.kill(child.pid, signal.SIGKILL)
                child.wait()
                while (any(_running(pid) for pid in workers)
                       and time.perf_counter() - sent < patience):
                    time.sleep(0.001)
                if any(_running(pid) for pid in workers):
                    hung += 1
                    os.killpg(child.pid, signal.SIGKILL)
                else:
                    stops.append(time.perf_counter() - sent)
                child = None
                continue
            os.kill(rng.choice(workers), signal.SIGKILL)
        else:
            child.send_signal(signal.SIGINT)
        try:
            assert lines.get(timeout=patience) == "stopped"
            stops.append(time.perf_counter() - sent)
        except Exception:                      # queue.Empty: no "stopped" within patience
            if child.poll() is not None:
                raise SystemExit(f"tests/bench.py: the --signals child ended ({child.returncode})")
            hung += 1
            print(f"trial {trial}: hung; the child's threads:", file=sys.stderr, flush=True)
            child.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
            child = None
    if child is not None:
        os.killpg(child.pid, signal.SIGKILL)
        child.wait()
    stops = np.array(stops) if stops else np.zeros(1)
    what = {"ctrl-c": "Ctrl-C's", "group-sigterm": "group SIGTERMs",
            "worker-kill": "worker SIGKILLs", "orphan": "trainer SIGKILLs"}[mode]
    print(f"{mode:13s} {trials} {what}: {hung} hung (no stop within {patience:.0f} s); "
          f"stop took median {np.median(stops):.3f} s, 99th percentile "
          f"{np.percentile(stops, 99):.3f} s, max {stops.max():.3f} s", flush=True)


def _pool_setup(seed=0):
    """The experiment's highway maker and an iteration's 2N (theta, env seed) pairs around a
    policy fitted by BC, with its mu and sigma."""
    import ailrs
    config = ailrs.Config()
    demos = ailrs.record_demonstrations(dataclasses_replace(config, demo_episodes=3))
    theta, mu, sigma = ailrs.fit_bc(demos.observations, demos.actions, 5, steps=200)
    rng = np.random.default_rng(seed)
    thetas = [theta + 0.05 * rng.standard_normal(theta.shape)
              for _ in range(2 * config.n_directions)]
    seeds = [int(s) for s in rng.integers(0, 2**31 - 1, len(thetas))]
    return ailrs.highway_maker(config), thetas, mu, sigma, seeds


def dataclasses_replace(config, **changes):
    import dataclasses
    return dataclasses.replace(config, **changes)


_POOL_ENV = {}


def _pool_init(maker):
    _POOL_ENV["env"], _POOL_ENV["batches"] = maker(), {}


def _pool_share(share):
    import ailrs
    return [(r.observations, r.actions, r.env_return, r.length, r.last_info)
            for r in ailrs.collect_batched(_POOL_ENV["env"], _POOL_ENV["batches"], *share)]


def _stdlib_collect(executor, count, thetas, mu, sigma, seeds):
    import ailrs
    shares = [(thetas[i::count], mu, sigma, seeds[i::count]) for i in range(count)]
    rollouts = [None] * len(thetas)
    for i, share in enumerate(executor.map(_pool_share, shares)):
        rollouts[i::count] = [ailrs.Rollout(*fields) for fields in share]
    return rollouts


def _pool_child(kind):
    """--pool's child: start a pool of 2 workers of `kind` (ours or stdlib), print their pids,
    then collect iterations until killed."""
    import concurrent.futures
    import ailrs
    maker, thetas, mu, sigma, seeds = _pool_setup()
    if kind == "ours":
        pool = ailrs.Workers(maker, 2)
        pids = [p.pid for p in pool.processes]
        run = lambda: pool.collect(thetas, mu, sigma, seeds)   # noqa: E731
    else:
        pool = concurrent.futures.ProcessPoolExecutor(2, initializer=_pool_init, initargs=(maker,))
        pool.submit(int).result()
        run = lambda: _stdlib_collect(pool, 2, thetas, mu, sigma, seeds)   # noqa: E731
        run()
        pids = list(pool._processes)
    print(" ".join(map(str, pids)), flush=True)
    while True:
        run()


def pool_comparison(repeats=8):
    """Seconds an iteration's 2N rollouts take in ailrs.Workers(2) and in the stdlib's
    ProcessPoolExecutor(2) (best of `repeats`, after a warm-up), and how many of each pool's
    workers are still alive 3 s after their trainer is SIGKILLed in the middle of a collect."""
    import concurrent.futures
    import os
    import signal
    import subprocess
    import ailrs
    maker, thetas, mu, sigma, seeds = _pool_setup()
    ours = ailrs.Workers(maker, 2)
    stdlib = concurrent.futures.ProcessPoolExecutor(2, initializer=_pool_init, initargs=(maker,))
    runs = {"ailrs.Workers": lambda: ours.collect(thetas, mu, sigma, seeds),
            "ProcessPoolExecutor": lambda: _stdlib_collect(stdlib, 2, thetas, mu, sigma, seeds)}
    try:
        got = {name: run() for name, run in runs.items()}     # warm-up, and the rollouts
        times = {name: [] for name in runs}
        for _ in range(repeats):                # interleaved: a busy moment hits both alike
            for name, run in runs.items():
                start = time.perf_counter()
                run()
                times[name].append(time.perf_counter() - start)
    finally:
        ours.stop()
        stdlib.shutdown(cancel_futures=True)
    same = all(np.array_equal(a.observations, b.observations) and a.env_return == b.env_return
               for a, b in zip(*got.values()))
    print(f"an iteration's {len(thetas)} rollouts on 2 workers (best / median of {repeats}, "
          f"interleaved); the same rollouts: {same}")
    for name, seconds in times.items():
        print(f"  {name:20s} {min(seconds):.3f} / {np.median(seconds):.3f} s")
    for kind in ("ours", "stdlib"):
        child = subprocess.Popen([sys.executable, __file__, "--pool-child", kind],
                                 stdout=subprocess.PIPE, text=True)
        pids = [int(word) for word in child.stdout.readline().split()]
        time.sleep(0.5)                          # in the middle of a collect
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        time.sleep(3.0)
        alive = [pid for pid in pids if _running(pid)]
        print(f"  {kind:6s} pool: {len(alive)} of {len(pids)} workers alive 3 s after their "
              "trainer was SIGKILLed")
        for pid in alive:                        # ours to clean up: they were started here
            os.kill(pid, signal.SIGKILL)


def vector_steps_per_second(env, steps, seed=0, repeats=3):
    """Best of ``repeats`` runs: env steps per second of a gymnasium VectorEnv with random
    actions, counting num_envs steps a call to step (autoreset steps included)."""
    best = 0.0
    for r in range(repeats):
        env.reset(seed=seed + r)
        env.action_space.seed(seed + r)
        calls, start = max(steps // env.num_envs, 1), time.perf_counter()
        for _ in range(calls):
            env.step(env.action_space.sample())
        best = max(best, calls * env.num_envs / (time.perf_counter() - start))
    return best


def gymnasium_speeds(steps, sizes=(8, 32)):
    """ailrs/Highway-v0's vector env against SyncVectorEnv of single envs (the experiment's
    highway: 16 rays, 12 vehicles, 40 s), and highway-env's highway-fast-v0 if installed."""
    try:
        import gymnasium
    except ImportError:
        raise SystemExit("tests/bench.py: --gymnasium needs gymnasium: pip install gymnasium")
    import highway
    highway.register_gymnasium()
    config = dict(n_rays=16, vehicles=12, episode_seconds=40.0)
    print(f"{'gymnasium ' + gymnasium.__version__ + ', env steps per second, one process':55s} "
          f"{'vector env':>11s} {'SyncVectorEnv':>14s}")
    for size in sizes:
        ours = gymnasium.make_vec(highway.GYMNASIUM_ID, num_envs=size,
                                  vectorization_mode="vector_entry_point", **config)
        sync = gymnasium.make_vec(highway.GYMNASIUM_ID, num_envs=size, vectorization_mode="sync",
                                  **config)
        a, b = vector_steps_per_second(ours, steps), vector_steps_per_second(sync, steps)
        name = f"ailrs/Highway-v0, {size} envs"
        print(f"{name:55s} {a:11.0f} {b:14.0f}  ({a / b:.1f}x)")
    try:
        import highway_env  # noqa: F401  (registers highway-fast-v0)
    except ImportError:
        print("highway-env is not installed (pip install highway-env): highway-fast-v0 skipped")
        return
    gymnasium.register_envs(highway_env)
    for size in sizes[:1]:
        fast = gymnasium.make_vec("highway-fast-v0", num_envs=size, vectorization_mode="sync")
        speed = vector_steps_per_second(fast, max(steps // 10, size), repeats=1)
        name = f"highway-env's highway-fast-v0, {size} envs (its own defaults)"
        print(f"{name:55s} {'':>11s} {speed:14.0f}")


# --seeds-table: AILRS's columns of the README's six-seed table, in its order.
SEEDS_TABLE = (("speed", "speed km/h"), ("lane_changes_normalized", "lane changes / expert"),
               ("lane_change_reward", "lane-change reward"), ("overtakes", "overtakes"),
               ("collisions_per_100", "collisions/100"), ("action_switches", "action switches"),
               ("agreement", "agreement"))


def read_results(folder):
    """A run folder's results.json, with its intervals; else a ValueError of one line."""
    import json

    path = Path(folder) / "results.json"
    try:
        results = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise ValueError(f"{path}: not a readable results.json ({error})") from None
    if not (isinstance(results, dict) and "claims" in results and "seed" in results and
            "ci95" in results.get("policies", {}).get("ailrs", {}).get("agreement", {})):
        raise ValueError(f"{path} has no intervals (written before they were); evaluate the run "
                         f"again: python ailrs.py --eval {folder}")
    return results


def seeds_table(folders):
    """Markdown tables of the runs in `folders` (`python ailrs.py --seed S --out DIR` each):
    AILRS's figures per seed, mean [95 % interval] over that run's held-out episodes; each claim's
    verdict per seed and policy, from the paired difference on the episodes; and across the seeds
    the mean of the seeds' means with its 95 % interval over them (`ailrs.interval`, t on
    seeds - 1 degrees of freedom), and each claim judged by the seeds' mean differences (but
    where they are all equal: BC's fit does not depend on the seed). One run: its rows alone."""
    import ailrs

    runs = [read_results(folder) for folder in folders]
    across = f"mean of {len(runs)} seeds"
    lines = ["| seed | episodes | " + " | ".join(label for _, label in SEEDS_TABLE) + " |",
             "| --- " * (len(SEEDS_TABLE) + 2) + "|"]
    for r in runs:
        cells = [ailrs.format_interval(r["policies"]["ailrs"][k]) for k, _ in SEEDS_TABLE]
        lines.append(f"| {r['seed']} | {r['eval_episodes']} | " + " | ".join(cells) + " |")
    means = [[r["policies"]["ailrs"][k]["mean"] for r in runs] for k, _ in SEEDS_TABLE]
    if len(runs) > 1:
        lines.append(f"| {across} | | " + " | ".join(
            "n/a" if None in m else ailrs.format_interval(ailrs.figure_of(*ailrs.interval(m)))
            for m in means) + " |")
    names = [name for name in runs[0]["claims"][0] if name not in ("claim", "metric")]
    columns = [(i, claim, name) for i, claim in enumerate(ailrs.CLAIMS) for name in names]
    lines += ["", "Claims: " + "; ".join(f"claim {i + 1}, {text}" for i, (text, _, _) in
                                          enumerate(ailrs.CLAIMS)) + ". Verdict from the paired "
              "difference policy - expert, mean [95 % interval]:", "",
              "| seed | " + " | ".join(f"claim {i + 1}, {name}" for i, _, name in columns) + " |",
              "| --- " * (len(columns) + 1) + "|"]
    for r in runs:
        lines.append(f"| {r['seed']} | " + " | ".join(
            f"{r['claims'][i][name]['verdict']} "
            f"{ailrs.format_interval(r['claims'][i][name], signed=True)}"
            for i, _, name in columns) + " |")
    if len(runs) == 1:
        return "\n".join(lines)
    cells = []
    for i, (_, _, sign), name in columns:
        differences = [r["claims"][i][name]["mean"] for r in runs]
        mean, low, high = ailrs.interval(differences)
        cells.append("the same at every seed" if len(set(differences)) == 1 else   # BC's
                     f"{ailrs.verdict(low, high, sign)} "
                     f"{ailrs.format_interval(ailrs.figure_of(mean, low, high), signed=True)}")
    lines += [f"| {across} | " + " | ".join(cells) + " |", "",
              f"The rows \"{across}\": the seeds' means, their mean and its 95 % interval over "
              "the seeds; all seeds run on the same held-out episodes, so it is the training "
              "seed's spread, and a seed's own row has the episodes'."]
    return "\n".join(lines)


def curve_table(folders):
    """The learning curve of the runs in `folders` as a Markdown table: at each iteration where
    theta_t was evaluated, the seeds' mean agreement with its 95 % interval over the seeds, and
    the lowest and highest seed; then the final table's agreement (results.json, on its own
    held-out episodes) the same way, to set the curve's last point beside."""
    import csv

    import ailrs

    curves = []
    for folder in folders:
        with open(Path(folder) / "progress.csv", encoding="utf-8", newline="") as file:
            curves.append({int(row["iteration"]) + 1: float(row["eval_agreement"])
                           for row in csv.DictReader(file) if row["eval_agreement"]})
    finals = [read_results(folder)["policies"]["ailrs"]["agreement"]["mean"] for folder in folders]
    at = sorted(set.intersection(*(set(c) for c in curves)))
    with open(Path(folders[0]) / "progress.csv", encoding="utf-8", newline="") as file:
        episodes = {row["curve_episodes"] for row in csv.DictReader(file) if row["curve_episodes"]}
    cells = [[c[i] for c in curves] for i in at]
    lines = ["| iteration | " + " | ".join(map(str, at)) + " | final table |",
             "| --- " * (len(at) + 2) + "|",
             f"| mean of {len(folders)} seeds | " + " | ".join(
                 ailrs.format_interval(ailrs.figure_of(*ailrs.interval(v)))
                 for v in cells + [finals]) + " |",
             "| lowest – highest | " + " | ".join(f"{min(v):.2f}–{max(v):.2f}"
                                                  for v in cells + [finals]) + " |",
             "", f"θ_t's agreement on {', '.join(sorted(episodes))} held-out episodes a point "
             "(progress.csv's eval_agreement), and the final table's on its own; the interval is "
             "over the seeds."]
    return "\n".join(lines)


def _line_reader(stream):
    """A queue of a text stream's lines (without newline), filled by a daemon thread."""
    import queue
    import threading
    lines = queue.Queue()

    def pump():
        for line in stream:
            lines.put(line.rstrip("\n"))
    threading.Thread(target=pump, daemon=True).start()
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="decision steps a run")
    parser.add_argument("--quick", action="store_true", help="1000 steps a run")
    parser.add_argument("--sweep", choices=sorted(SWEEPS), help="compare AILRS settings (slow)")
    parser.add_argument("--dagger", action="store_true",
                        help="DAgger: what on-policy agreement the linear class can reach")
    parser.add_argument("--lidar", action="store_true",
                        help="microseconds a LIDAR scan, 16 and 360 rays: scan, scan_reference")
    parser.add_argument("--iters", type=int, default=200, help="iterations a --sweep run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1],
                        help="the training seeds of every --sweep setting")
    parser.add_argument("--processes", type=int, default=2, help="--sweep runs at once")
    parser.add_argument("--signals", type=int, metavar="TRIALS",
                        help="stop training at random moments, TRIALS times a mode: Ctrl-C, "
                             "SIGTERM to the process group, SIGKILL to a worker or to the "
                             "trainer (slow)")
    parser.add_argument("--signals-modes", nargs="+", choices=SIGNAL_MODES,
                        default=list(SIGNAL_MODES), help="which ways --signals measures")
    parser.add_argument("--signals-child", choices=SIGNAL_MODES, help=argparse.SUPPRESS)
    parser.add_argument("--pool", action="store_true",
                        help="ailrs.Workers against ProcessPoolExecutor: speed, and workers "
                             "left behind by a SIGKILLed trainer")
    parser.add_argument("--pool-child", choices=("ours", "stdlib"), help=argparse.SUPPRESS)
    parser.add_argument("--gymnasium", action="store_true",
                        help="ailrs/Highway-v0's vector env against SyncVectorEnv (needs gymnasium)")
    parser.add_argument("--curve-table", nargs="+", metavar="DIR",
                        help="the learning curve of these run folders: the seeds' mean agreement "
                             "with its 95 %% interval at each point, and the final table's")
    parser.add_argument("--seeds-table", nargs="+", metavar="DIR",
                        help="the six-seed table from these run folders' results.json: per seed "
                             "and across seeds, with 95 %% intervals and the claims' verdicts")
    args = parser.parse_args(argv)
    if args.curve_table:
        try:
            print(curve_table(args.curve_table))
        except (OSError, KeyError, ValueError) as error:
            parser.exit(2, f"tests/bench.py: {error}\n")
        return 0
    if args.seeds_table:
        try:
            print(seeds_table(args.seeds_table))
        except ValueError as error:
            parser.exit(2, f"tests/bench.py: {error}\n")
        return 0
    if args.signals_child:
        _signals_child(args.signals_child)
    if args.pool_child:
        _pool_child(args.pool_child)
    if args.pool:
        pool_comparison()
        return 0
    if args.signals is not None:
        if args.signals < 1:
            parser.exit(2, "tests/bench.py: --signals must be >= 1\n")
        for mode in args.signals_modes:
            signals(args.signals, mode)
        return 0
    if args.dagger:
        dagger()
        return 0
    if args.lidar:
        lidar_timings()
        return 0
    if args.gymnasium:
        gymnasium_speeds(1000 if args.quick else args.steps)
        return 0
    if args.sweep:
        if args.iters < 1 or min(args.seeds) < 0 or args.processes < 1:
            parser.exit(2, "tests/bench.py: --iters and --processes must be >= 1, --seeds >= 0\n")
        sweep(args.sweep, args.iters, args.seeds, every=max(args.iters // 4, 1), episodes=20,
              processes=args.processes)
        return 0
    steps = 1000 if args.quick else args.steps
    if steps < 1:
        parser.exit(2, "tests/bench.py: --steps must be >= 1\n")
    d = DEFAULTS
    rows = [(f"defaults ({d['lanes']} lanes, {d['vehicles']} vehicles, "
             f"{d['physics_hz']}/{d['decision_hz']} Hz, {d['n_rays']} rays)", {}),
            ("paper's LIDAR (defaults with 360 rays)", dict(n_rays=360)),
            ("highway-v0 settings (4 lanes, 50 vehicles, 15/1 Hz, 16 rays)", HIGHWAY_V0)]
    rows.insert(1, ("the experiment's highway (defaults with 16 rays)", dict(n_rays=16)))
    print(f"decision steps per second, one process; {'one env':>9s} {'batch of 32':>12s}")
    for name, config in rows:
        single = steps_per_second(config, steps)
        batched = batch_steps_per_second(config, 4 * steps)
        extra = f"  ({batched / single:.1f}x)"
        if config is HIGHWAY_V0:
            extra += (f"  ({single / HIGHWAY_V0_STEPS_PER_SECOND:.0f}x and "
                      f"{batched / HIGHWAY_V0_STEPS_PER_SECOND:.0f}x highway-v0's 5.3)")
        print(f"{name:64s} {single:9.0f} {batched:12.0f}{extra}")
    one_by_one = training_seconds_per_iteration(OneByOne)
    batched = training_seconds_per_iteration(Highway)
    import ailrs
    n = ailrs.Config().n_directions
    print(f"\nthe training loop, one process, N = {n} ({2 * n} rollouts an iteration), seconds an "
          f"iteration:\n  one by one {one_by_one:.3f}   batched {batched:.3f}   "
          f"({one_by_one / batched:.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
