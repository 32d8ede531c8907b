"""Speed benchmarks: prints figures, asserts nothing.

    python bench.py            # highway decision steps per second, one core
    python bench.py --quick    # shorter runs

Each figure is the best of three runs of ``--steps`` decision steps with uniformly random
actions (episodes are reset as they end), in this one process.
"""

import argparse
import time

import numpy as np

from highway import DEFAULTS, Highway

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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="decision steps a run")
    parser.add_argument("--quick", action="store_true", help="1000 steps a run")
    args = parser.parse_args(argv)
    steps = 1000 if args.quick else args.steps
    if steps < 1:
        parser.exit(2, "bench.py: --steps must be >= 1\n")
    d = DEFAULTS
    rows = [(f"defaults ({d['lanes']} lanes, {d['vehicles']} vehicles, "
             f"{d['physics_hz']}/{d['decision_hz']} Hz, {d['n_rays']} rays)", {}),
            ("paper's LIDAR (defaults with 360 rays)", dict(n_rays=360)),
            ("highway-v0 settings (4 lanes, 50 vehicles, 15/1 Hz, 16 rays)", HIGHWAY_V0)]
    print(f"{'setting':64s} {'steps/s':>9s}")
    for name, config in rows:
        sps = steps_per_second(config, steps)
        extra = ""
        if config is HIGHWAY_V0:
            extra = f"  ({sps / HIGHWAY_V0_STEPS_PER_SECOND:.0f}x highway-v0's 5.3)"
        print(f"{name:64s} {sps:9.0f}{extra}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
