"""LIDAR against analytic ray–box geometry."""

import math

import numpy as np
import pymunk
import pytest

from highway import CAT_EGO, Highway
from lidar import Lidar


@pytest.fixture(params=["scan", "scan_public_route", "scan_reference"])
def scan(request):
    """Each analytic test runs on three scans: the fast one (chipmunk's C call, made directly),
    the same scan where pymunk lacks that call (its public Space.segment_query_first), and
    `scan_reference` (the same public method, written plainly: the lidar-scan exercise)."""
    def run(lidar, *args, **kwargs):
        if request.param == "scan_public_route":
            lidar._chipmunk = None
            return lidar.scan(*args, **kwargs)
        return getattr(lidar, request.param)(*args, **kwargs)
    return run


def box_space(center, size, angle=0.0, category=0b10):
    """A space holding one kinematic box, its bounding box up to date."""
    space = pymunk.Space()
    body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    body.position = center
    body.angle = angle
    shape = pymunk.Poly.create_box(body, size)
    shape.filter = pymunk.ShapeFilter(categories=category)
    space.add(body, shape)
    space.reindex_shapes_for_body(body)
    return space, body


def test_ray_straight_at_a_box_face(scan):
    # Box 4 m long (x) and 10 m wide (y) centred at (10, 0): its near face is the line x = 8.
    space, _ = box_space((10.0, 0.0), (4.0, 10.0))
    lidar = Lidar(n_rays=8, max_range=50.0)
    d = scan(lidar, space, (0.0, 0.0), heading=0.0)
    assert d[0] == pytest.approx(8.0, abs=1e-9)


@pytest.mark.parametrize("heading", [0.1, 0.3, -0.45])
def test_oblique_ray_hits_face_at_distance_over_cos(heading, scan):
    # A ray at angle h from the x axis meets the plane x = 8 after 8 / cos(h) metres, as long
    # as it meets it within the face (|8 tan h| < 5).
    space, _ = box_space((10.0, 0.0), (4.0, 10.0))
    lidar = Lidar(n_rays=4, max_range=50.0)
    d = scan(lidar, space, (0.0, 0.0), heading=heading)
    assert d[0] == pytest.approx(8.0 / math.cos(heading), rel=1e-9)


def test_ray_k_points_at_heading_plus_2pi_k_over_n(scan):
    # Box above the sensor (at +y): with heading 0 only ray n/4 (90 degrees) hits it, with
    # heading π/2 only ray 0 does.
    space, _ = box_space((0.0, 20.0), (2.0, 2.0))
    lidar = Lidar(n_rays=16, max_range=50.0)
    d0 = scan(lidar, space, (0.0, 0.0), heading=0.0)
    assert d0[4] == pytest.approx(19.0)
    assert np.count_nonzero(d0 < 50.0) == 1
    d1 = scan(lidar, space, (0.0, 0.0), heading=math.pi / 2)
    assert d1[0] == pytest.approx(19.0)
    assert np.count_nonzero(d1 < 50.0) == 1


def test_miss_reads_max_range(scan):
    space, _ = box_space((10.0, 0.0), (4.0, 2.0))
    lidar = Lidar(n_rays=8, max_range=7.5)  # the box is out of range
    d = scan(lidar, space, (0.0, 0.0), heading=0.0)
    assert np.all(d == 7.5)


def test_the_carrying_car_is_never_seen(scan):
    space, _ = box_space((10.0, 0.0), (4.0, 10.0))
    ego = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    ego_shape = pymunk.Poly.create_box(ego, (5.0, 2.0))
    ego_shape.filter = pymunk.ShapeFilter(categories=0b1)
    space.add(ego, ego_shape)
    space.reindex_shapes_for_body(ego)
    lidar = Lidar(n_rays=36, max_range=50.0)
    seen = scan(lidar, space, (0.0, 0.0), 0.0, exclude=0b1)
    blind = scan(lidar, space, (0.0, 0.0), 0.0, exclude=0)
    assert seen[0] == pytest.approx(8.0)
    assert np.all(blind == 0.0)  # without the filter every ray starts inside the ego's box
    assert np.count_nonzero(seen < 50.0) < 36


def test_a_thick_ray_hits_what_a_thin_one_misses(scan):
    # A ray of radius r is a disc swept along it: it stops r short of a face, and it touches a
    # corner that a thin ray passes 0.3 m beside, at 8 - sqrt(r^2 - 0.3^2).
    face, _ = box_space((10.0, 0.0), (4.0, 10.0))        # near face x = 8
    beside, _ = box_space((10.0, 5.3), (4.0, 10.0))      # lower edge y = 0.3, from x = 8
    thin, thick = Lidar(n_rays=4, max_range=50.0), Lidar(n_rays=4, max_range=50.0, radius=0.5)
    assert scan(thick, face, (0.0, 0.0), 0.0)[0] == pytest.approx(7.5, abs=1e-9)
    assert scan(thin, beside, (0.0, 0.0), 0.0)[0] == 50.0
    assert scan(thick, beside, (0.0, 0.0), 0.0)[0] == pytest.approx(8.0 - 0.4, abs=1e-9)


def test_scan_reference_makes_one_public_query_a_ray():
    # The lidar-scan exercise is about pymunk's public API: one query a ray through the Space's
    # own methods (segment_query_first, or segment_query and the nearest hit), from the sensor
    # to ray_ends()[k], with the lidar's radius and the filter that leaves the excluded
    # category out. (`scan` makes the same queries as C calls, which this does not count.)
    space, _ = box_space((10.0, 0.0), (4.0, 10.0))
    calls = []

    def counted(method):
        def query(start, end, radius, shape_filter):
            calls.append((tuple(start), tuple(end), radius, shape_filter))
            return method(start, end, radius, shape_filter)
        return query

    space.segment_query_first = counted(space.segment_query_first)
    space.segment_query = counted(space.segment_query)
    lidar = Lidar(n_rays=6, max_range=30.0, radius=0.25)
    position, heading, exclude = (1.5, -2.0), 0.3, 0b100
    got = lidar.scan_reference(space, position, heading, exclude=exclude)
    assert isinstance(got, np.ndarray) and got.dtype == np.float64 and got.shape == (6,)
    assert len(calls) == 6, f"{len(calls)} public queries for 6 rays"
    np.testing.assert_allclose([c[0] for c in calls], [position] * 6, atol=1e-12)
    np.testing.assert_allclose([c[1] for c in calls], lidar.ray_ends(position, heading),
                               atol=1e-9)
    assert all(c[2] == 0.25 for c in calls)
    for _, _, _, shape_filter in calls:
        assert shape_filter.mask & exclude == 0
        assert shape_filter.mask | exclude == pymunk.ShapeFilter.ALL_MASKS()
    np.testing.assert_allclose(got, lidar.scan(space, position, heading, exclude=exclude),
                               rtol=0, atol=1e-9)


def test_teleported_body_needs_reindex(scan):
    space, body = box_space((10.0, 0.0), (2.0, 2.0))
    lidar = Lidar(n_rays=4, max_range=50.0)
    body.position = (0.0, 20.0)  # teleport: the cached bounding box is still at (10, 0)
    stale = scan(lidar, space, (0.0, 0.0), 0.0)
    fresh = scan(lidar, space, (0.0, 0.0), 0.0, moved=[body])
    assert stale[1] == 50.0  # pymunk does not see it at its new place yet
    assert fresh[1] == pytest.approx(19.0)
    assert fresh[0] == 50.0


def test_fast_scan_equals_public_pymunk_api():
    env = Highway(vehicles=30)
    for seed in range(5):
        env.reset(seed=seed)
        for heading in (0.0, 0.05, -0.07):
            pos = (env.x[0], env.y[0])
            fast = env.lidar.scan(env.space, pos, heading, exclude=CAT_EGO)
            ref = env.lidar.scan_reference(env.space, pos, heading, exclude=CAT_EGO)
            np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9)


def slab_distance(start, direction, low, high, max_range):
    """Where a ray first meets an axis-aligned box [low, high] (the slab method), or max_range."""
    t_near, t_far = -np.inf, np.inf
    for axis in range(2):
        if abs(direction[axis]) < 1e-12:
            if not low[axis] <= start[axis] <= high[axis]:
                return max_range
            continue
        t1 = (low[axis] - start[axis]) / direction[axis]
        t2 = (high[axis] - start[axis]) / direction[axis]
        t_near, t_far = max(t_near, min(t1, t2)), min(t_far, max(t1, t2))
    return t_near if 0.0 <= t_near <= t_far and t_near <= max_range else max_range


def test_random_boxes_against_the_slab_method(scan):
    rng = np.random.default_rng(7)
    lidar = Lidar(n_rays=24, max_range=40.0)
    hits = 0
    for _ in range(40):
        center = rng.uniform(-25, 25, 2)
        size = rng.uniform(2.0, 12.0, 2)
        if np.all(np.abs(center) < size / 2 + 0.5):
            continue                                   # the sensor would sit inside the box
        space, _ = box_space(tuple(center), tuple(size))
        heading = rng.uniform(-np.pi, np.pi)
        got = scan(lidar, space, (0.0, 0.0), heading)
        for k, angle in enumerate(heading + lidar.angles):
            want = slab_distance((0.0, 0.0), (np.cos(angle), np.sin(angle)),
                                 center - size / 2, center + size / 2, 40.0)
            assert got[k] == pytest.approx(want, abs=1e-6), (k, got[k], want)
        hits += np.count_nonzero(got < 40.0)
    assert hits >= 40


@pytest.mark.parametrize("lane", [0, 2, 4])
def test_guard_rails_at_known_lateral_distance(lane):
    env = Highway(vehicles=0, n_rays=8, lanes=5, lane_width=3.75)
    obs, _ = env.reset(seed=0, options={"ego_lane": lane})
    r = env.lidar.max_range
    y = (lane + 0.5) * 3.75
    assert obs[2] * r == pytest.approx(5 * 3.75 - y, abs=1e-4)  # ray 2 of 8 looks left
    assert obs[6] * r == pytest.approx(y, abs=1e-4)             # ray 6 of 8 looks right
    assert obs[0] == 1.0 and obs[4] == 1.0                      # ahead and behind: open road


def test_360_rays_work():
    env = Highway(n_rays=360)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (366,)
    obs, *_ = env.step(0)
    assert np.all((obs >= 0) & (obs <= 1))
