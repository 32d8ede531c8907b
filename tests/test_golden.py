"""Golden numbers: a short run's theta, mu, Sigma (and the highway's own trajectories), pinned.

These tests guard refactors: moving code must change no number. The pinned values live in
`tests/golden.json`, written once by the code as it stood before a refactor, with

    python tests/test_golden.py --write

Rewrite them only for a change that is *meant* to change numbers, and say so in the commit.
Floats are stored with repr(), which round-trips float64 exactly, so the comparison is exact.
"""

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import ailrs  # noqa: E402
from toy_env import ToyEnv, expert_demos  # noqa: E402

GOLDEN = Path(__file__).resolve().parent / "golden.json"

# A highway small enough to train on in a second or two.
SMALL_HIGHWAY = dict(n_rays=8, vehicles=6, episode_seconds=6.0)


def toy_run():
    """theta, mu, Sigma and the discriminator after 6 iterations on the toy env."""
    states = []
    policy, _ = ailrs.train(ToyEnv(max_mistakes=4), expert_demos(n_episodes=10), iters=6,
                            n_directions=5, top_k=3, seed=11,
                            callback=lambda state, record: states.append(state))
    disc = states[-1].disc
    return {"theta": policy.theta, "mu": policy.mu, "sigma": policy.sigma,
            "disc_weights": disc.weights, "disc_bias": disc.bias}


def highway_run():
    """theta, mu, Sigma after 3 iterations on a small highway, and BC's theta on the same
    demonstrations."""
    import functools

    from expert import Expert, record
    from highway import Highway

    env = Highway(**SMALL_HIGHWAY)
    demos = record(env, Expert.for_env(env), 3, ailrs.DEMO_SEED_BASE)
    policy, _ = ailrs.train(functools.partial(Highway, **SMALL_HIGHWAY), demos, iters=3,
                            n_directions=4, top_k=2, seed=3)
    bc_theta, _, _ = ailrs.fit_bc(demos.observations, demos.actions, 5, steps=50)
    return {"theta": policy.theta, "mu": policy.mu, "sigma": policy.sigma,
            "demo_actions": demos.actions.astype(np.float64), "bc_theta": bc_theta}


def highway_trajectories():
    """SHA-256 of the observations and rewards of 6 episodes of random actions, per seed."""
    from highway import Highway

    env = Highway(n_rays=16)
    digests = {}
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        obs, _ = env.reset(seed=seed)
        h = hashlib.sha256(obs.tobytes())
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(int(rng.integers(5)))
            h.update(obs.tobytes())
            h.update(np.float64(reward).tobytes())
            done = terminated or truncated
        h.update(json.dumps({k: info[k] for k in sorted(info)}, sort_keys=True).encode())
        digests[str(seed)] = h.hexdigest()
    return digests


def _as_lists(arrays):
    return {k: np.asarray(v, dtype=np.float64).tolist() for k, v in arrays.items()}


def compute():
    return {"toy": _as_lists(toy_run()), "highway": _as_lists(highway_run()),
            "highway_trajectories": highway_trajectories()}


def _golden():
    return json.loads(GOLDEN.read_text())


def _assert_exact(name, got, pinned):
    for key, value in pinned.items():
        np.testing.assert_array_equal(np.asarray(got[key], dtype=np.float64),
                                      np.asarray(value, dtype=np.float64),
                                      err_msg=f"{name}: {key} moved from its pinned value")


def test_toy_run_is_pinned():
    _assert_exact("toy run", toy_run(), _golden()["toy"])


def test_highway_run_is_pinned():
    _assert_exact("highway run", highway_run(), _golden()["highway"])


def test_highway_trajectories_are_pinned():
    assert highway_trajectories() == _golden()["highway_trajectories"]


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: python tests/test_golden.py --write   (rewrites tests/golden.json)")
    GOLDEN.write_text(json.dumps(compute(), indent=1) + "\n")
    print(f"wrote {GOLDEN}")
