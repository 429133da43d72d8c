"""Arm links collide (``PandaConfig.link_collisions``): with the other arm, the tables, the blocks.

Penetration is measured from the body poses and the capsules of ``scenes.panda.LINK_COLLIDERS``
(closest distance between capsule axes minus both radii), never from the solver's contact list.
Each rollout runs with the switch on and off; off, the same motions drive the links through each
other and into the table, so the checks can fail.
"""

from __future__ import annotations

import functools
import itertools

import mujoco
import numpy as np
import warp as wp

import newton

from bimanual_newton.arm_ik import ArmIK
from bimanual_newton.sim import Simulation
from scenes.config import PandaConfig, SceneConfig
from scenes.panda import JOINT_VELOCITY_LIMIT, LINK_COLLIDERS
from scenes.scene import READY_Q, build_scene

from .helpers import down_targets, tcp_positions

MAX_PENETRATION = 0.01
"""Allowed interpenetration of two link capsules, or of a link capsule into the table top [m]."""
MEET_HEIGHT = 0.25
"""Both TCPs are commanded to one point this far above the table tops, midway over the gap [m]."""
TABLE_PUSH_Q = (0.0, 1.1, 0.0, -2.38, 0.0, 0.0, 0.785)
"""Arm 0 bent forward with the hand pointing up: its wrist knuckle (link 6) would sit 3.7 cm inside
its table top, the hand 13 cm above it (forward kinematics of the capsules)."""


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v (3,) by the unit quaternion q (x, y, z, w)."""
    u, w = q[:3], q[3]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _segment_distance(p1, q1, p2, q2) -> float:
    """Closest distance between segments p1-q1 and p2-q2 (Ericson, Real-Time Collision Detection, 5.1.9)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    c, b = d1 @ r, d1 @ d2
    den = a * e - b * b
    s = float(np.clip((b * f - c * e) / den, 0.0, 1.0)) if den > 1e-12 else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t, s = 0.0, float(np.clip(-c / a, 0.0, 1.0))
    elif t > 1.0:
        t, s = 1.0, float(np.clip((b - c) / a, 0.0, 1.0))
    return float(np.linalg.norm(p1 + d1 * s - p2 - d2 * t))


def _link_capsules(body_q: np.ndarray, bodies) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """World segment ends and radius of the capsules of links 1-7 (``bodies``: link0..link7, ...)."""
    out = []
    for link, (p0, p1, radius) in enumerate(LINK_COLLIDERS, start=1):
        x = body_q[bodies[link]]
        out.append((x[:3] + _quat_rotate(x[3:], np.array(p0)), x[:3] + _quat_rotate(x[3:], np.array(p1)), radius))
    return out


def _arm_arm_gap(body_q: np.ndarray, bodies_a, bodies_b) -> tuple[float, tuple[int, int]]:
    """Smallest surface distance between a link of one arm and a link of the other [m] (negative:
    interpenetration), and the two links (1-7)."""
    caps_a, caps_b = _link_capsules(body_q, bodies_a), _link_capsules(body_q, bodies_b)
    gaps = {(i + 1, j + 1): _segment_distance(a[0], a[1], b[0], b[1]) - a[2] - b[2]
            for (i, a), (j, b) in itertools.product(enumerate(caps_a), enumerate(caps_b))}
    pair = min(gaps, key=gaps.get)
    return gaps[pair], pair


def _lowest_link_point(body_q: np.ndarray, bodies) -> float:
    """Height of the lowest point of links 1-7 [m] (all of them stay above arm 0's table here)."""
    return min(min(p0[2], p1[2]) - r for p0, p1, r in _link_capsules(body_q, bodies))


@functools.lru_cache(maxsize=2)
def _rollout(link_collisions: bool, steps: int = 14) -> dict:
    """Two worlds, 14 control steps. World 0: both TCPs commanded (IK, pointing down) to one point
    above the middle of the gap, so the wrists and forearms run into each other. World 1: arm 0's
    joint targets ramp (at the joints' speed limits) from the ready pose to ``TABLE_PUSH_Q``, pushing
    its wrist into its table; arm 1 holds its ready pose."""
    sim = Simulation(build_scene(2, SceneConfig(panda=PandaConfig(link_collisions=link_collisions)), device="cpu"))
    ik = ArmIK(sim)
    cfg, idx = sim.scene.config, sim.scene.indices
    arms = [a.bodies for a in idx.local["arms"]]
    per_world = idx.bodies_per_world
    start = idx.arm_q_start.numpy()[1, 0]
    targets = tcp_positions(ik).copy()
    targets[0] = [0.0, 0.0, cfg.table_top + MEET_HEIGHT]
    pos = wp.array(targets.astype(np.float32), dtype=wp.vec3, device=sim.device)
    rot = down_targets(sim)
    ramp, push = np.array(READY_Q[:7]), np.array(TABLE_PUSH_Q)
    vmax = np.array(JOINT_VELOCITY_LIMIT) * sim.config.control_dt
    arm_gap, lowest = [], []
    for _ in range(steps):
        ik.solve(pos, rot)
        ramp = ramp + np.clip(push - ramp, -vmax, vmax)
        tq = sim.control.joint_target_q.numpy()
        tq[start:start + 7] = ramp
        sim.control.joint_target_q.assign(tq)
        sim.step()
        body_q = sim.state_0.body_q.numpy()
        arm_gap.append(_arm_arm_gap(body_q, arms[0], arms[1]))
        lowest.append(_lowest_link_point(body_q[per_world:], arms[0]) - cfg.table_top)
    return {"arm_gap": arm_gap, "lowest": np.array(lowest), "tcp": tcp_positions(ik), "health": sim.read_health(),
            "q": sim.state_0.joint_q.numpy(), "sim": sim}


def test_forearms_and_wrists_do_not_interpenetrate():
    """Both hands sent to one point over the gap: the wrists meet and stop, less than 1 cm deep."""
    run = _rollout(True)
    gaps = [g for g, _ in run["arm_gap"]]
    assert min(gaps) > -MAX_PENETRATION, run["arm_gap"]
    assert min(gaps) < 0.005, f"the arms never touched: {run['arm_gap']}"  # the motion did drive them together
    # Held apart by their links (about 8 cm between the TCPs), not by the 6 cm deep hand boxes alone.
    assert abs(run["tcp"][0, 1, 0] - run["tcp"][0, 0, 0]) > 0.07, run["tcp"][0]
    assert not run["health"].overflow
    assert np.isfinite(run["q"]).all()


def test_link_stops_at_table_top():
    """Arm 0's wrist driven into its table stops on the table top (within 1 cm)."""
    run = _rollout(True)
    assert run["lowest"].min() > -MAX_PENETRATION, run["lowest"]
    assert run["lowest"][-1] < 0.005, f"the wrist never reached the table: {run['lowest']}"


def test_without_link_collisions_links_pass_through():
    """The same motions with ``link_collisions=False``: the wrists overlap by centimetres and the wrist
    sinks into the table, so the two checks above would fail."""
    run = _rollout(False)
    assert min(g for g, _ in run["arm_gap"]) < -0.03, run["arm_gap"]
    assert run["lowest"].min() < -0.02, run["lowest"]


def test_contact_filter_is_arm_arm_arm_table_arm_block_only():
    """From the MuJoCo model the solver built: every geom pair within one arm is excluded (masks,
    same body, parent-child or explicit exclude), and every link capsule may touch every link
    capsule of the other arm, both tables and every block."""
    sim = _rollout(True)["sim"]
    m = sim.solver.mj_model
    label = np.array(sim.model.shape_label, dtype=object)
    shape_of = sim.solver.mjc_geom_to_newton_shape.numpy()[0]
    names = [label[s] if s >= 0 else "" for s in shape_of]
    excluded = {(int(sig) >> 16, int(sig) & 0xFFFF) for sig in m.exclude_signature}
    filter_parent = not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT

    def can_collide(g1: int, g2: int) -> bool:
        """MuJoCo's pair filter: weld bodies, parent-child (filterparent), masks, explicit excludes."""
        b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
        w1, w2 = int(m.body_weldid[b1]), int(m.body_weldid[b2])
        p1, p2 = int(m.body_weldid[m.body_parentid[w1]]), int(m.body_weldid[m.body_parentid[w2]])
        if w1 == w2 or (filter_parent and w1 and w2 and (w1 == p2 or w2 == p1)):
            return False
        if (b1, b2) in excluded or (b2, b1) in excluded:
            return False
        return bool((m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1]))

    geoms = {n: g for g, n in enumerate(names) if n}
    links = {arm: [geoms[f"arm{arm}/link{i}_geom"] for i in range(1, 8)] for arm in range(2)}
    own = {arm: [g for n, g in geoms.items() if n.startswith(f"arm{arm}/")] for arm in range(2)}
    others = [g for n, g in geoms.items() if n.startswith(("table", "object"))]
    assert len(own[0]) == len(own[1]) == 10  # 7 link capsules, the hand box, 2 finger pads
    for arm in range(2):
        for g1, g2 in itertools.combinations(own[arm], 2):
            assert not can_collide(g1, g2), (names[g1], names[g2])
    for g1, g2 in itertools.product(links[0], links[1]):
        assert can_collide(g1, g2), (names[g1], names[g2])
    for g1, g2 in itertools.product(links[0] + links[1], others):
        assert can_collide(g1, g2), (names[g1], names[g2])


def test_switch_keeps_shape_layout():
    """On or off, the same shapes in the same order (only the link capsules' size and collision flag
    differ), so off is the scene from before link collisions, shape for shape; off, no link collides."""
    on, off = (build_scene(1, SceneConfig(panda=PandaConfig(link_collisions=c)), device="cpu").model
               for c in (True, False))
    assert list(on.shape_label) == list(off.shape_label)
    collide = int(newton.ShapeFlags.COLLIDE_SHAPES)
    for model, expected in ((on, True), (off, False)):
        flags = model.shape_flags.numpy()
        links = [s for s, name in enumerate(model.shape_label) if "/link" in name and not name.endswith("link0_vis")]
        assert len(links) == 14
        assert all(bool(flags[s] & collide) == expected for s in links)
