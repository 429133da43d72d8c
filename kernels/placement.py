"""Sampling primitives of the episode draw (``kernels.reset``): per-thread lists, the spacing rule,
the reference table-split weights, random orders and box overlaps.

Spacing: a point is spaced from the others of its table when |dx| > sx or |dy| > sy; candidates are
drawn uniform over the region (:func:`draw_spaced`), a table's points can be redrawn together
(:func:`replace_table`), and :func:`place_spaced` combines both with a bounded number of tries.
"""

from __future__ import annotations

import warp as wp

MAX_OBJECTS = 16
"""Largest SceneConfig.max_objects (size of the per-thread lists)."""
ivec16 = wp.types.vector(length=MAX_OBJECTS, dtype=wp.int32)
fvec16 = wp.types.vector(length=MAX_OBJECTS, dtype=wp.float32)

fvec17 = wp.types.vector(length=MAX_OBJECTS + 1, dtype=wp.float32)


@wp.struct
class SpacingRule:
    """How one kind of point (blocks, goals) is placed: where, how far apart, how hard to try."""

    extent: wp.vec2  # (x, y) extent of the region the candidates are uniform over (offsets from its centre) [m]
    spacing: wp.vec2  # (sx, sy): points of one table |dx| > sx or |dy| > sy apart [m]
    tries: int  # candidates per point before a table restarts
    restarts: int  # redraws of a table's points before the other table is tried


@wp.func
def spacing_rule(extent: wp.vec2, spacing: wp.vec2, tries: int, restarts: int) -> SpacingRule:
    rule = SpacingRule()
    rule.extent = extent
    rule.spacing = spacing
    rule.tries = tries
    rule.restarts = restarts
    return rule


@wp.func
def symmetric(u: float, half_range: float) -> float:
    """Map u in [0, 1) to [-half_range, half_range).

    Draws stay in the kernel or in a func that owns its stream: a wp.func gets the RNG state by
    value, so draws inside it would not advance the caller's state.
    """
    return half_range * (2.0 * u - 1.0)


@wp.func
def separation(c: wp.vec2, xs: fvec16, ys: fvec16, tables: ivec16, count: int, table: int, spacing: wp.vec2) -> float:
    """min over the first ``count`` points on ``table`` of max(|dx| / sx, |dy| / sy); > 1: spaced (1e6 if none)."""
    s = float(1.0e6)
    for j in range(count):
        if tables[j] == table:
            s = wp.min(s, wp.max(wp.abs(c[0] - xs[j]) / spacing[0], wp.abs(c[1] - ys[j]) / spacing[1]))
    return s


@wp.func
def draw_spaced(stream: wp.uint32, xs: fvec16, ys: fvec16, tables: ivec16, count: int, table: int,
                rule: SpacingRule) -> wp.vec3:
    """(x, y, separation) of the first of ``rule.tries`` candidates uniform over ``rule.extent`` (offsets
    from the region centre) that is spaced from the points on ``table``, else the best candidate seen."""
    state = stream
    best = wp.vec3(0.0, 0.0, -1.0)
    for i in range(rule.tries):
        x = symmetric(wp.randf(state), 0.5 * rule.extent[0])
        y = symmetric(wp.randf(state), 0.5 * rule.extent[1])
        sep = separation(wp.vec2(x, y), xs, ys, tables, count, table, rule.spacing)
        if sep > best[2]:
            best = wp.vec3(x, y, sep)
        if sep > 1.0:
            break
    return best


@wp.func
def replace_table(stream: wp.uint32, xs: fvec16, ys: fvec16, tables: ivec16, k: int, table: int, rule: SpacingRule):
    """Redraw, in order, the points 0..k-1 on ``table`` and point k there, each spaced from the ones
    redrawn before it. Returns (xs, ys, tables, 1) when all were spaced (point k on ``table``), else
    the inputs unchanged and 0."""
    new_tables = tables
    for j in range(k):
        if tables[j] == table:
            new_tables[j] = -1
    new_tables[k] = -1
    new_xs = xs
    new_ys = ys
    ok = int(1)
    for j in range(k + 1):
        if ok == 1 and (j == k or tables[j] == table):
            c = draw_spaced(wp.uint32(wp.rand_init(int(stream), j)), new_xs, new_ys, new_tables, k + 1, table, rule)
            if c[2] > 1.0:
                new_xs[j] = c[0]
                new_ys[j] = c[1]
                new_tables[j] = table
            else:
                ok = 0
    if ok == 1:
        return new_xs, new_ys, new_tables, 1
    return xs, ys, tables, 0


@wp.func
def choose(n: int, k: int) -> float:
    """Binomial coefficient C(n, k) (small n)."""
    c = float(1.0)
    for i in range(k):
        c = c * float(n - i) / float(i + 1)
    return c


@wp.func
def power(x: float, k: int) -> float:
    """x ** k for k >= 0 (0 ** 0 = 1)."""
    r = float(1.0)
    for i in range(k):
        r = r * x
    return r


@wp.func
def spaced_probability(table: wp.array2d[wp.float32], extent_range: wp.vec2, extent: float, m: int) -> float:
    """P(m points uniform over a region of x extent ``extent`` are mutually spaced), from ``table``
    (rows at x extents evenly from ``extent_range[0]`` to ``[1]``; geometric interpolation, clamped)."""
    rows = table.shape[0]
    if rows == 1 or extent_range[1] <= extent_range[0]:
        return table[0, m]
    u = wp.clamp((extent - extent_range[0]) / (extent_range[1] - extent_range[0]), 0.0, 1.0) * float(rows - 1)
    i = wp.min(int(wp.floor(u)), rows - 2)
    f = u - float(i)
    a = table[i, m]
    b = table[i + 1, m]
    if a > 0.0 and b > 0.0:
        return wp.exp((1.0 - f) * wp.log(a) + f * wp.log(b))
    return (1.0 - f) * a + f * b


@wp.func
def draw_goal_split(u: float, n: int, spaced: fvec17) -> int:
    """Number of the n goals on table 0 for u in [0, 1): the reference's rule (every goal's table a fair
    coin, positions uniform, the whole set redrawn until every pair of one table is spaced) accepts a
    split with a on table 0 with weight C(n, a) P(a) P(n - a), P = ``spaced``. Fair coins if no split fits."""
    total = float(0.0)
    for a in range(n + 1):
        total += choose(n, a) * spaced[a] * spaced[n - a]
    fits = total > 0.0
    if not fits:
        total = power(2.0, n)
    target = u * total
    acc = float(0.0)
    pick = int(-1)
    for a in range(n + 1):
        acc += wp.where(fits, choose(n, a) * spaced[a] * spaced[n - a], choose(n, a))
        if pick < 0 and acc > target:
            pick = a
    return wp.where(pick < 0, n, pick)


@wp.func
def draw_start_flips(u: float, on_0: int, on_1: int, opposite: float, spaced: fvec17) -> wp.vec2i:
    """(f0, f1): how many of the blocks whose goal is on table 0 (``on_0`` of them) and on table 1 start
    on the other table, for u in [0, 1). Reference: each block flips from its goal table with the
    opposite-goal probability, and the start positions are redrawn with the flips until every pair of
    one table is spaced: weight C(on_0, f0) C(on_1, f1) o^(f0 + f1) (1 - o)^(n - f0 - f1) P(s0) P(s1),
    s0 = on_0 - f0 + f1 blocks on table 0, s1 = n - s0. No spacing weights if nothing fits."""
    n = on_0 + on_1
    total = float(0.0)
    plain = float(0.0)
    for f0 in range(on_0 + 1):
        for f1 in range(on_1 + 1):
            b = choose(on_0, f0) * choose(on_1, f1) * power(opposite, f0 + f1) * power(1.0 - opposite, n - f0 - f1)
            s0 = on_0 - f0 + f1
            total += b * spaced[s0] * spaced[n - s0]
            plain += b
    fits = total > 0.0
    target = u * wp.where(fits, total, plain)
    acc = float(0.0)
    pick = wp.vec2i(-1, -1)
    for f0 in range(on_0 + 1):
        for f1 in range(on_1 + 1):
            b = choose(on_0, f0) * choose(on_1, f1) * power(opposite, f0 + f1) * power(1.0 - opposite, n - f0 - f1)
            s0 = on_0 - f0 + f1
            acc += wp.where(fits, b * spaced[s0] * spaced[n - s0], b)
            if pick[0] < 0 and acc > target:
                pick = wp.vec2i(f0, f1)
    if pick[0] < 0:  # rounding at u -> 1: the last non-zero term
        pick = wp.vec2i(wp.where(opposite > 0.0, on_0, 0), wp.where(opposite > 0.0, on_1, 0))
    return pick


@wp.func
def child_stream(draw: int, tag: int) -> wp.uint32:
    """An RNG state for a sub-draw, from a ``draw`` of its parent's stream and a ``tag`` naming the sub-draw.

    ``wp.uint32(draw)`` would be the parent's own state (``wp.randi`` returns it), so the child would
    replay the parent's next draws; ``wp.rand_init(draw, tag)`` hashes the pair into a fresh state.
    """
    return wp.rand_init(draw, tag)


@wp.func
def random_order(stream: wp.uint32, n: int) -> ivec16:
    """A uniformly random permutation of 0..n-1 (Fisher-Yates), then n..15 in place."""
    state = stream
    order = ivec16()
    for i in range(MAX_OBJECTS):
        order[i] = i
    for t in range(n - 1):
        i = n - 1 - t
        j = wp.randi(state, 0, i + 1)
        tmp = order[i]
        order[i] = order[j]
        order[j] = tmp
    return order


@wp.func
def aabb_half_extent(rot: wp.quat, half: wp.vec3) -> wp.vec3:
    """Half extents of the world-axis bounding box of a box with half extents ``half`` rotated by ``rot``."""
    r = wp.quat_to_matrix(rot)
    return wp.vec3(
        wp.abs(r[0, 0]) * half[0] + wp.abs(r[0, 1]) * half[1] + wp.abs(r[0, 2]) * half[2],
        wp.abs(r[1, 0]) * half[0] + wp.abs(r[1, 1]) * half[1] + wp.abs(r[1, 2]) * half[2],
        wp.abs(r[2, 0]) * half[0] + wp.abs(r[2, 1]) * half[1] + wp.abs(r[2, 2]) * half[2],
    )


@wp.func
def boxes_overlap(lo0: wp.vec3, hi0: wp.vec3, lo1: wp.vec3, hi1: wp.vec3, margin: float) -> bool:
    """Do two world-axis boxes come closer than ``margin`` on every axis?"""
    return (lo0[0] < hi1[0] + margin and lo1[0] < hi0[0] + margin and lo0[1] < hi1[1] + margin
            and lo1[1] < hi0[1] + margin and lo0[2] < hi1[2] + margin and lo1[2] < hi0[2] + margin)


@wp.func
def place_spaced(stream: int, xs: fvec16, ys: fvec16, tables: ivec16, k: int, table: int, rule: SpacingRule):
    """Place point k by the spacing rule: up to ``rule.tries`` candidates on ``table``; then up to
    ``rule.restarts`` redraws of all of that table's points (:func:`replace_table`); then ``tries`` on
    the other table; else the best first candidate, unspaced.

    Returns (xs, ys, tables, table used, 1 if spaced else 0); points of a restarted table move too.
    """
    c = draw_spaced(wp.rand_init(stream, k), xs, ys, tables, k, table, rule)
    if c[2] > 1.0:
        xs[k] = c[0]
        ys[k] = c[1]
        tables[k] = table
        return xs, ys, tables, table, 1
    for r in range(rule.restarts):
        nx, ny, nt, ok = replace_table(wp.rand_init(stream, (r + 2) * MAX_OBJECTS + k), xs, ys, tables, k, table, rule)
        if ok == 1:
            return nx, ny, nt, table, 1
    other = 1 - table
    c2 = draw_spaced(wp.rand_init(stream, MAX_OBJECTS + k), xs, ys, tables, k, other, rule)
    if c2[2] > 1.0:
        xs[k] = c2[0]
        ys[k] = c2[1]
        tables[k] = other
        return xs, ys, tables, other, 1
    xs[k] = c[0]
    ys[k] = c[1]
    tables[k] = table
    return xs, ys, tables, table, 0
