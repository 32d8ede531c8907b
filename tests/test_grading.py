"""The hidden checks: tests whose bodies hold a complete answer to an exercise (a plain
re-implementation used as the reference). Instructor only, as nbgrader's hidden tests: a
student's copy never has this file; `python tests/exercises.py check ID --repo DIR` runs it from
the reference tree against the copy's modules.

One rule for every check: the verdict comes from the graded function's return values compared
with the reference's on inputs drawn here when the check runs (a fresh seed each time, sizes,
offsets, radii and scenes the visible tests do not use; AILRS_GRADING_SEED=S repeats a failing
run's seed), by `assert_matches`: the same shape, the same kind of number, finite wherever the
reference is, and within TOLERANCE of the reference's largest magnitude, the sheet's tolerance.
That admits honest rounding (float32 sums of a float64 reference are within 2e-6) and no wrong
formula the proof of the checks tries (tests/test_exercises.py)."""

import math
import os
import zlib

import numpy as np
import pymunk

import ailrs
import exercises
import highway
from lidar import Lidar
from test_bc import batch_oracle
from toy_env import ToyEnv, expert_demos

TOLERANCE = 1e-5   # of the reference's largest magnitude (EXERCISES.md says so)


def fresh_rng(check):
    """(a generator, its seed): a new seed each run unless AILRS_GRADING_SEED gives one."""
    seed = int(os.environ.get("AILRS_GRADING_SEED") or np.random.SeedSequence().entropy % 2**63)
    return np.random.default_rng([seed, zlib.crc32(check.encode())]), seed


def assert_matches(got, want, what, atol=0.0):
    """The graded value `got` (an array, a number, or a list of them) is the reference's `want`:
    same shape, same kind of number (integers for integers, floats for floats), finite wherever
    `want` is, and within TOLERANCE of want's largest magnitude, plus `atol` where the reference
    has an error of its own (a central difference's rounding); integers and booleans: equal."""
    want, got = np.asarray(want), np.asarray(got)
    assert got.shape == want.shape, f"{what}: shape {got.shape}, the reference's is {want.shape}"
    kinds = {"f": "f", "i": "iu", "u": "iu", "b": "b"}[want.dtype.kind]
    assert got.dtype.kind in kinds, f"{what}: {got.dtype} numbers, not {want.dtype}'s kind"
    if want.dtype.kind != "f":
        assert np.array_equal(got, want), f"{what}: {got}, the reference's is {want}"
        return
    finite = np.isfinite(want)
    assert np.isfinite(got[finite]).all(), f"{what}: not finite where the reference is"
    scale = max(float(np.max(np.abs(want[finite]), initial=0.0)), 1e-12)
    error = float(np.max(np.abs(got[finite] - want[finite]), initial=0.0))
    assert error <= TOLERANCE * scale + atol, \
        f"{what}: off by {error:.3g}, {error / scale:.3g} of the reference's scale {scale:.3g}"


# ---------------------------------------------------------------------------- running-stat ---

def test_running_stat_against_np_var_on_fresh_data_far_from_zero():
    # Data pushed in pieces, far from 0 relative to its spread (where a sum of squares loses
    # every digit), against np.mean and np.var of all of it.
    rng, seed = fresh_rng("running-stat")
    for case in range(16):
        n = int(rng.integers(1, 8))
        scale = 10.0 ** rng.uniform(-3, 3, n)
        offset = scale * 10.0 ** rng.uniform(5.5, 8, n) * rng.choice([-1.0, 1.0], n)
        pieces = [offset + scale * rng.normal(size=(int(rng.integers(1, 30)), n))
                  for _ in range(int(rng.integers(1, 6)))]
        stat = ailrs.RunningStat(n)
        for piece in pieces:
            stat.push_batch(piece.copy())
        data = np.concatenate(pieces)
        what = f"seed {seed}, case {case}"
        assert_matches(stat.count, len(data), f"{what}: count")
        assert_matches(stat.mean, data.mean(axis=0), f"{what}: mean")
        assert_matches(stat.var, data.var(axis=0), f"{what}: variance (M2 / count)")


# ------------------------------------------------------------------------------ lidar-scan ---

def scan_by_nearest(space, n_rays, max_range, radius, position, heading, exclude):
    """The LIDAR written out: ray k from `position` at heading + 2 pi k / n_rays, out to
    max_range, reading the nearest hit of all that pymunk's segment_query finds."""
    ray_filter = pymunk.ShapeFilter(mask=pymunk.ShapeFilter.ALL_MASKS() ^ exclude)
    out = []
    for k in range(n_rays):
        angle = heading + 2.0 * math.pi * k / n_rays
        end = (position[0] + max_range * math.cos(angle),
               position[1] + max_range * math.sin(angle))
        alphas = [hit.alpha for hit in space.segment_query(position, end, radius, ray_filter)]
        out.append(min(alphas, default=1.0) * max_range)
    return np.array(out)


def test_lidar_scan_in_fresh_highway_scenes_where_the_first_hit_is_not_the_nearest():
    # The real highway's space (made by `exercises.scene`, the same in the sandbox), lidars of
    # fresh sizes, ranges and radii, from the ego at a fresh heading; the scenes have rays whose
    # first hit in segment_query's list is not the nearest (the rails come first): five scenes,
    # and more (up to 20) until three rays tell the two apart.
    rng, seed = fresh_rng("lidar-scan")
    first_not_nearest = 0
    for case in range(20):
        if case >= 5 and first_not_nearest >= 3:
            break
        config = {"lanes": int(rng.integers(2, 6)), "vehicles": int(rng.integers(6, 25))}
        env, space = exercises.scene(config, int(rng.integers(2**31)),
                                     rng.integers(0, 5, int(rng.integers(0, 25))))
        n_rays, max_range = int(rng.integers(5, 70)), float(rng.uniform(20.0, 90.0))
        radius = float(rng.uniform(0.0, 0.6))
        position = (float(env.x[0]), float(env.y[0]))
        heading = float(env.heading[0] + rng.uniform(-0.5, 0.5))
        want = scan_by_nearest(space, n_rays, max_range, radius, position, heading,
                               highway.CAT_EGO)
        got = Lidar(n_rays, max_range, radius).scan_reference(space, position, heading,
                                                              exclude=highway.CAT_EGO)
        assert_matches(got, want, f"seed {seed}, scene {case}: readings")
        ray_filter = pymunk.ShapeFilter(mask=pymunk.ShapeFilter.ALL_MASKS() ^ highway.CAT_EGO)
        for k in range(n_rays):
            angle = heading + 2.0 * math.pi * k / n_rays
            end = (position[0] + max_range * math.cos(angle),
                   position[1] + max_range * math.sin(angle))
            hits = space.segment_query(position, end, radius, ray_filter)
            first_not_nearest += bool(hits) and hits[0].alpha > min(h.alpha for h in hits)
    assert first_not_nearest >= 3, f"seed {seed}: too few rays tell the first hit from the nearest"


# ------------------------------------------------------------------------------ ars-update ---

def ars_update_by_loops(theta, deltas, r_plus, r_minus, step_size, top_k):
    """Algorithm 1's update written as plainly as possible, for comparison."""
    order = sorted(range(len(r_plus)), key=lambda i: (-max(r_plus[i], r_minus[i]), i))[:top_k]
    kept = [r_plus[i] for i in order] + [r_minus[i] for i in order]
    mean = sum(kept) / len(kept)
    sigma_r = math.sqrt(sum((r - mean) ** 2 for r in kept) / len(kept))
    if sigma_r == 0:
        return np.array(theta, dtype=float)
    new = np.array(theta, dtype=float)
    for i in order:
        new = new + step_size / (len(r_plus) * sigma_r) * (r_plus[i] - r_minus[i]) * deltas[i]
    return new


def fresh_returns(rng, n):
    """r+ and r- (n,): normal, or with ties between directions, or whole numbers (as the oracle
    reward gives: many ties)."""
    r_plus, r_minus = rng.normal(size=n) * 10.0 ** rng.uniform(-2, 2), rng.normal(size=n)
    if rng.random() < 0.3:
        r_plus[: n // 2] = r_minus[: n // 2] = 1.0
    if rng.random() < 0.3:
        r_plus, r_minus = rng.integers(0, 3, n).astype(float), rng.integers(0, 3, n) * 1.0
    return r_plus, r_minus


def test_ars_update_against_a_plain_loop_reference():
    rng, seed = fresh_rng("ars-update")
    for case in range(60):
        n = int(rng.integers(1, 40))
        k = int(rng.integers(1, n + 1))
        shape = (int(rng.integers(1, 6)), int(rng.integers(1, 9)))
        theta = rng.normal(size=shape) * 10.0 ** rng.uniform(-2, 1)
        deltas = rng.normal(size=(n,) + shape)
        r_plus, r_minus = fresh_returns(rng, n)
        step_size = float(10.0 ** rng.uniform(-3, 0))
        got = ailrs.ars_update(theta, deltas, r_plus, r_minus, step_size=step_size, top_k=k)
        want = ars_update_by_loops(theta, deltas, r_plus, r_minus, step_size, k)
        assert_matches(got, want, f"seed {seed}, case {case}: theta")


def test_top_directions_against_a_plain_sort():
    rng, seed = fresh_rng("top-directions")
    for case in range(60):
        n = int(rng.integers(1, 80))
        k = int(rng.integers(1, n + 1))
        r_plus, r_minus = rng.integers(0, 5, n).astype(float), rng.integers(0, 5, n) * 1.0
        want = sorted(range(n), key=lambda i: (-max(r_plus[i], r_minus[i]), i))[:k]
        got = ailrs.top_directions(r_plus, r_minus, k)
        assert_matches(got, np.array(want, dtype=np.int64), f"seed {seed}, case {case}: indices")


def test_sigma_of_kept_against_the_formula():
    rng, seed = fresh_rng("sigma-of-kept")
    for case in range(60):
        n = int(rng.integers(1, 40))
        r_plus, r_minus = fresh_returns(rng, n)
        keep = rng.permutation(n)[: int(rng.integers(1, n + 1))]
        kept = [r_plus[i] for i in keep] + [r_minus[i] for i in keep]
        mean = sum(kept) / len(kept)
        want = np.float64(math.sqrt(sum((r - mean) ** 2 for r in kept) / len(kept)))
        got = ailrs.sigma_of_kept(r_plus, r_minus, keep)
        assert_matches(got, want, f"seed {seed}, case {case}: sigma_R")


# ------------------------------------------------------------------------ ls-discriminator ---

def sigmoid(z):
    return 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))


def least_squares_by_hand(z_exp, z_pol):
    """L_LS = 1/2 mean_expert[(D - 1)^2] + 1/2 mean_policy[D^2], D = 1 / (1 + exp(-z)), one
    pair at a time."""
    return (0.5 * sum((sigmoid(z) - 1.0) ** 2 for z in z_exp) / len(z_exp)
            + 0.5 * sum(sigmoid(z) ** 2 for z in z_pol) / len(z_pol))


FD_ERROR = 1e-9   # a central difference's own rounding: about 1e-16 |L| / h, |L| < 10


def central_difference(f, x, h=1e-6):
    """df/dx of a function of an array, entry by entry, by central differences (within
    FD_ERROR of the derivative)."""
    out = np.zeros_like(x)
    for j in np.ndindex(x.shape):
        up, down = x.copy(), x.copy()
        up[j] += h
        down[j] -= h
        out[j] = (f(up) - f(down)) / (2 * h)
    return out


def test_least_squares_loss_against_a_plain_reference():
    # The loss against the paper's formula written out, and each logit's derivative against
    # central differences of that formula (not of the graded loss: a wrong loss with its own
    # right derivative must fail too), on logits of fresh sizes and scales.
    rng, seed = fresh_rng("least-squares-loss")
    for case in range(30):
        z_exp = rng.normal(scale=3.0, size=int(rng.integers(1, 9)))
        z_pol = rng.normal(scale=3.0, size=int(rng.integers(1, 9)))
        loss, g_exp, g_pol = ailrs.least_squares_loss(z_exp.copy(), z_pol.copy())
        what = f"seed {seed}, case {case}"
        assert_matches(loss, least_squares_by_hand(z_exp, z_pol), f"{what}: loss")
        assert_matches(g_exp, central_difference(lambda z: least_squares_by_hand(z, z_pol), z_exp),
                       f"{what}: dL/dz of the expert's logits", FD_ERROR)
        assert_matches(g_pol, central_difference(lambda z: least_squares_by_hand(z_exp, z), z_pol),
                       f"{what}: dL/dz of the policy's logits", FD_ERROR)


def test_discriminator_loss_and_gradient_with_the_penalty_on_the_weights_alone():
    # D's whole loss written out: L_LS of the logits w_a . s + c_a, plus l2/2 ||w||^2 (the bias
    # unpenalised), and its gradient in w and c by central differences of that.
    rng, seed = fresh_rng("discriminator")
    for case in range(8):
        p, n = int(rng.integers(2, 6)), int(rng.integers(1, 7))
        sides = [(rng.normal(size=(m, n)), rng.integers(0, p, m))
                 for m in (int(rng.integers(1, 12)), int(rng.integers(1, 12)))]
        l2 = float(rng.uniform(0.05, 1.0))
        weights, bias = rng.normal(size=(p, n)), rng.normal(size=p)

        def loss_of(w, c):
            z_exp, z_pol = ([float(w[a] @ s + c[a]) for s, a in zip(states, actions)]
                            for states, actions in sides)
            return least_squares_by_hand(z_exp, z_pol) + 0.5 * l2 * float(np.sum(w ** 2))
        disc = ailrs.Discriminator(p, n, l2=l2)
        disc.weights, disc.bias = weights.copy(), bias.copy()
        loss, grad_w, grad_c = disc._loss_and_grad(*sides[0], *sides[1])
        what = f"seed {seed}, case {case}"
        assert_matches(loss, loss_of(weights, bias), f"{what}: loss")
        assert_matches(grad_w, central_difference(lambda w: loss_of(w, bias), weights),
                       f"{what}: dL/dw", FD_ERROR)
        assert_matches(grad_c, central_difference(lambda c: loss_of(weights, c), bias),
                       f"{what}: dL/dc", FD_ERROR)


# ---------------------------------------------------------------------------------- dagger ---

def dagger_by_hand(env, demos, rounds, episodes, bc_steps, seed_base):
    """DAgger written out plainly: fit, run, label with the expert, aggregate. Returns each
    round's theta and the number of pairs it was fitted on."""
    states, actions = np.asarray(demos[0], dtype=float), np.asarray(demos[1])
    thetas, fitted_on = [], []
    for r in range(rounds):
        fitted_on.append(len(actions))
        policy = ailrs.LinearPolicy(*ailrs.fit_bc(states, actions, 3, steps=bc_steps))
        thetas.append(policy.theta)
        for i in range(episodes):
            visited = ailrs.rollout(env, policy, seed=seed_base + r * episodes + i).observations
            states = np.concatenate([states, visited])
            actions = np.concatenate([actions, batch_oracle(visited)])
    return thetas, fitted_on


def test_dagger_against_a_plain_reference():
    # The order of the pairs is free: BC's fit sums over them, so another order moves theta by
    # rounding alone (1e-15), far inside the tolerance; a wrong pair moves it by 1e-3 or more.
    rng, seed = fresh_rng("dagger")
    for case in range(2):
        demos = expert_demos(n_episodes=int(rng.integers(1, 4)), seed=int(rng.integers(10**6)))
        mistakes, rounds = int(rng.integers(2, 5)), int(rng.integers(1, 4))
        episodes, bc_steps = int(rng.integers(1, 4)), int(rng.integers(10, 40))
        seed_base = int(rng.integers(10**6))
        policies, pairs = ailrs.dagger(ToyEnv(max_mistakes=mistakes), batch_oracle, demos,
                                       rounds=rounds, episodes=episodes, bc_steps=bc_steps,
                                       seed_base=seed_base)
        want, fitted_on = dagger_by_hand(ToyEnv(max_mistakes=mistakes), demos, rounds, episodes,
                                         bc_steps, seed_base)
        what = f"seed {seed}, case {case}"
        assert len(policies) == rounds and list(pairs) == fitted_on, f"{what}: pairs {pairs}"
        for r, (policy, theta) in enumerate(zip(policies, want)):
            assert_matches(policy.theta, theta, f"{what}: round {r}'s theta")
