"""A 2-D LIDAR made of pymunk segment queries.

The paper's supervisor sees the road through a LIDAR: a fan of rays around the car, each
reporting the distance to the first thing it hits. Here one ray is one
``pymunk.Space.segment_query_first`` from the sensor's position out to ``max_range``:

    ray k points at  heading + 2πk / n_rays      (k = 0 straight ahead, counter-clockwise)
    reading k     =  distance to the first shape hit, or max_range if the ray hits nothing

So with ``n_rays`` divisible by 4, ray ``n_rays // 4`` looks left, ``n_rays // 2`` behind and
``3 * n_rays // 4`` right. The paper's simulator uses 360 rays (one a degree) up to about 80 m;
that works here too but costs about 1 ms a scan (pymunk has no batched ray query), so the
highway's default uses fewer rays.

Three pymunk facts matter for a correct scan:

* The sensor must not see its own car. Give the car's shape a ``ShapeFilter`` category and pass
  that category as ``exclude``: the rays then use a filter whose mask leaves it out.
* Speed: ``Space.segment_query_first`` wraps the C call ``cpSpaceSegmentQueryFirst`` and
  builds a Python result object each time, which costs four times the query itself. ``scan``
  makes the same C call directly with one reused result struct (about 0.7 µs a ray instead of
  3), through pymunk's private cffi module: the one place this project reaches past pymunk's
  public API (see `chipmunk_segment_query` at the end). ``scan_reference`` does the same scan
  through the public method; where pymunk lacks the C call, ``scan`` uses it, and the tests
  check the two agree.
* pymunk caches each shape's bounding box and refreshes it only in ``Space.step`` or
  ``Space.reindex_shapes_for_body``. A body teleported by setting ``body.position`` is, until
  then, invisible to segment queries at its new place (and still "seen" at its old one). Pass
  such bodies as ``moved=`` and they are reindexed before the scan.
"""

import math

import numpy as np
import pymunk


class Lidar:
    """A fan of ``n_rays`` evenly spaced rays of length ``max_range`` (metres).

    Args:
        n_rays: number of rays, >= 1. Ray k points at ``heading + 2πk / n_rays``.
        max_range: ray length in metres, > 0. A ray that hits nothing reads ``max_range``.
        radius: thickness of each ray (pymunk's segment-query radius), >= 0. 0 is a thin ray.

    Assumes valid input: the highway checks n_rays and the range (its CONFIG_RANGES) before it
    builds one.
    """

    def __init__(self, n_rays, max_range, radius=0.0):
        self.n_rays, self.max_range, self.radius = int(n_rays), float(max_range), float(radius)
        # Ray directions relative to the heading, computed once: angle_k = 2πk / n_rays.
        self.angles = 2.0 * np.pi * np.arange(self.n_rays) / self.n_rays
        self._fan = self.max_range * np.stack([np.cos(self.angles), np.sin(self.angles)], axis=1)
        # chipmunk's query and one result struct reused by every ray, or None: the public route.
        self._chipmunk = chipmunk_segment_query()

    def ray_ends(self, position, heading):
        """End points (n_rays, 2) of the rays from ``position`` for a car facing ``heading``."""
        # Rotate the precomputed heading-0 fan by `heading` (cheaper than n_rays cos/sin).
        c, s = math.cos(heading), math.sin(heading)
        ends = self._fan @ np.array([[c, s], [-s, c]])
        ends += position
        return ends

    def scan(self, space, position, heading, exclude=0, moved=()):
        """Distances (metres, float64 array of shape ``(n_rays,)``) from ``position``.

        Args:
            space: the ``pymunk.Space`` to look into.
            position: (x, y) of the sensor.
            heading: direction the car faces, in radians (0 = +x).
            exclude: ``ShapeFilter`` category bits whose shapes the rays pass through (the
                car carrying the sensor). 0 sees everything.
            moved: bodies teleported since the last ``space.step``; their bounding boxes
                are refreshed first so the rays see them where they are now.
        """
        for body in moved:
            space.reindex_shapes_for_body(body)
        return self.scan_many([space], [position], [heading], exclude)[0]

    def scan_many(self, spaces, positions, headings, exclude=0):
        """One `scan` in each of many spaces: from ``positions[b]`` facing ``headings[b]`` in
        ``spaces[b]``; array (len(spaces), n_rays). The readings are those of `scan`, with the
        numpy work done once for all the scans (a batch of highway episodes uses this)."""
        if self._chipmunk is None:   # this pymunk lacks the C call: the public scan, one by one
            return np.array([self.scan_reference(space, position, heading, exclude)
                             for space, position, heading in zip(spaces, positions, headings)]
                            ).reshape(len(spaces), self.n_rays)
        ray_filter = self._filter(exclude)
        starts = [(float(x), float(y)) for x, y in positions]
        rotations = [[[math.cos(h), math.sin(h)], [-math.sin(h), math.cos(h)]] for h in headings]
        # The heading-0 fan rotated into every heading (as `ray_ends` does it, one at a time).
        ends = np.matmul(self._fan, np.array(rotations)) + np.array(starts)[:, None, :]
        query, hit, radius = *self._chipmunk, self.radius
        out = []
        # One segment query a ray: chipmunk returns the first shape hit (NULL for none) and
        # fills `hit.alpha`, the fraction of the segment travelled before hitting it.
        for space, start, fan in zip(spaces, starts, ends.tolist()):
            space_ptr = space._space
            out.append([hit.alpha if query(space_ptr, start, end, radius, ray_filter, hit)
                        else 1.0 for end in fan])
        return np.array(out, dtype=np.float64).reshape(len(starts), self.n_rays) * self.max_range

    def scan_reference(self, space, position, heading, exclude=0, moved=()):
        """The same scan as `scan` through pymunk's public ``Space.segment_query_first``
        (slower): one query a ray, from the sensor to ``ray_ends(position, heading)[k]``,
        reading the nearest hit's distance (its ``alpha``, the fraction of the ray travelled,
        times ``max_range``), or ``max_range`` where the ray hits nothing. Through the public API
        (the lidar-scan exercise): `scan_many` scans with this where pymunk lacks its C call."""
        for body in moved:
            space.reindex_shapes_for_body(body)
        ray_filter = self._filter(exclude)
        start = (float(position[0]), float(position[1]))
        ### BEGIN SOLUTION lidar-scan
        out = np.full(self.n_rays, self.max_range)
        for k, end in enumerate(self.ray_ends(start, heading).tolist()):
            hit = space.segment_query_first(start, end, self.radius, ray_filter)
            if hit is not None:
                out[k] = hit.alpha * self.max_range
        return out
        ### END SOLUTION lidar-scan

    @staticmethod
    def _filter(exclude):
        return pymunk.ShapeFilter(mask=pymunk.ShapeFilter.ALL_MASKS() ^ exclude)


# ------------------------------------------------------------------ pymunk's C library
def chipmunk_segment_query():
    """chipmunk's ``cpSpaceSegmentQueryFirst`` and a result struct to reuse, through pymunk's
    private cffi module (``Space._space``, the C pointer `scan_many` passes, comes with it), or
    None where this pymunk lacks them (7.4, setup.cfg's, has them). Without them `scan_many`
    scans with `scan_reference`: the same readings up to the rounding of the rays' end points,
    slower (a batch of highway episodes steps at about 1.6 to 1.9 times the time)."""
    try:
        from pymunk._chipmunk_cffi import ffi, lib
        return lib.cpSpaceSegmentQueryFirst, ffi.new("cpSegmentQueryInfo *")
    except Exception:   # ImportError, AttributeError, cffi's error for an unknown struct
        return None
