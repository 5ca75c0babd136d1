"""A small rigid-body solver for the lunar lander's fixed topology, pure JAX.

Three dynamic bodies (hull hexagon, two leg boxes), two revolute joints (point
constraint, motor with a torque budget, angle limit as an inequality), and contacts
of each leg with the terrain polyline, solved the way Box2D 2.3 solves them:

1. narrow phase from the positions the previous step left (edge-vs-polygon manifold,
   up to two points, 0.01 skin on each shape); begin/end-contact events fire here, so
   contact flags after step N describe the bodies as step N-1 left them;
2. gravity integrated into the velocities;
3. warm start (contact impulses matched by contact feature id, joint impulses carried),
   then `velocity_iterations` sweeps of joints then contacts (sequential impulses,
   two-point block solver, friction clamped by mu * normal impulse);
4. positions integrated (translation/rotation per step capped at 2 m / pi/2);
5. up to `position_iterations` sweeps of non-linear Gauss-Seidel position correction
   (Baumgarte 0.2, slop 0.005, max correction 0.2; joints likewise), stopping as Box2D
   does once contacts are within 3 slops and joints within their slops;
6. sleep timers (0.5 s below 0.01 m/s and 2 deg/s for every body);
7. continuous collision for the legs: a leg that would end the step deeper than
   Box2D's time-of-impact target is moved back to its time of impact, pushed out with
   the TOI Baumgarte (0.75), its contact velocities solved alone, and the rest of the
   step integrated, as Box2D's `SolveTOI` does; its begin-contact event fires in the
   same step. A hull that would end the step that deep is flagged touching at once
   (Box2D's TOI update fires its begin-contact in the same step).

The hull's own ground contact is detected but not solved: a hull touching the ground
ends the episode (game over) in the same step, so its contact impulses never matter.

Everything is written for one env (vmap for a batch): small fixed-size arrays,
`jnp.where` instead of branches, one-hot selection instead of gathers, float32. Two
parts have their own batching rules (`custom_vmap`) on a CPU: steps 3 and 5 run every
env's joints alone and gather only the envs with contact points (or positions unsolved
after 4 passes) for the full solve (`LunarParams.compact_contacts`), and with
`closed_form_sweeps` step 3 runs in closed form where its clamps hold. On a GPU
(`LunarParams.solver_kernel`) steps 3 and 5 of a batch run as one Pallas kernel each
(`lunar_kernel`), on the same scalar code.
Body arrays hold the hull at index 0 and the legs at 1 and 2 (leg 0 is the one on
the +x side, as the observation's index 6). Positions here are centres of mass.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from .core import gather_chunk, redo_in_chunks

F32 = jnp.float32

# Box2D 2.3 settings (b2Settings.h) that this world never changes.
LINEAR_SLOP = 0.005
ANGULAR_SLOP = 2.0 / 180.0 * 3.14159265359
POLYGON_RADIUS = 0.01  # skin of every polygon and edge
TOTAL_RADIUS = 2.0 * POLYGON_RADIUS
MAX_LINEAR_CORRECTION = 0.2
MAX_ANGULAR_CORRECTION = 8.0 / 180.0 * 3.14159265359
BAUMGARTE = 0.2
TOI_BAUMGARTE = 0.75
MAX_TRANSLATION = 2.0
MAX_ROTATION = 0.5 * 3.14159265359
LINEAR_SLEEP_TOLERANCE = 0.01
ANGULAR_SLEEP_TOLERANCE = 2.0 / 180.0 * 3.14159265359
TIME_TO_SLEEP = 0.5
MAX_CONDITION_NUMBER = 1000.0
# b2TimeOfImpact: target separation of the core shapes and its tolerance.
TOI_TARGET = max(LINEAR_SLOP, TOTAL_RADIUS - 3.0 * LINEAR_SLOP)
TOI_TOLERANCE = 0.25 * LINEAR_SLOP

LIMIT_INACTIVE, LIMIT_LOWER, LIMIT_UPPER = 0, 1, 2
N_SEGMENTS = 10  # terrain polyline segments
N_SLOTS = 2  # candidate terrain segments per body (a body spans at most two)


@struct.dataclass
class Bodies:
    """Rigid-body state of hull (0), leg 0 (1), leg 1 (2); centre-of-mass frame.

    com [3, 2], angle [3], vel [3, 2] (centre-of-mass velocity), angvel [3].
    """

    com: jax.Array
    angle: jax.Array
    vel: jax.Array
    angvel: jax.Array


@struct.dataclass
class SolverMemory:
    """What Box2D keeps between steps: warm-start impulses, events, sleep.

    joint_impulse [2, 3] (point x, y, limit), motor_impulse [2], limit_state [2] int32,
    contact_segment [2, 2] int32 (leg, slot) -> segment of the stored impulses,
    contact_id [2, 2, 2] int32 feature keys, normal_impulse / tangent_impulse [2, 2, 2],
    leg_touching [2, 10] bool (leg x segment manifold had points), leg_contact [2] bool
    (the listener's ground_contact flags), hull_touching [] bool, sleep_time [3],
    awake [] bool, closed_form [] bool or None (with `closed_form_sweeps` only: the last
    step's velocity sweeps came from `_affine_sweeps`; a diagnostic, nothing reads it
    back; None otherwise, so the default world's state keeps the leaves it had and
    checkpoints taken before the field existed still restore).
    """

    joint_impulse: jax.Array
    motor_impulse: jax.Array
    limit_state: jax.Array
    contact_segment: jax.Array
    contact_id: jax.Array
    normal_impulse: jax.Array
    tangent_impulse: jax.Array
    leg_touching: jax.Array
    leg_contact: jax.Array
    hull_touching: jax.Array
    sleep_time: jax.Array
    awake: jax.Array
    closed_form: jax.Array | None = None


def initial_memory(closed_form_sweeps: bool = False) -> SolverMemory:
    """A fresh world's memory: no impulses, no contacts, awake (`closed_form` recorded
    only for a world with `closed_form_sweeps`)."""
    return SolverMemory(
        joint_impulse=jnp.zeros((2, 3), F32),
        motor_impulse=jnp.zeros((2,), F32),
        limit_state=jnp.zeros((2,), jnp.int32),
        contact_segment=jnp.full((2, N_SLOTS), -1, jnp.int32),
        contact_id=jnp.zeros((2, N_SLOTS, 2), jnp.int32),
        normal_impulse=jnp.zeros((2, N_SLOTS, 2), F32),
        tangent_impulse=jnp.zeros((2, N_SLOTS, 2), F32),
        leg_touching=jnp.zeros((2, N_SEGMENTS), bool),
        leg_contact=jnp.zeros((2,), bool),
        hull_touching=jnp.zeros((), bool),
        sleep_time=jnp.zeros((3,), F32),
        awake=jnp.ones((), bool),
        closed_form=jnp.zeros((), bool) if closed_form_sweeps else None,
    )


# ----------------------------------------------------------------------------- 2-D helpers
# Vectors are arrays whose last axis has size 2.


def _v(x, y):
    return jnp.stack([x, y], axis=-1)


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _rot(c, s, v):  # rotate v by the angle whose cos/sin are c, s
    return _v(c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1])


def _rot_t(c, s, v):  # inverse rotation
    return _v(c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1])


def _select(onehot, table):
    """table[idx] as a masked sum: onehot [..., n], table [..., n, k] -> [..., k]."""
    return jnp.sum(onehot[..., None] * table, axis=-2)


def _safe_div(a, b):
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


# ----------------------------------------------------------------------------- geometry


def polygon_normals(local_vertices):
    """Outward unit normals of a CCW polygon [n, 2] (edge i from vertex i to i+1)."""
    edge = jnp.roll(local_vertices, -1, axis=0) - local_vertices
    n = _v(edge[:, 1], -edge[:, 0])
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def body_frame(com, angle, local_center):
    """(cos, sin, origin) of a body from its centre of mass and angle."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    origin = com - _rot(c, s, local_center)
    return c, s, origin


def candidate_segments(xmin, xmax):
    """The two terrain segments (of 10, each 2 m wide) a body of x-extent [xmin, xmax]
    can be within contact distance of. Returns int32 [2]."""
    k0 = jnp.floor((xmin - 3.0 * TOTAL_RADIUS) / 2.0).astype(jnp.int32)
    k0 = jnp.clip(k0, 0, N_SEGMENTS - 2)
    del xmax  # bodies are narrower than a chunk, so k0 and k0 + 1 cover them
    return jnp.stack([k0, k0 + 1])


def segment_endpoints(terrain, seg):
    """terrain [11, 2], seg int32 [...] -> (v1, v2) each [..., 2], without gathers."""
    onehot = (seg[..., None] == jnp.arange(N_SEGMENTS + 1)).astype(F32)
    onehot2 = (seg[..., None] + 1 == jnp.arange(N_SEGMENTS + 1)).astype(F32)
    return _select(onehot, terrain), _select(onehot2, terrain)


# ----------------------------------------------------------------------------- narrow phase


def _pack_id(index_a, index_b, type_a, type_b):
    return index_a + index_b * 256 + type_a * 65536 + type_b * 16777216


def _clip_segment(p0, id0, p1, id1, normal, offset, vertex_index_a):
    """b2ClipSegmentToLine: keep the part of segment (p0, p1) with dot(n, p) <= offset."""
    d0 = _dot(normal, p0) - offset
    d1 = _dot(normal, p1) - offset
    keep0 = d0 <= 0.0
    keep1 = d1 <= 0.0
    crosses = d0 * d1 < 0.0
    t = _safe_div(d0, d0 - d1)
    pi = p0 + t[..., None] * (p1 - p0)
    # the new point: vertex of the reference face (A) on face (B) of the incident edge
    index_b0 = (id0 // 256) % 256
    idi = _pack_id(vertex_index_a, index_b0, 0, 1)
    count = keep0.astype(jnp.int32) + keep1.astype(jnp.int32) + crosses.astype(jnp.int32)
    out0 = jnp.where(keep0[..., None], p0, jnp.where(keep1[..., None], p1, pi))
    out0_id = jnp.where(keep0, id0, jnp.where(keep1, id1, idi))
    out1 = jnp.where((keep0 & keep1)[..., None], p1, pi)
    out1_id = jnp.where(keep0 & keep1, id1, idi)
    return out0, out0_id, out1, out1_id, count >= 2


def collide_edge_polygon(v1, v2, local_vertices, local_normals, local_center, com, angle):
    """Box2D 2.3's edge (static, world frame) vs polygon manifold, no ghost vertices.

    v1, v2 [2]; polygon given by local vertices/normals [n, 2] of a body with centre of
    mass `com` [2] and `angle` []. Returns a dict:
      count [] int32 (0..2), face_b [] bool (reference face on the polygon),
      local_normal [2], local_point [2] (world for face A, body-local for face B),
      points [2, 2] (body-local for face A, world for face B), ids [2] int32,
      separation [] (SAT separation of the core shapes, for the TOI test).
    """
    n = local_vertices.shape[0]
    c, s, origin = body_frame(com, angle, local_center)
    verts = origin + _rot(c, s, local_vertices)  # [n, 2] world
    norms = _rot(c, s, local_normals)
    edge1 = v2 - v1
    edge1 = edge1 / jnp.linalg.norm(edge1)
    normal1 = _v(edge1[1], -edge1[0])
    front = _dot(normal1, com - v1) >= 0.0
    normal = jnp.where(front, normal1, -normal1)

    edge_sep = jnp.min(_dot(normal[None, :], verts - v1[None, :]))
    neg_n = -norms
    s_poly = jnp.minimum(_dot(neg_n, verts - v1[None, :]), _dot(neg_n, verts - v2[None, :]))
    poly_idx = jnp.argmax(s_poly)
    poly_sep = jnp.max(s_poly)
    separated = (edge_sep > TOTAL_RADIUS) | (poly_sep > TOTAL_RADIUS)
    use_face_b = poly_sep > 0.98 * edge_sep + 0.001

    ar = jnp.arange(n)
    # face A: incident face of the polygon most anti-parallel to the edge normal
    best = jnp.argmin(_dot(normal[None, :], norms))
    oh_i1 = (ar == best).astype(F32)
    oh_i2 = (ar == (best + 1) % n).astype(F32)
    a_ie0, a_ie1 = _select(oh_i1, verts), _select(oh_i2, verts)
    a_id0 = _pack_id(0, best, 1, 0)
    a_id1 = _pack_id(0, (best + 1) % n, 1, 0)
    a_rv1 = jnp.where(front, v1, v2)
    a_rv2 = jnp.where(front, v2, v1)
    a_rf_i1 = jnp.where(front, 0, 1)
    a_rf_i2 = jnp.where(front, 1, 0)
    # face B: the polygon's face is the reference, the edge is incident
    oh_r1 = (ar == poly_idx).astype(F32)
    oh_r2 = (ar == (poly_idx + 1) % n).astype(F32)
    b_rv1, b_rv2 = _select(oh_r1, verts), _select(oh_r2, verts)
    b_rn = _select(oh_r1, norms)
    b_id = _pack_id(0, poly_idx, 0, 1)

    ie0 = jnp.where(use_face_b, v1, a_ie0)
    ie1 = jnp.where(use_face_b, v2, a_ie1)
    id0 = jnp.where(use_face_b, b_id, a_id0)
    id1 = jnp.where(use_face_b, b_id, a_id1)
    rv1 = jnp.where(use_face_b, b_rv1, a_rv1)
    rv2 = jnp.where(use_face_b, b_rv2, a_rv2)
    rn = jnp.where(use_face_b, b_rn, normal)
    rf_i1 = jnp.where(use_face_b, poly_idx, a_rf_i1)
    rf_i2 = jnp.where(use_face_b, (poly_idx + 1) % n, a_rf_i2)

    side1 = _v(rn[1], -rn[0])
    off1 = _dot(side1, rv1)
    off2 = _dot(-side1, rv2)
    p0, q0, p1, q1, ok1 = _clip_segment(ie0, id0, ie1, id1, side1, off1, rf_i1)
    p0, q0, p1, q1, ok2 = _clip_segment(p0, q0, p1, q1, -side1, off2, rf_i2)

    sep0 = _dot(rn, p0 - rv1)
    sep1 = _dot(rn, p1 - rv1)
    keep0 = sep0 <= TOTAL_RADIUS
    keep1 = sep1 <= TOTAL_RADIUS
    valid = (~separated) & ok1 & ok2
    count = jnp.where(valid, keep0.astype(jnp.int32) + keep1.astype(jnp.int32), 0)
    pt0 = jnp.where(keep0, p0, p1)
    id_0 = jnp.where(keep0, q0, q1)
    pt1 = p1
    id_1 = q1
    pts = jnp.stack([pt0, pt1])  # [2, 2] world
    ids = jnp.stack([id_0, id_1])
    # face A: points stored in the polygon's frame; face B: ids swapped A <-> B
    pts_local = _rot_t(c, s, pts - origin[None, :])
    ia, ib, ta, tb = ids % 256, (ids // 256) % 256, (ids // 65536) % 256, ids // 16777216
    ids_b = _pack_id(ib, ia, tb, ta)
    oh_rl = oh_r1
    local_normal = jnp.where(use_face_b, _select(oh_rl, local_normals), rn)
    local_point = jnp.where(use_face_b, _select(oh_rl, local_vertices), rv1)
    return dict(
        count=count,
        face_b=use_face_b,
        local_normal=local_normal,
        local_point=local_point,
        points=jnp.where(use_face_b, pts, pts_local),
        ids=jnp.where(use_face_b, ids_b, ids),
        separation=jnp.maximum(edge_sep, poly_sep),
    )


def _world_manifold(m, com, angle, local_center):
    """b2WorldManifold for a static edge A and body B: normal [2] (A to B),
    points [2, 2] (midway between the skins), separations [2]."""
    c, s, origin = body_frame(com, angle, local_center)
    # face A: reference on the edge (world), points on the body
    a_normal = m["local_normal"]
    a_plane = m["local_point"]
    a_clip = origin[None, :] + _rot(c, s, m["points"])
    a_ca = (
        a_clip
        + (POLYGON_RADIUS - _dot(a_clip - a_plane[None, :], a_normal[None, :]))[:, None]
        * a_normal[None, :]
    )
    a_cb = a_clip - POLYGON_RADIUS * a_normal[None, :]
    # face B: reference on the body, points on the edge (world)
    b_normal = _rot(c, s, m["local_normal"])
    b_plane = origin + _rot(c, s, m["local_point"])
    b_clip = m["points"]
    b_cb = (
        b_clip
        + (POLYGON_RADIUS - _dot(b_clip - b_plane[None, :], b_normal[None, :]))[:, None]
        * b_normal[None, :]
    )
    b_ca = b_clip - POLYGON_RADIUS * b_normal[None, :]
    fb = m["face_b"]
    normal = jnp.where(fb, -b_normal, a_normal)
    ca = jnp.where(fb, b_ca, a_ca)
    cb = jnp.where(fb, b_cb, a_cb)
    points = 0.5 * (ca + cb)
    seps = _dot(cb - ca, normal[None, :])
    return normal, points, seps


# ----------------------------------------------------------------------------- shapes


def shapes(params):
    """Local geometry: hull vertices/normals [6, 2], leg vertices/normals [4, 2]."""
    hull_v = jnp.asarray(params.hull_vertices, F32)
    hx, hy = params.leg_half_width, params.leg_half_height
    leg_v = jnp.asarray([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]], F32)
    return hull_v, polygon_normals(hull_v), leg_v, polygon_normals(leg_v)


def mass_props(params):
    """Inverse masses [3] and inverse inertias [3] (about the centres of mass)."""
    inv_m = jnp.stack(
        [1.0 / jnp.asarray(params.hull_mass, F32), 1.0 / jnp.asarray(params.leg_mass, F32)]
    )
    inv_i = jnp.stack(
        [1.0 / jnp.asarray(params.hull_inertia, F32), 1.0 / jnp.asarray(params.leg_inertia, F32)]
    )
    return inv_m[jnp.array([0, 1, 1])], inv_i[jnp.array([0, 1, 1])]


def _hull_local_center(params):
    return jnp.asarray(params.hull_local_center, F32)


# ----------------------------------------------------------------------------- contacts


def _collide_legs(bodies, terrain, params):
    """Manifolds of both legs with their two candidate segments: dict of [2, 2, ...]."""
    _, _, leg_v, leg_n = shapes(params)

    def one_leg(com, ang):
        c, s = jnp.cos(ang), jnp.sin(ang)
        wv = com[None, :] + _rot(c, s, leg_v)
        seg = candidate_segments(jnp.min(wv[:, 0]), jnp.max(wv[:, 0]))
        v1, v2 = segment_endpoints(terrain, seg)
        m = jax.vmap(collide_edge_polygon, in_axes=(0, 0, None, None, None, None, None))(
            v1, v2, leg_v, leg_n, jnp.zeros((2,), F32), com, ang
        )
        return seg, m

    return jax.vmap(one_leg)(bodies.com[1:], bodies.angle[1:])


def _segment_mask(segs, touching):
    """Scatter per-slot touching [2, 2] onto per-segment flags [2, 10] without gathers."""
    oh = segs[..., None] == jnp.arange(N_SEGMENTS)  # [2, 2, 10]
    return jnp.any(oh & touching[..., None], axis=1)


def _match_warm_start(mem, segs, m):
    """Impulses of last step's manifold points with the same segment and feature id."""
    same_seg = segs[:, :, None] == mem.contact_segment[:, None, :]  # [leg, new, old]
    same_id = m["ids"][:, :, :, None, None] == mem.contact_id[:, None, None, :, :]
    match = same_seg[:, :, None, :, None] & same_id  # [leg, new slot, new pt, old slot, old pt]
    ni = jnp.sum(jnp.where(match, mem.normal_impulse[:, None, None, :, :], 0.0), axis=(3, 4))
    ti = jnp.sum(jnp.where(match, mem.tangent_impulse[:, None, None, :, :], 0.0), axis=(3, 4))
    # an old point matches at most one new point in Box2D; ids within one manifold are
    # distinct, so the sums above pick one value or none
    exists = jnp.arange(2)[None, None, :] < m["count"][..., None]
    return jnp.where(exists, ni, 0.0), jnp.where(exists, ti, 0.0)


def _contact_constraints(bodies, m, inv_m, inv_i, friction):
    """Per (leg, slot): normal [2], rb [2pt, 2], masses, block-solver data."""
    com = bodies.com[1:]
    ang = bodies.angle[1:]
    normal, points, _ = jax.vmap(
        jax.vmap(_world_manifold, in_axes=(0, None, None, None)), in_axes=(0, 0, 0, None)
    )(m, com, ang, jnp.zeros((2,), F32))
    rb = points - com[:, None, None, :]  # [2, 2, 2pt, 2]
    n = normal[:, :, None, :]
    tangent = _v(normal[..., 1], -normal[..., 0])
    mb = inv_m[1:][:, None, None]
    ib = inv_i[1:][:, None, None]
    rnb = _cross(rb, n)
    k_normal = mb + ib * rnb * rnb
    rtb = _cross(rb, tangent[:, :, None, :])
    k_tangent = mb + ib * rtb * rtb
    normal_mass = _safe_div(1.0, k_normal)
    tangent_mass = _safe_div(1.0, k_tangent)
    k11 = k_normal[..., 0]
    k22 = k_normal[..., 1]
    k12 = mb[..., 0] + ib[..., 0] * rnb[..., 0] * rnb[..., 1]
    det = k11 * k22 - k12 * k12
    well = k11 * k11 < MAX_CONDITION_NUMBER * det
    block = (m["count"] == 2) & well
    count = jnp.where((m["count"] == 2) & ~well, 1, m["count"])
    inv_det = _safe_div(1.0, det)
    return dict(
        normal=normal,
        tangent=tangent,
        rb=rb,
        normal_mass=normal_mass,
        tangent_mass=tangent_mass,
        k11=k11,
        k12=k12,
        k22=k22,
        nm11=inv_det * k22,
        nm12=-inv_det * k12,
        nm22=inv_det * k11,
        block=block,
        count=count,
        friction=friction,
    )


# ----------------------------------------------------------------------------- joints


def _joint_frames(params):
    """Leg-local anchors [2, 2] and limits/motor speed per joint."""
    away, down = params.leg_away, params.leg_down
    anchor_b = jnp.asarray([[-away, down], [away, down]], F32)
    lower = jnp.stack([params.leg0_lower, params.leg1_lower]).astype(F32)
    upper = jnp.stack([params.leg0_upper, params.leg1_upper]).astype(F32)
    speed = jnp.stack([-params.motor_speed, params.motor_speed]).astype(F32)
    return anchor_b, lower, upper, speed


def joint_reference_angles(params):
    """Leg angle minus hull angle at which each joint angle is zero [2].

    pybox2d's joint definition records the bodies' angles at creation (legs at
    i * 0.05, hull at 0), so the joint angle is (leg - hull) - i * 0.05."""
    return jnp.stack([-params.leg_init_angle, params.leg_init_angle]).astype(F32)


def _joint_arms(hull_angle, leg_angle, params):
    """rA (hull origin anchor minus hull centre), rB (leg anchor minus leg centre)."""
    anchor_b, _, _, _ = _joint_frames(params)
    lc = _hull_local_center(params)
    ca, sa = jnp.cos(hull_angle), jnp.sin(hull_angle)
    ra = _rot(ca, sa, -lc)
    cb, sb = jnp.cos(leg_angle), jnp.sin(leg_angle)
    rb = _rot(cb, sb, anchor_b)
    return ra, rb


def _joint_mass(ra, rb, ma, ia, mb, ib):
    k11 = ma + mb + ra[..., 1] ** 2 * ia + rb[..., 1] ** 2 * ib
    k12 = -ra[..., 1] * ra[..., 0] * ia - rb[..., 1] * rb[..., 0] * ib
    k13 = -ra[..., 1] * ia - rb[..., 1] * ib
    k22 = ma + mb + ra[..., 0] ** 2 * ia + rb[..., 0] ** 2 * ib
    k23 = ra[..., 0] * ia + rb[..., 0] * ib
    k33 = ia + ib + 0.0 * rb[..., 0]
    return k11, k12, k13, k22, k23, k33


# ----------------------------------------------------------------------------- sweeps
# The velocity sweeps run 180 times a step, so they are written on scalars: every
# quantity is its own 0-d array (a vector is an (x, y) tuple) and nothing is indexed,
# stacked or scattered inside the loop. Under vmap each scalar becomes one [n] array
# and a sweep is straight-line elementwise code that XLA fuses into a few loops over
# the batch; the array form (slices of [n, 3, 2] and `.at[]` scatters) cost about
# 30x more per sweep on CPU. Same arithmetic as Box2D's b2RevoluteJoint and
# b2ContactSolver, in the same order.


def _s_dot(a, b):
    return a[0] * b[0] + a[1] * b[1]


def _s_cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _s_axpy(v, a, p):  # v + a * p
    return (v[0] + a * p[0], v[1] + a * p[1])


def _s_relative_velocity(va, wa, ra, vb, wb, rb):
    """vB + wB x rB - vA - wA x rA, evaluated left to right as Box2D does."""
    return (
        vb[0] + (-wb * rb[1]) - va[0] - (-wa * ra[1]),
        vb[1] + wb * rb[0] - va[1] - wa * ra[0],
    )


def _s_velocity_at(v, w, r):  # v + w x r
    return (v[0] - w * r[1], v[1] + w * r[0])


def _s_where(c, a, b):
    return tuple(jnp.where(c, x, y) for x, y in zip(a, b, strict=True))


def _solve22_det(k11, k12, k22):
    """1 / det of the symmetric 2x2 (0 if singular), as b2Mat22::Solve forms it."""
    return _safe_div(1.0, k11 * k22 - k12 * k12)


def _s_solve22(k11, k12, k22, b, det=None):
    """b2Mat22::Solve; `det` = `_solve22_det(k11, k12, k22)` when already known."""
    det = _solve22_det(k11, k12, k22) if det is None else det
    return (det * (k22 * b[0] - k12 * b[1]), det * (k11 * b[1] - k12 * b[0]))


def _solve33_factors(k):
    """The parts of Solve33 that depend on k alone: ey x ez and 1 / det."""
    k11, k12, k13, k22, k23, k33 = k
    # columns ex, ey, ez; det = ex . (ey x ez)
    c1 = (k22 * k33 - k23 * k23, k23 * k13 - k12 * k33, k12 * k23 - k22 * k13)  # ey x ez
    det = _safe_div(1.0, k11 * c1[0] + k12 * c1[1] + k13 * c1[2])
    return c1, det


def _s_solve33(k, b, factors=None):
    """Box2D's b2Mat33::Solve33 for the symmetric k = (k11, k12, k13, k22, k23, k33);
    `factors` = `_solve33_factors(k)` when already known."""
    k11, k12, k13, k22, k23, k33 = k
    c1, det = _solve33_factors(k) if factors is None else factors
    b0, b1, b2 = b
    x = det * (b0 * c1[0] + b1 * c1[1] + b2 * c1[2])
    # b x ez, ey x b
    bz = (b1 * k33 - b2 * k23, b2 * k13 - b0 * k33, b0 * k23 - b1 * k13)
    y = det * (k11 * bz[0] + k12 * bz[1] + k13 * bz[2])
    yb = (k22 * b2 - k23 * b1, k23 * b0 - k12 * b2, k12 * b1 - k22 * b0)
    z = det * (k11 * yb[0] + k12 * yb[1] + k13 * yb[2])
    return x, y, z


def _joint_consts(jc, j):
    """Scalars of joint j from `_joints_init`'s dict (done once, outside the sweeps).

    The effective mass k is the same in every sweep of a step, so the parts of its
    solves that depend on k alone are formed here, once, by the same operations Box2D
    repeats in each sweep (the same values, up to where the compiler fuses and contracts
    them; a quarter fewer operations per joint by XLA's count)."""
    k = tuple(x[j] for x in jc["k"])
    return dict(
        ra=(jc["ra"][j][0], jc["ra"][j][1]),
        rb=(jc["rb"][j][0], jc["rb"][j][1]),
        k=k,
        k_factors=_solve33_factors(k),
        k_det22=_solve22_det(k[0], k[1], k[3]),
        limit_state=jc["limit_state"][j],
        speed=jc["speed"][j],
        motor_mass=jc["motor_mass"][j],
    )


def _inline(fn, *args):
    return fn(*args)


def _s_joint_velocity(
    va, wa, vb, wb, impulse, motor, c, ma, ia, mb, ib, max_motor, *, block, segment=_inline,
    codes=False,
):  # fmt: skip
    """One revolute joint on scalars: motor, then limit (3x3 with the point) or point.

    va, vb (x, y); wa, wb []; impulse (x, y, z) (point x, y and limit); motor [].
    `segment(fn, *args)` runs each stage (`_segment` on CPU: its results are formed once,
    not recomputed inside each consumer's fusion). Returns the same quantities updated,
    and with codes=True also the branch each clamp took (int32 [2]: motor, limit)."""
    if block:
        va, wa, vb, wb, impulse, motor, motor_code = segment(
            _s_joint_block_motor, va, wa, vb, wb, impulse, motor, c, ma, ia, mb, ib, max_motor
        )
    else:
        wa, wb, motor, motor_code = segment(_s_joint_motor, wa, wb, motor, c, ia, ib, max_motor)
    d, limit_code = segment(_s_joint_point_limit, va, wa, vb, wb, impulse[2], c)
    va, wa, vb, wb, impulse = segment(_s_joint_apply, va, wa, vb, wb, impulse, d, c, ma, ia, mb, ib)
    if codes:
        return va, wa, vb, wb, impulse, motor, (motor_code, limit_code)
    return va, wa, vb, wb, impulse, motor


def _clip_code(raw, bound):
    """Which side of [-bound, bound] jnp.clip(raw, -bound, bound) took: -1, 0 (inside), 1."""
    return jnp.where(raw > bound, 1, jnp.where(raw < -bound, -1, 0)).astype(jnp.int32)


def _s_joint_block_motor(va, wa, vb, wb, impulse, motor, c, ma, ia, mb, ib, max_motor):
    # Motor and point solved together (3x3), the motor impulse clamped to its budget
    # and the point re-solved with it fixed (see LunarParams.block_motor).
    ra, rb, k = c["ra"], c["rb"], c["k"]
    cdot1 = _s_relative_velocity(va, wa, ra, vb, wb, rb)
    x, y, z = _s_solve33(k, (cdot1[0], cdot1[1], wb - wa - c["speed"]), c["k_factors"])
    new = jnp.clip(motor - z, -max_motor, max_motor)
    dz = new - motor
    reduced = _s_solve22(
        k[0], k[1], k[3], (-cdot1[0] - dz * k[2], -cdot1[1] - dz * k[4]), c["k_det22"]
    )
    free = jnp.abs(motor - z) <= max_motor
    pxy = _s_where(free, (-x, -y), reduced)
    impulse = (impulse[0] + pxy[0], impulse[1] + pxy[1], impulse[2])
    va = _s_axpy(va, -ma, pxy)
    wa = wa - ia * (_s_cross(ra, pxy) + dz)
    vb = _s_axpy(vb, mb, pxy)
    wb = wb + ib * (_s_cross(rb, pxy) + dz)
    code = jnp.where(free, 0, jnp.where(motor - z > 0.0, 1, -1)).astype(jnp.int32)
    return va, wa, vb, wb, impulse, new, code


def _s_joint_motor(wa, wb, motor, c, ia, ib, max_motor):
    # b2RevoluteJoint's motor: angular only, torque budget dt * maxMotorTorque
    cdot = wb - wa - c["speed"]
    raw = motor - c["motor_mass"] * cdot
    new = jnp.clip(raw, -max_motor, max_motor)
    imp = new - motor
    return wa - ia * imp, wb + ib * imp, new, _clip_code(raw, max_motor)


def _s_joint_point_limit(va, wa, vb, wb, iz, c):
    """The impulse change (x, y, z) of the point and limit constraint, iz the limit's
    accumulated impulse; and whether the limit's impulse was clamped (int32 0/1)."""
    ra, rb, k = c["ra"], c["rb"], c["k"]
    cdot1 = _s_relative_velocity(va, wa, ra, vb, wb, rb)
    cdot2 = wb - wa
    x, y, z = _s_solve33(k, (cdot1[0], cdot1[1], cdot2), c["k_factors"])
    full = (-x, -y, -z)
    new_z = iz + full[2]
    state = c["limit_state"]
    clamp = jnp.where(state == LIMIT_LOWER, new_z < 0.0, new_z > 0.0)
    reduced = _s_solve22(
        k[0], k[1], k[3], (-cdot1[0] + iz * k[2], -cdot1[1] + iz * k[4]), c["k_det22"]
    )
    lim = _s_where(clamp, (reduced[0], reduced[1], -iz), full)
    pt = _s_solve22(k[0], k[1], k[3], (-cdot1[0], -cdot1[1]), c["k_det22"])
    zero = jnp.zeros_like(pt[0])
    active = state != LIMIT_INACTIVE
    return _s_where(active, lim, (pt[0], pt[1], zero)), (active & clamp).astype(jnp.int32)


def _s_joint_apply(va, wa, vb, wb, impulse, d, c, ma, ia, mb, ib):
    impulse = (impulse[0] + d[0], impulse[1] + d[1], impulse[2] + d[2])
    p = (d[0], d[1])
    va = _s_axpy(va, -ma, p)
    wa = wa - ia * (_s_cross(c["ra"], p) + d[2])
    vb = _s_axpy(vb, mb, p)
    wb = wb + ib * (_s_cross(c["rb"], p) + d[2])
    return va, wa, vb, wb, impulse


def _contact_consts(cc, leg, slot):
    """Scalars of one (leg, slot) manifold from `_contact_constraints`' dict."""
    pick = cc if leg is None else jax.tree.map(lambda x: x[leg] if jnp.ndim(x) else x, cc)
    g = jax.tree.map(lambda x: x[slot] if jnp.ndim(x) else x, pick)
    return dict(
        normal=(g["normal"][0], g["normal"][1]),
        tangent=(g["tangent"][0], g["tangent"][1]),
        rb=((g["rb"][0][0], g["rb"][0][1]), (g["rb"][1][0], g["rb"][1][1])),
        normal_mass=(g["normal_mass"][0], g["normal_mass"][1]),
        tangent_mass=(g["tangent_mass"][0], g["tangent_mass"][1]),
        k11=g["k11"],
        k12=g["k12"],
        k22=g["k22"],
        nm11=g["nm11"],
        nm12=g["nm12"],
        nm22=g["nm22"],
        block=g["block"],
        count=g["count"],
    )


def _s_contact_velocity(v, w, c, ni, ti, mb, ib, friction, codes=False):
    """One sequential-impulse pass over one manifold against the static ground.

    v (x, y), w []; c: `_contact_consts`; ni, ti (pt0, pt1). Returns v, w, ni, ti, and
    with codes=True also the branches its clamps took: (normal code, block-solver case)
    int32 [2] and the friction clamps' sides int32 [2] (0 for an inactive point)."""
    n, t, rb, count = c["normal"], c["tangent"], c["rb"], c["count"]
    # friction first
    new_ti = []
    friction_codes = []
    for j in range(2):
        active = j < count
        vt = _s_dot(_s_velocity_at(v, w, rb[j]), t)
        max_f = friction * ni[j]
        raw = ti[j] - c["tangent_mass"][j] * vt
        new = jnp.clip(raw, -max_f, max_f)
        friction_codes.append(jnp.where(active, _clip_code(raw, max_f), 0))
        lam = jnp.where(active, new - ti[j], 0.0)
        p = (lam * t[0], lam * t[1])
        v = _s_axpy(v, mb, p)
        w = w + ib * _s_cross(rb[j], p)
        new_ti.append(jnp.where(active, new, ti[j]))
    # normal, single point (also the reduced ill-conditioned case)
    vn = _s_dot(_s_velocity_at(v, w, rb[0]), n)
    new0 = jnp.maximum(ni[0] - c["normal_mass"][0] * vn, 0.0)
    single = count == 1
    lam = jnp.where(single, new0 - ni[0], 0.0)
    p = (lam * n[0], lam * n[1])
    v1 = _s_axpy(v, mb, p)
    w1 = w + ib * _s_cross(rb[0], p)
    # two-point block solver (b2ContactSolver's LCP cases)
    a0, a1 = ni
    k11, k12, k22 = c["k11"], c["k12"], c["k22"]
    b0 = _s_dot(_s_velocity_at(v, w, rb[0]), n) - (k11 * a0 + k12 * a1)
    b1 = _s_dot(_s_velocity_at(v, w, rb[1]), n) - (k12 * a0 + k22 * a1)
    x0 = -(c["nm11"] * b0 + c["nm12"] * b1)
    x1 = -(c["nm12"] * b0 + c["nm22"] * b1)
    case1 = (x0 >= 0.0) & (x1 >= 0.0)
    y0 = -c["normal_mass"][0] * b0
    case2 = (y0 >= 0.0) & (k12 * y0 + b1 >= 0.0)
    z1 = -c["normal_mass"][1] * b1
    case3 = (z1 >= 0.0) & (k12 * z1 + b0 >= 0.0)
    case4 = (b0 >= 0.0) & (b1 >= 0.0)
    sol0 = jnp.where(case1, x0, jnp.where(case2, y0, 0.0))
    sol1 = jnp.where(case1, x1, jnp.where(case2, 0.0, jnp.where(case3, z1, 0.0)))
    block = c["block"]
    blk = block & (case1 | case2 | case3 | case4)
    d0 = jnp.where(blk, sol0 - a0, 0.0)
    d1 = jnp.where(blk, sol1 - a1, 0.0)
    p0 = (d0 * n[0], d0 * n[1])
    p1 = (d1 * n[0], d1 * n[1])
    v2 = (v[0] + mb * (p0[0] + p1[0]), v[1] + mb * (p0[1] + p1[1]))
    w2 = w + ib * (_s_cross(rb[0], p0) + _s_cross(rb[1], p1))
    v = _s_where(block, v2, v1)
    w = jnp.where(block, w2, w1)
    n0 = jnp.where(block, jnp.where(blk, sol0, a0), jnp.where(single, new0, a0))
    n1 = jnp.where(block, jnp.where(blk, sol1, a1), a1)
    if not codes:
        return v, w, (n0, n1), tuple(new_ti)
    normal_code = (single & (ni[0] - c["normal_mass"][0] * vn < 0.0)).astype(jnp.int32)
    case = jnp.where(case1, 1, jnp.where(case2, 2, jnp.where(case3, 3, jnp.where(case4, 4, 5))))
    block_code = jnp.where(block, case, 0).astype(jnp.int32)
    return v, w, (n0, n1), tuple(new_ti), (normal_code, block_code), tuple(friction_codes)


def _segment(i, fn, *args):
    """fn(*args), as its own XLA computation on CPU.

    A sweep is a long chain of dependent scalar updates. XLA's CPU fusion gives every
    carried output its own loop fusion and recomputes the shared chain inside each
    (about 11k fused ops per sweep for about 1k distinct ones, so the sweeps were
    compute-bound on recomputation). A conditional on the (unbatched, always true) loop
    counter is a boundary fusion cannot cross, so each constraint's results are
    materialised once: 11.4k -> 6.4k fused ops per sweep, 1.9x the env steps/s of the
    whole step at 1024 envs (4.6k -> 8.8k, both measured side by side under the same
    load). On GPU a conditional costs a device-to-host sync and XLA's GPU fusion weighs
    duplication itself, so there fn is inlined."""
    if jax.default_backend() != "cpu":
        return fn(*args)
    shapes = jax.eval_shape(fn, *args)

    def skip(_):
        return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    return jax.lax.cond(i >= 0, lambda a: fn(*a), skip, args)


def _pairs(a):
    """[2, N_SLOTS, 2] array -> nested tuples of scalars [leg][slot] (pt0, pt1)."""
    return tuple(
        tuple((a[leg, slot, 0], a[leg, slot, 1]) for slot in range(N_SLOTS)) for leg in range(2)
    )


def _sweep_consts(jc, cc):
    """The sweeps' constants as scalars: (joints, (ma, ia, mb, ib), mans), joints the
    two `_joint_consts`, mans [leg][slot] `_contact_consts` (None without contacts)."""
    joints = [_joint_consts(jc, j) for j in range(2)]
    mans = (
        None
        if cc is None
        else [[_contact_consts(cc, leg, slot) for slot in range(N_SLOTS)] for leg in range(2)]
    )
    return joints, (jc["ma"], jc["ia"], jc["mb"], jc["ib"]), mans


def _sweep_functions(jc, max_motor, block, cc, friction):
    """One sweep of the two joints, and one of joints then contacts, on a flat carry.

    The carry is (bodies, impulses): bodies the 9 velocity scalars ((vx, vy), w) of
    hull, leg 0, leg 1; impulses the joints' (x, y, z) and motor impulses and, for the
    full sweep, the contacts' normal and tangent impulses [leg][slot] (pt0, pt1).
    Each function is sweep(i, carry, codes=False) -> carry, or (carry, codes) with
    codes=True: the branch every clamp took, as int32 scalars in a flat tuple, and the
    friction clamps' sides apart (see `_affine_sweeps`)."""
    joints, masses, mans = _sweep_consts(jc, cc)
    return _scalar_sweep_functions(joints, masses, max_motor, block, mans, friction)


def _scalar_sweep_functions(joints, masses, max_motor, block, mans, friction, segment=_segment):
    """`_sweep_functions` on constants already in scalars (`_sweep_consts`); `segment`
    is `_segment` or, inside a GPU kernel, a plain call (see `lunar_kernel`)."""
    ma, ia, mb, ib = masses

    def joint_sweep(i, carry, codes=False):
        (va, wa, vb0, wb0, vb1, wb1), (jimp, motor) = carry
        legs_v, legs_w = [vb0, vb1], [wb0, wb1]
        jimp, motor = list(jimp), list(motor)
        found = []
        for j in (1, 0):  # Box2D's island order: the joint of leg 1 first
            out = _s_joint_velocity(
                va, wa, legs_v[j], legs_w[j], jimp[j], motor[j], joints[j],
                ma, ia, mb, ib, max_motor, block=block, segment=functools.partial(segment, i),
                codes=codes,
            )  # fmt: skip
            va, wa, legs_v[j], legs_w[j], jimp[j], motor[j] = out[:6]
            if codes:
                found.extend(out[6])
        bodies = (va, wa, legs_v[0], legs_w[0], legs_v[1], legs_w[1])
        carry = (bodies, (tuple(jimp), tuple(motor)))
        return (carry, (tuple(found), ())) if codes else carry

    def full_sweep(i, carry, codes=False):
        bodies, (jimp, motor, ni, ti) = carry
        out = joint_sweep(i, (bodies, (jimp, motor)), codes)
        (bodies, (jimp, motor)), (found, friction_found) = out if codes else (out, ((), ()))
        bodies = list(bodies)
        ni, ti = [list(x) for x in ni], [list(x) for x in ti]
        found, friction_found = list(found), list(friction_found)
        for leg in range(2):
            v, wl = bodies[2 + 2 * leg], bodies[3 + 2 * leg]
            for slot in range(N_SLOTS):
                res = segment(
                    i, functools.partial(_s_contact_velocity, codes=codes),
                    v, wl, mans[leg][slot], ni[leg][slot], ti[leg][slot], mb, ib, friction,
                )  # fmt: skip
                v, wl, ni[leg][slot], ti[leg][slot] = res[:4]
                if codes:
                    found.extend(res[4])
                    friction_found.extend(res[5])
            bodies[2 + 2 * leg], bodies[3 + 2 * leg] = v, wl
        ni = tuple(tuple(x) for x in ni)
        ti = tuple(tuple(x) for x in ti)
        carry = (tuple(bodies), (jimp, motor, ni, ti))
        return (carry, (tuple(found), tuple(friction_found))) if codes else carry

    return joint_sweep, full_sweep


def _velocity_sweeps(
    vel,
    w,
    impulse,
    motor_impulse,
    jc,
    max_motor,
    n_joint_only,
    contacts,
    unroll,
    affine=False,
    compact=True,
    kernel=None,
):
    """Box2D's velocity iterations: `n_joint_only` sweeps of the two joints, then (if
    `contacts` = (cc, ni, ti, friction, n_full)) `n_full` sweeps of joints then contacts.

    vel [3, 2], w [3], impulse [2, 3], motor_impulse [2]; cc per (leg, slot), ni/ti
    [2, 2, 2]. With `affine`, each run of sweeps goes through `_affine_sweeps` where its
    clamps hold (the same sweeps in closed form), and the sequential sweeps otherwise.
    With `compact` (and contacts, on a CPU), a batch sweeps its envs' empty contact slots
    only where some slot has points (`_contact_compacted_solver`). With `kernel` =
    (block, interpret) (`_kernel_setting`), and not `affine`, a batch runs the sweeps
    in one Pallas kernel (`lunar_kernel.velocity_sweeps`).
    Returns (vel, w, impulse, motor_impulse, ni, ti), closed_form []: ni/ti None
    without contacts, closed_form whether the closed form was used."""
    block = bool(jc["block_motor"])
    arrays = {k: v for k, v in jc.items() if k != "block_motor"}
    if contacts is None:
        cc, ni, ti, friction, n_full = None, None, None, None, 0
    else:
        cc, ni, ti, friction, n_full = contacts
    static = (block, int(n_joint_only), int(n_full), cc is None, unroll)
    args = (vel, w, impulse, motor_impulse, arrays, max_motor, cc, ni, ti, friction)
    if affine and max(n_joint_only, n_full) >= AFFINE_MIN_SWEEPS:
        return _affine_solver(static)(*args)
    if kernel is not None:
        from . import lunar_kernel

        return lunar_kernel.velocity_sweeps(static, *kernel, *args), jnp.zeros((), bool)
    if compact and cc is not None and n_full > 0 and jax.default_backend() == "cpu":
        # on a GPU the contacts widen the sweeps without deepening them, and a loop
        # over gathered chunks would cost a host sync per trip
        return _contact_compacted_solver(static)(*args), jnp.zeros((), bool)
    return _sequential_sweeps(static, *args), jnp.zeros((), bool)


def _carry_in(vel, w, impulse, motor_impulse):
    bodies = (
        (vel[0, 0], vel[0, 1]), w[0],
        (vel[1, 0], vel[1, 1]), w[1],
        (vel[2, 0], vel[2, 1]), w[2],
    )  # fmt: skip
    jimp = tuple((impulse[j, 0], impulse[j, 1], impulse[j, 2]) for j in range(2))
    return bodies, jimp, (motor_impulse[0], motor_impulse[1])


def _carry_out(bodies, jimp, motor, ni, ti):
    va, wa, vb0, wb0, vb1, wb1 = bodies
    vel = jnp.asarray([list(va), list(vb0), list(vb1)], F32)
    w = jnp.stack([wa, wb0, wb1])
    impulse = jnp.asarray([list(x) for x in jimp], F32)
    motor_impulse = jnp.stack(list(motor))
    if ni is not None:
        ni = jnp.asarray([[list(p) for p in leg] for leg in ni], F32)
        ti = jnp.asarray([[list(p) for p in leg] for leg in ti], F32)
    return vel, w, impulse, motor_impulse, ni, ti


def _sequential_sweeps(static, vel, w, impulse, motor_impulse, jc, max_motor, cc, ni, ti, friction):
    """The sweeps one after another, as Box2D runs them (see `_velocity_sweeps`)."""
    block, n_joint_only, n_full, no_contacts, unroll = static
    joint_sweep, full_sweep = _sweep_functions(jc, max_motor, block, cc, friction)
    bodies, jimp, motor = _carry_in(vel, w, impulse, motor_impulse)
    bodies, (jimp, motor) = _loop(n_joint_only, joint_sweep, (bodies, (jimp, motor)), unroll)
    if no_contacts:
        return _carry_out(bodies, jimp, motor, None, None)
    carry = (bodies, (jimp, motor, _pairs(ni), _pairs(ti)))
    bodies, (jimp, motor, ni, ti) = _loop(n_full, full_sweep, carry, unroll)
    return _carry_out(bodies, jimp, motor, ni, ti)


def _broadcast_unbatched(axis_size, in_batched, args):
    """A custom_vmap rule's args with every unbatched leaf given the batch axis."""
    return jax.tree.map(
        lambda x, batched: x if batched else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))),
        args,
        tuple(in_batched),
    )


def _gathering_solver(single, first, full, needs_full, chunk=gather_chunk):
    """A function that is `single` for one env and, under vmap, runs `first` on every
    env and `full` only on the envs where `needs_full(args, first's result)`, gathered
    `chunk(batch)` at a time (`redo_in_chunks`). first and full return the same tree."""
    from jax.custom_batching import custom_vmap

    solve = custom_vmap(single)

    @solve.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = _broadcast_unbatched(axis_size, in_batched, args)
        out = jax.vmap(first)(*args)
        out = redo_in_chunks(out, full, args, needs_full(args, out), chunk(axis_size))
        return out, jax.tree.map(lambda _: True, out)

    return solve


@functools.cache
def _contact_compacted_solver(static):
    """`_sequential_sweeps` for a batch in which most envs touch nothing.

    A manifold slot without points changes no velocity or impulse (its impulses are
    masked to 0 and added as exact zeros), so for an env whose slots are all empty the
    full sweeps are the joint-only sweeps, to the bit. Under vmap every env takes the
    joint-only sweeps (a third of a full sweep's arithmetic) and the envs with contact
    points are gathered (`gather_chunk`) and swept in full. For one env: a
    conditional."""
    block, n_joint_only, n_full, _, unroll = static
    air_static = (block, n_joint_only + n_full, 0, True, unroll)

    def air(vel, w, impulse, motor_impulse, jc, max_motor, cc, ni, ti, friction):
        out = _sequential_sweeps(air_static, vel, w, impulse, motor_impulse, jc, max_motor,
                                 None, None, None, None)  # fmt: skip
        return (*out[:4], ni, ti)

    def full(*args):
        return _sequential_sweeps(static, *args)

    def touching(cc):
        return jnp.any(cc["count"] > 0)

    def single(*args):
        return jax.lax.cond(touching(args[6]), full, air, *args)

    return _gathering_solver(single, air, full, lambda args, _: jax.vmap(touching)(args[6]))


# ------------------------------------------------------- the sweeps in closed form
#
# While no clamp changes branch, a sweep is an affine map of the nine body velocities:
# every constraint adds an impulse that is linear in the velocities it sees (the
# clamped ones add nothing once their accumulated impulse sits on its bound), and
# the accumulated impulses grow by amounts linear in the velocities. So after two
# sequential sweeps (the second with the same branches as the third, so that every
# clamped impulse is on its bound), the remaining m sweeps, in increments about the
# second sweep's state (w = v - v2), are u_m = A^m u and p_m = p2 + C' (A^0 + ... +
# A^(m-1)) u, with u = (0, 1), A the sweep's 10 x 10 augmented matrix (its
# linearisation, exact for an affine map, with the third sweep's increment as its
# offset column), formed by repeated squaring in about 2 log2(m) products instead of
# m dependent sweeps. The
# branches are checked by sweeping again from the states after 2^k-ish sweeps (every
# intermediate power is at hand) and after the last; an env whose branches changed,
# or whose friction is at its bound (the tangent impulse then follows the previous
# sweep's normal impulse: not a function of the velocities alone), is swept again
# sequentially. Under vmap the batch rule gathers those envs into fixed-size chunks
# so only they pay for the sequential sweeps.

AFFINE_MIN_SWEEPS = 8
_N_VEL = 9


def _flat(tree):
    return jnp.stack([jnp.asarray(x, F32) for x in jax.tree.leaves(tree)])


def _unflat(vector, like):
    leaves, treedef = jax.tree.flatten(like)
    return jax.tree.unflatten(treedef, [vector[i] for i in range(len(leaves))])


def _affine_sweeps(sweep, carry, n):
    """n sweeps of `sweep` from `carry` in closed form where its clamps hold.

    sweep: one of `_sweep_functions`' functions; carry (bodies, impulses). Returns
    (carry after n sweeps, ok []): ok False where some clamp changed branch or a
    friction clamp is active, and the result must come from the sequential sweeps."""
    # Outside a loop the sweeps' `_segment` predicates would be constants, and XLA
    # inlines a conditional with a constant predicate: the fusion barriers would go and
    # the fused sweeps recompute their chains (measured: 26 ms against 0.2 ms for two
    # sweeps at 256 envs). An index XLA cannot fold keeps them.
    index = [jax.lax.optimization_barrier(jnp.asarray(k, jnp.int32)) for k in range(4)]
    x1 = sweep(index[0], carry)
    x2, (codes_2, _) = sweep(index[1], x1, codes=True)
    bodies2, imp2 = x2
    v2, p2 = _flat(bodies2), _flat(imp2)

    def one(v):
        (bodies, imp), found = sweep(index[2], (_unflat(v, bodies2), imp2), codes=True)
        return (_flat(bodies), _flat(imp) - p2), found

    (v3, dp3), linear, (codes_3, friction_3) = jax.linearize(one, v2, has_aux=True)
    cols_v, cols_p = jax.vmap(linear)(jnp.eye(_N_VEL, dtype=F32))  # [9 in, 9 out], [9, P]
    # In increments about the second sweep's state (w = v - v2, q = p - p2) the map is
    # w' = A w + d, q' = q + C w + dp3, with d = v3 - v2 and dp3 straight from the
    # third sweep. Written about the origin instead (offset b = v3 - A v2), the
    # rounding of b, the difference of two large terms, is summed over every power:
    # 2.2e-3 of free-flight error against Box2D, beyond the replay test's 1e-3.
    a = cols_v.T
    c = cols_p.T
    d = v3 - v2
    a_hat = jnp.zeros((_N_VEL + 1, _N_VEL + 1), F32)
    a_hat = a_hat.at[:_N_VEL, :_N_VEL].set(a).at[:_N_VEL, _N_VEL].set(d).at[_N_VEL, _N_VEL].set(1.0)
    c_hat = jnp.concatenate([c, dp3[:, None]], axis=1)  # [P, 10]
    u2 = jnp.zeros((_N_VEL + 1,), F32).at[_N_VEL].set(1.0)  # (w, 1) with w = 0

    # m = n - 2 sweeps by binary powers: (power, sum of lower powers) for a = 1, then
    # a -> 2a (and 2a + 1) along m's bits; each intermediate a is a checkpoint.
    m = n - 2
    power, total = a_hat, jnp.eye(_N_VEL + 1, dtype=F32)
    checkpoints = []
    for bit in bin(m)[3:]:
        total = total + power @ total
        power = power @ power
        if bit == "1":
            total = total + power
            power = a_hat @ power
        checkpoints.append((power @ u2, total @ u2))
    u = jnp.stack([cp[0] for cp in checkpoints])  # [K, 10]
    s = jnp.stack([cp[1] for cp in checkpoints])
    vs = v2[None, :] + u[:, :_N_VEL]
    ps = p2[None, :] + s @ c_hat.T  # [K, P]

    def recheck(v, p):
        _, (found, friction_found) = sweep(
            index[3], (_unflat(v, bodies2), _unflat(p, imp2)), codes=True
        )
        return jnp.stack(found), jnp.stack(friction_found) if friction_found else jnp.zeros(0)

    found_k, _ = jax.vmap(recheck)(vs, ps)
    held = jnp.stack(codes_3)
    ok = jnp.all(jnp.stack(codes_2) == held) & jnp.all(found_k == held[None, :])
    if friction_3:
        ok = ok & jnp.all(jnp.stack(friction_3) == 0)
    ok = ok & jnp.all(jnp.isfinite(vs[-1])) & jnp.all(jnp.isfinite(ps[-1]))
    return (_unflat(vs[-1], bodies2), _unflat(ps[-1], imp2)), ok


def _affine_velocity_sweeps(
    static, vel, w, impulse, motor_impulse, jc, max_motor, cc, ni, ti, friction
):
    """`_sequential_sweeps`' result from `_affine_sweeps` (per phase), and whether it
    holds for this env."""
    block, n_joint_only, n_full, no_contacts, unroll = static
    joint_sweep, full_sweep = _sweep_functions(jc, max_motor, block, cc, friction)
    bodies, jimp, motor = _carry_in(vel, w, impulse, motor_impulse)
    ok = jnp.ones((), bool)

    def phase(sweep, carry, n):
        if n >= AFFINE_MIN_SWEEPS:
            return _affine_sweeps(sweep, carry, n)
        return _loop(n, sweep, carry, unroll), jnp.ones((), bool)

    (bodies, (jimp, motor)), ok_j = phase(joint_sweep, (bodies, (jimp, motor)), n_joint_only)
    ok = ok & ok_j
    if no_contacts:
        return _carry_out(bodies, jimp, motor, None, None), ok
    carry = (bodies, (jimp, motor, _pairs(ni), _pairs(ti)))
    (bodies, (jimp, motor, ni, ti)), ok_f = phase(full_sweep, carry, n_full)
    return _carry_out(bodies, jimp, motor, ni, ti), ok & ok_f


@functools.cache
def _affine_solver(static):
    """The velocity sweeps as one function with its own batching rule.

    For one env: the closed form where it holds, else the sequential sweeps (a
    conditional). For a batch (vmap): the closed form for every env, then the envs
    where it does not hold gathered, an eighth of the batch (at least 64) at a time,
    and swept sequentially, so a batch pays for the sequential sweeps only in
    proportion to those envs. Returns (sweeps' result, ok)."""

    def fast(*args):
        return _affine_velocity_sweeps(static, *args)

    def slow(*args):  # ok stays False where the sequential sweeps were taken
        return _sequential_sweeps(static, *args), jnp.zeros((), bool)

    def single(*args):
        out, ok = fast(*args)
        return jax.lax.cond(ok, lambda: out, lambda: slow(*args)[0]), ok

    return _gathering_solver(single, fast, slow, lambda _, out: ~out[1], lambda b: max(64, b // 8))


# Position iterations on scalars, for the same reason as the velocity sweeps.


def _s_rot(c, s, v):
    return (c * v[0] - s * v[1], s * v[0] + c * v[1])


def _position_consts(m, leg, slot):
    """Scalars of one (leg, slot) manifold for the position solver (leg None: m has
    no leg axis)."""
    pick = m if leg is None else jax.tree.map(lambda x: x[leg], m)
    g = jax.tree.map(lambda x: x[slot], pick)
    return dict(
        count=g["count"],
        face_b=g["face_b"],
        local_normal=(g["local_normal"][0], g["local_normal"][1]),
        local_point=(g["local_point"][0], g["local_point"][1]),
        points=((g["points"][0][0], g["points"][0][1]), (g["points"][1][0], g["points"][1][1])),
    )


def _s_contact_position(com, ang, c, mb, ib, baumgarte, min_sep):
    """One position pass over one leg manifold (b2PositionSolverManifold, static A).

    com (x, y), ang []; c: `_position_consts`; min_sep [] running minimum. The leg's
    centre of mass is its origin. Returns com, ang, min_sep."""
    ln, lp, fb = c["local_normal"], c["local_point"], c["face_b"]
    for j in range(2):
        active = j < c["count"]
        cs, sn = jnp.cos(ang), jnp.sin(ang)
        pt = c["points"][j]
        r = _s_rot(cs, sn, pt)
        a_clip = (com[0] + r[0], com[1] + r[1])
        a_sep = _s_dot((a_clip[0] - lp[0], a_clip[1] - lp[1]), ln) - TOTAL_RADIUS
        b_normal = _s_rot(cs, sn, ln)
        rp = _s_rot(cs, sn, lp)
        b_plane = (com[0] + rp[0], com[1] + rp[1])
        b_sep = _s_dot((pt[0] - b_plane[0], pt[1] - b_plane[1]), b_normal) - TOTAL_RADIUS
        normal = _s_where(fb, (-b_normal[0], -b_normal[1]), ln)
        point = _s_where(fb, pt, a_clip)
        sep = jnp.where(fb, b_sep, a_sep)
        rb = (point[0] - com[0], point[1] - com[1])
        min_sep = jnp.where(active, jnp.minimum(min_sep, sep), min_sep)
        corr = jnp.clip(baumgarte * (sep + LINEAR_SLOP), -MAX_LINEAR_CORRECTION, 0.0)
        rnb = _s_cross(rb, normal)
        k = mb + ib * rnb * rnb
        impulse = jnp.where(active, _safe_div(-corr, k), 0.0)
        p = (impulse * normal[0], impulse * normal[1])
        com = _s_axpy(com, mb, p)
        ang = ang + ib * _s_cross(rb, p)
    return com, ang, min_sep


def _joint_position_consts(params, limit_state, motor_mass):
    """Per joint: reference angle, limits, leg anchor, limit state, motor mass."""
    anchor_b, lower, upper, _ = _joint_frames(params)
    ref = joint_reference_angles(params)
    lc = _hull_local_center(params)
    return dict(
        hull_arm=(-lc[0], -lc[1]),
        joints=[
            dict(
                ref=ref[j],
                lower=lower[j],
                upper=upper[j],
                anchor=(anchor_b[j, 0], anchor_b[j, 1]),
                state=limit_state[j],
                motor_mass=motor_mass[j],
            )
            for j in range(2)
        ],
    )


def _s_joint_position(ca, aa, cb, ab, c, hull_arm, ma, ia, mb, ib):
    """One revolute joint's position pass on scalars: limit, then point.

    ca, cb (x, y) centres of hull and leg, aa, ab [] angles; c: one joint of
    `_joint_position_consts`. Returns ca, aa, cb, ab, okay []."""
    state = c["state"]
    angle = ab - aa - c["ref"]
    c_low = angle - c["lower"]
    c_up = angle - c["upper"]
    corr = jnp.where(
        state == LIMIT_LOWER,
        jnp.clip(c_low + ANGULAR_SLOP, -MAX_ANGULAR_CORRECTION, 0.0),
        jnp.clip(c_up - ANGULAR_SLOP, 0.0, MAX_ANGULAR_CORRECTION),
    )
    ang_err = jnp.where(state == LIMIT_LOWER, -c_low, jnp.where(state == LIMIT_UPPER, c_up, 0.0))
    limit_imp = jnp.where(state != LIMIT_INACTIVE, -c["motor_mass"] * corr, 0.0)
    aa = aa - ia * limit_imp
    ab = ab + ib * limit_imp
    ra = _s_rot(jnp.cos(aa), jnp.sin(aa), hull_arm)
    rb = _s_rot(jnp.cos(ab), jnp.sin(ab), c["anchor"])
    cvec = (cb[0] + rb[0] - ca[0] - ra[0], cb[1] + rb[1] - ca[1] - ra[1])
    pos_err = jnp.sqrt(_s_dot(cvec, cvec))
    k11 = ma + mb + ia * ra[1] ** 2 + ib * rb[1] ** 2
    k12 = -ia * ra[0] * ra[1] - ib * rb[0] * rb[1]
    k22 = ma + mb + ia * ra[0] ** 2 + ib * rb[0] ** 2
    x, y = _s_solve22(k11, k12, k22, cvec)
    imp = (-x, -y)
    ca = _s_axpy(ca, -ma, imp)
    aa = aa - ia * _s_cross(ra, imp)
    cb = _s_axpy(cb, mb, imp)
    ab = ab + ib * _s_cross(rb, imp)
    okay = (pos_err <= LINEAR_SLOP) & (ang_err <= ANGULAR_SLOP)
    return ca, aa, cb, ab, okay


def _position_iterations(com, ang, jp, mans, ma, ia, mb, ib, n, unroll=1):
    """Box2D's position iterations with its early exit: contacts (if `mans`, per leg a
    list of `_position_consts`), then the joints (leg 1's first), until contacts are
    within 3 slops and joints within their slops, at most n passes; the exit is tested
    every `unroll` passes (a pass after the exit leaves the bodies unchanged).

    com [3, 2], ang [3]. Returns com, ang, solved []."""
    bodies = _position_carry_in(com, ang)
    one_pass = _position_pass(jp, mans, ma, ia, mb, ib)
    bodies, solved = _loop_until_done(n, one_pass, (bodies, jnp.zeros((), bool)), unroll)
    com, ang = _position_carry_out(bodies)
    return com, ang, solved


def _position_carry_in(com, ang):
    """com [3, 2], ang [3] -> per body ((x, y), angle) scalars."""
    return tuple(((com[b, 0], com[b, 1]), ang[b]) for b in range(3))


def _position_carry_out(bodies):
    com = jnp.asarray([list(b[0]) for b in bodies], F32)
    ang = jnp.stack([b[1] for b in bodies])
    return com, ang


def _position_pass(jp, mans, ma, ia, mb, ib):
    """One of Box2D's position passes, one_pass(i, (bodies, done)) -> (bodies, done)
    on `_position_carry_in` scalars: contacts (if `mans`), then the joints (leg 1's
    first); an env already done keeps its bodies."""

    def one_pass(_, carry):
        bodies, done = carry
        new = list(bodies)
        min_sep = jnp.zeros((), F32)
        if mans is not None:
            for leg in range(2):
                c, a = new[1 + leg]
                for man in mans[leg]:
                    c, a, min_sep = _s_contact_position(c, a, man, mb, ib, BAUMGARTE, min_sep)
                new[1 + leg] = (c, a)
        okay = min_sep >= -3.0 * LINEAR_SLOP
        for j in (1, 0):
            (ca, aa), (cb, ab) = new[0], new[1 + j]
            ca, aa, cb, ab, ok = _s_joint_position(
                ca, aa, cb, ab, jp["joints"][j], jp["hull_arm"], ma, ia, mb, ib
            )
            new[0], new[1 + j] = (ca, aa), (cb, ab)
            okay = okay & ok
        kept = tuple(
            (_s_where(done, old[0], nw[0]), jnp.where(done, old[1], nw[1]))
            for old, nw in zip(bodies, new, strict=True)
        )
        return kept, done | okay

    return one_pass


POSITION_FIRST_PASSES = 4


def _solve_positions(com, ang, jp, mans, ma, ia, mb, ib, n, unroll, compact, kernel=None):
    """`_position_iterations`: with `kernel` (`_kernel_setting`) in one Pallas kernel per
    batch (`lunar_kernel.position_iterations`), else on a CPU under vmap (`compact`)
    through `_compacted_position_solver` (same results per env)."""
    if kernel is not None:
        from . import lunar_kernel

        return lunar_kernel.position_iterations(n, *kernel, com, ang, jp, mans, ma, ia, mb, ib)
    if compact and mans is not None and n > POSITION_FIRST_PASSES:
        if jax.default_backend() == "cpu":
            return _compacted_position_solver(n)(com, ang, jp, mans, ma, ia, mb, ib)
    return _position_iterations(com, ang, jp, mans, ma, ia, mb, ib, n, unroll)


@functools.cache
def _compacted_position_solver(n):
    """Box2D's position iterations for a batch whose envs mostly finish in a few passes.

    Under vmap the early exit waits for the batch's slowest env: one lander pressed into
    the ground made every env of the batch run up to n passes of joints and contacts.
    Here every env first runs at most `POSITION_FIRST_PASSES` passes of its joints alone
    (an empty contact slot moves nothing, to the bit); the envs with contact points, and
    those not solved by then, are gathered (`gather_chunk`) and run Box2D's passes from
    the start. For one env: `_position_iterations` itself."""

    def full(com, ang, jp, mans, ma, ia, mb, ib):
        return _position_iterations(com, ang, jp, mans, ma, ia, mb, ib, n)

    def joints_first(com, ang, jp, mans, ma, ia, mb, ib):
        return _position_iterations(com, ang, jp, None, ma, ia, mb, ib, POSITION_FIRST_PASSES)

    def touching(mans):
        return jnp.any(jnp.stack([man["count"] > 0 for leg in mans for man in leg]))

    def needs_full(args, out):
        return jax.vmap(touching)(args[3]) | ~out[2]

    return _gathering_solver(full, joints_first, full, needs_full)


# ----------------------------------------------------------------------------- the step


def _loop_until_done(n, body, init, unroll=1):
    """Up to n calls of body(i, carry) while carry[-1] (a done flag) is False.

    Box2D leaves its position iterations as soon as the constraints are solved; under
    vmap the batch loops until every env is done (finished envs are masked by body).
    With `unroll` = k > 1 each loop trip makes k calls and the flag is tested between
    trips: body must leave a done carry unchanged (it does: it masks by the flag), and
    calls past n are masked here, so the result is the same as for k = 1. (On a GPU a
    trip of a data-dependent loop waits for the host to read its predicate.)"""
    if n == 0:
        return init
    k = max(1, min(int(unroll), n))

    def cond(ic):
        i, carry = ic
        return (i < n) & ~carry[-1]

    def step_fn(ic):
        i, carry = ic
        if k == 1:
            return i + 1, body(i, carry)
        for _ in range(k):
            new = body(i, carry)
            if n % k:  # the last trip may run past n: keep the carry there
                within = i < n
                new = jax.tree.map(lambda a, b, w=within: jnp.where(w, a, b), new, carry)
            carry, i = new, i + 1
        return i, carry

    return jax.lax.while_loop(cond, step_fn, (jnp.zeros((), jnp.int32), init))[1]


def _loop(n, body, init, unroll):
    """n calls of body(i, carry): unrolled in Python when `unroll` is True, else a
    fori_loop whose body holds `unroll` (an int >= 1; False = 1) consecutive calls."""
    if n == 0:
        return init
    if unroll is True:
        x = init
        for i in range(n):
            x = body(i, x)
        return x
    return jax.lax.fori_loop(0, n, body, init, unroll=max(1, min(int(unroll), n)))


def _kernel_setting(params):
    """(block, interpret) when `params` run the solver loops as Pallas kernels
    (`LunarParams.solver_kernel`, resolved for the backend being traced for), else None."""
    from . import lunar_kernel

    mode = lunar_kernel.kernel_mode(params)
    return None if mode is None else (int(params.kernel_block), mode == "interpret")


def _step_in_air(bodies, mem, params, vel_iters, pos_iters, unroll):
    """`step` for a world whose bodies cannot reach the ground: joints only."""
    dt = jnp.asarray(params.dt, F32)
    inv_m, inv_i = mass_props(params)
    _, lower, upper, speed = _joint_frames(params)
    g = _v(jnp.asarray(params.gravity_x, F32), jnp.asarray(params.gravity_y, F32))
    vel = bodies.vel + dt * g[None, :]
    w = bodies.angvel
    vel, w, impulse, motor_impulse, new_state, motor_mass, jc = _joints_init(
        bodies, mem, vel, w, params, inv_m, inv_i, lower, upper, speed
    )
    ma, ia, mb, ib = inv_m[0], inv_i[0], inv_m[1], inv_i[1]
    max_motor = dt * jnp.asarray(params.motor_torque, F32)

    kernel = _kernel_setting(params)
    (vel, w, impulse, motor_impulse, _, _), closed_form = _velocity_sweeps(
        vel, w, impulse, motor_impulse, jc, max_motor, vel_iters, None, unroll,
        params.closed_form_sweeps, kernel=kernel,
    )  # fmt: skip
    vel, w, com, ang = _integrate(bodies, vel, w, dt)

    jp = _joint_position_consts(params, new_state, motor_mass)
    com, ang, solved = _solve_positions(
        com, ang, jp, None, ma, ia, mb, ib, pos_iters, params.position_unroll, False, kernel
    )
    vel, w, sleep_time, asleep = _sleep(vel, w, mem.sleep_time, solved, dt)
    new_mem = mem.replace(
        joint_impulse=impulse,
        motor_impulse=motor_impulse,
        limit_state=new_state,
        sleep_time=sleep_time,
        awake=~asleep,
        closed_form=closed_form if params.closed_form_sweeps else None,
    )
    return Bodies(com=com, angle=ang, vel=vel, angvel=w), new_mem


def _joints_init(bodies, mem, vel, w, params, inv_m, inv_i, lower, upper, speed):
    """Joint limit states, effective masses and warm start (b2RevoluteJoint)."""
    ra, rb = _joint_arms(bodies.angle[0], bodies.angle[1:], params)  # ra [2], rb [2, 2]
    ma, ia, mb, ib = inv_m[0], inv_i[0], inv_m[1], inv_i[1]
    k = _joint_mass(ra[None, :], rb, ma, ia, mb, ib)
    joint_angle = bodies.angle[1:] - bodies.angle[0] - joint_reference_angles(params)
    new_state = jnp.where(
        joint_angle <= lower,
        LIMIT_LOWER,
        jnp.where(joint_angle >= upper, LIMIT_UPPER, LIMIT_INACTIVE),
    ).astype(jnp.int32)
    impulse = mem.joint_impulse
    keep_z = (new_state == mem.limit_state) & (new_state != LIMIT_INACTIVE)
    impulse = impulse.at[:, 2].set(jnp.where(keep_z, impulse[:, 2], 0.0))
    motor_impulse = mem.motor_impulse
    motor_mass = _safe_div(1.0, ia + ib) * jnp.ones((2,), F32)
    for j in range(2):
        p = impulse[j, :2]
        vel = vel.at[0].add(-ma * p)
        w = w.at[0].add(-ia * (_cross(ra, p) + motor_impulse[j] + impulse[j, 2]))
        vel = vel.at[1 + j].add(mb * p)
        w = w.at[1 + j].add(ib * (_cross(rb[j], p) + motor_impulse[j] + impulse[j, 2]))
    jc = dict(
        ra=jnp.stack([ra, ra]),
        rb=rb,
        ma=ma,
        ia=ia,
        mb=mb,
        ib=ib,
        k=k,
        limit_state=new_state,
        speed=speed,
        motor_mass=motor_mass,
        block_motor=params.block_motor,
    )
    return vel, w, impulse, motor_impulse, new_state, motor_mass, jc


def _integrate(bodies, vel, w, dt):
    """Positions from velocities, with Box2D's per-step translation/rotation caps."""
    trans = dt * vel
    t2 = _dot(trans, trans)
    vel = jnp.where(
        (t2 > MAX_TRANSLATION**2)[:, None],
        vel * (MAX_TRANSLATION / jnp.sqrt(jnp.maximum(t2, 1e-12)))[:, None],
        vel,
    )
    rot = dt * w
    w = jnp.where(rot * rot > MAX_ROTATION**2, w * (MAX_ROTATION / jnp.abs(rot)), w)
    return vel, w, bodies.com + dt * vel, bodies.angle + dt * w


def _sleep(vel, w, sleep_time, position_solved, dt):
    """Box2D's island sleep rule; a sleeping island has zero velocities."""
    slow = (w * w <= ANGULAR_SLEEP_TOLERANCE**2) & (_dot(vel, vel) <= LINEAR_SLEEP_TOLERANCE**2)
    sleep_time = jnp.where(slow, sleep_time + dt, 0.0)
    asleep = (jnp.min(sleep_time) >= TIME_TO_SLEEP) & position_solved
    vel = jnp.where(asleep, 0.0, vel)
    w = jnp.where(asleep, 0.0, w)
    sleep_time = jnp.where(asleep, 0.0, sleep_time)
    return vel, w, sleep_time, asleep


def step(
    bodies,
    mem,
    terrain,
    params,
    velocity_iterations=None,
    position_iterations=None,
    with_contacts=True,
):
    """One Box2D world step of dt. Returns (bodies, memory).

    with_contacts=False (static) skips the ground entirely (narrow phase, contact
    constraints, continuous collision): valid only while no body can be within reach
    of the terrain, as in reset's own step, high above it."""
    dt = jnp.asarray(params.dt, F32)
    vel_iters = params.velocity_iterations if velocity_iterations is None else velocity_iterations
    pos_iters = params.position_iterations if position_iterations is None else position_iterations
    unroll = True if params.unroll_loops else params.sweep_unroll
    inv_m, inv_i = mass_props(params)
    friction = jnp.sqrt(jnp.asarray(params.leg_friction * params.ground_friction, F32))
    anchor_b, lower, upper, speed = _joint_frames(params)
    del anchor_b

    # 1. narrow phase on the positions the previous step left; events
    if not with_contacts:
        return _step_in_air(bodies, mem, params, vel_iters, pos_iters, unroll)
    segs, m = _collide_legs(bodies, terrain, params)
    touching = m["count"] > 0  # [2, 2]
    seg_touch = _segment_mask(segs, touching)
    began = jnp.any(seg_touch & ~mem.leg_touching, axis=1)
    ended = jnp.any(mem.leg_touching & ~seg_touch, axis=1)
    leg_contact = (mem.leg_contact | began) & ~ended
    hull_v, hull_n, _, _ = shapes(params)
    hull_lc = _hull_local_center(params)
    hull_touch = (
        polygon_separation(bodies.com[0], bodies.angle[0], hull_lc, hull_v, hull_n, terrain)
        <= TOTAL_RADIUS
    )

    # 2. gravity
    g = _v(jnp.asarray(params.gravity_x, F32), jnp.asarray(params.gravity_y, F32))
    vel = bodies.vel + dt * g[None, :]
    w = bodies.angvel

    # 3. velocity constraints
    ni, ti = _match_warm_start(mem, segs, m)
    cc = _contact_constraints(bodies, m, inv_m, inv_i, friction)
    # warm start contacts
    for leg in range(2):
        for slot in range(N_SLOTS):
            p = (
                ni[leg, slot][:, None] * cc["normal"][leg, slot][None, :]
                + ti[leg, slot][:, None] * cc["tangent"][leg, slot][None, :]
            )  # [2pt, 2]
            act = (jnp.arange(2) < m["count"][leg, slot])[:, None]
            p = jnp.where(act, p, 0.0)
            vel = vel.at[1 + leg].add(inv_m[1 + leg] * jnp.sum(p, 0))
            w = w.at[1 + leg].add(inv_i[1 + leg] * jnp.sum(_cross(cc["rb"][leg, slot], p)))
    # joints: limit states and warm start
    vel, w, impulse, motor_impulse, new_state, motor_mass, jc = _joints_init(
        bodies, mem, vel, w, params, inv_m, inv_i, lower, upper, speed
    )
    ma, ia, mb, ib = inv_m[0], inv_i[0], inv_m[1], inv_i[1]
    max_motor = dt * jnp.asarray(params.motor_torque, F32)
    # Box2D sweeps joints then contacts `vel_iters` times. Contacts only act on legs
    # with manifold points, so the first sweeps may skip them when `contact_iters` is
    # smaller: in free flight this is exactly Box2D's scheme, on the ground the joints
    # start the contact sweeps close to their solution.
    contact_iters = min(params.contact_iterations, vel_iters)
    kernel = _kernel_setting(params)
    (vel, w, impulse, motor_impulse, ni, ti), closed_form = _velocity_sweeps(
        vel, w, impulse, motor_impulse, jc, max_motor, vel_iters - contact_iters,
        (cc, ni, ti, friction, contact_iters), unroll, params.closed_form_sweeps,
        params.compact_contacts, kernel,
    )  # fmt: skip

    # 4. integrate positions with Box2D's per-step caps
    vel, w, com, ang = _integrate(bodies, vel, w, dt)

    # 5. position constraints, with Box2D's early exit
    jp = _joint_position_consts(params, new_state, motor_mass)
    mans = [[_position_consts(m, leg, slot) for slot in range(N_SLOTS)] for leg in range(2)]
    com, ang, position_solved = _solve_positions(
        com, ang, jp, mans, ma, ia, mb, ib, pos_iters, params.position_unroll,
        params.compact_contacts, kernel,
    )  # fmt: skip

    # 6. sleep
    vel, w, sleep_time, falls_asleep = _sleep(vel, w, mem.sleep_time, position_solved, dt)

    new_bodies = Bodies(com=com, angle=ang, vel=vel, angvel=w)

    # 7. continuous collision of the legs against the ground, and the hull's TOI touch
    new_bodies, toi_touch = _leg_time_of_impact(
        bodies, new_bodies, terrain, params, inv_m, inv_i, friction, vel_iters, unroll
    )
    toi_touch = toi_touch & ~falls_asleep
    seg_touch = seg_touch | toi_touch
    leg_contact = leg_contact | jnp.any(toi_touch & ~mem.leg_touching, axis=1)
    hull_v, hull_n, _, _ = shapes(params)
    hull_lc = _hull_local_center(params)
    hull_sep = polygon_separation(
        new_bodies.com[0], new_bodies.angle[0], hull_lc, hull_v, hull_n, terrain
    )
    hull_deep = (hull_sep < TOI_TARGET + TOI_TOLERANCE) & ~falls_asleep

    new_mem = SolverMemory(
        joint_impulse=impulse,
        motor_impulse=motor_impulse,
        limit_state=new_state,
        contact_segment=jnp.where(m["count"] > 0, segs, -1),
        contact_id=m["ids"],
        normal_impulse=ni,
        tangent_impulse=ti,
        leg_touching=seg_touch,
        leg_contact=leg_contact,
        hull_touching=mem.hull_touching | hull_touch | hull_deep,
        sleep_time=sleep_time,
        awake=~falls_asleep,
        closed_form=closed_form if params.closed_form_sweeps else None,
    )
    return new_bodies, new_mem


def polygon_separation(com, angle, local_center, local_v, local_n, terrain):
    """Smallest SAT separation [] of a body's core polygon from its candidate segments.

    The largest separation over the candidate axes (edge normal, polygon normals) of a
    segment and a convex polygon: their distance when the closest features are a vertex
    and a face, a lower bound otherwise. Box2D's manifold has points exactly when this
    is within the two skins (0.02) and the clipped incident face survives."""
    c, s, origin = body_frame(com, angle, local_center)
    verts = origin[None, :] + _rot(c, s, local_v)  # [n, 2]
    norms = _rot(c, s, local_n)
    seg = candidate_segments(jnp.min(verts[:, 0]), jnp.max(verts[:, 0]))
    v1, v2 = segment_endpoints(terrain, seg)  # [2, 2]
    edge = v2 - v1
    edge = edge / jnp.linalg.norm(edge, axis=-1, keepdims=True)
    n1 = _v(edge[..., 1], -edge[..., 0])  # [2 seg, 2]
    d = _dot(n1[:, None, :], verts[None, :, :] - v1[:, None, :])  # [seg, vert]
    edge_sep = jnp.maximum(jnp.min(d, -1), jnp.min(-d, -1))
    dn = -norms[None, :, :]
    s1 = _dot(dn, verts[None] - v1[:, None, :])
    s2 = _dot(dn, verts[None] - v2[:, None, :])
    poly_sep = jnp.max(jnp.minimum(s1, s2), -1)
    return jnp.min(jnp.maximum(edge_sep, poly_sep))


def _leg_time_of_impact(start, end, terrain, params, inv_m, inv_i, friction, vel_iters, unroll):
    """Box2D's SolveTOI for each leg that would end the step too deep in the ground.

    The leg is moved back along its sweep (linear in centre and angle) to where its
    core separation reaches the TOI target, pushed out with the TOI Baumgarte, its
    contact velocities solved without warm starting (the joint is not part of the TOI
    island, as in Box2D), then integrated over the rest of the step.
    Returns (bodies, touching [2, 10] per leg and segment from the TOI update).
    """
    dt = jnp.asarray(params.dt, F32)
    _, _, leg_v, leg_n = shapes(params)
    lc = jnp.zeros((2,), F32)
    mb, ib = inv_m[1], inv_i[1]
    target = TOI_TARGET

    def one_leg(c0, a0, c1, a1, v, w):
        def sep_at(t):
            return polygon_separation(
                c0 + t * (c1 - c0), a0 + t * (a1 - a0), lc, leg_v, leg_n, terrain
            )

        s_start, s_end = sep_at(0.0), sep_at(1.0)
        need = (s_end < target + TOI_TOLERANCE) & (s_start >= target + TOI_TOLERANCE)

        def secant(_, carry):  # root of sep(t) = target; the sweep is nearly linear
            lo, s_lo, hi, s_hi = carry
            t = jnp.clip(lo + (s_lo - target) * _safe_div(hi - lo, s_lo - s_hi), lo, hi)
            s_t = sep_at(t)
            below = s_t < target
            return (
                jnp.where(below, lo, t),
                jnp.where(below, s_lo, s_t),
                jnp.where(below, t, hi),
                jnp.where(below, s_t, s_hi),
            )

        one = jnp.ones((), F32)
        lo, s_lo, hi, s_hi = jax.lax.fori_loop(
            0, params.toi_root_iterations, secant, (0.0 * one, s_start, one, s_end)
        )
        alpha = jnp.clip(lo + (s_lo - target) * _safe_div(hi - lo, s_lo - s_hi), lo, hi)
        c = c0 + alpha * (c1 - c0)
        a = a0 + alpha * (a1 - a0)
        cs, sn = jnp.cos(a), jnp.sin(a)
        wv = c[None, :] + _rot(cs, sn, leg_v)
        seg = candidate_segments(jnp.min(wv[:, 0]), jnp.max(wv[:, 0]))
        v1, v2 = segment_endpoints(terrain, seg)
        m = jax.vmap(collide_edge_polygon, in_axes=(0, 0, None, None, None, None, None))(
            v1, v2, leg_v, leg_n, lc, c, a
        )
        has_points = m["count"] > 0
        need = need & jnp.any(has_points)

        # TOI position correction (Box2D: up to 20 passes, stop at -1.5 slop)
        toi_mans = [_position_consts(m, None, slot) for slot in range(N_SLOTS)]

        def push_out(_, carry):
            cc, aa, ok = carry
            nc, na, ms = cc, aa, jnp.zeros((), F32)
            for man in toi_mans:
                nc, na, ms = _s_contact_position(nc, na, man, mb, ib, TOI_BAUMGARTE, ms)
            return _s_where(ok, cc, nc), jnp.where(ok, aa, na), ok | (ms >= -1.5 * LINEAR_SLOP)

        cc, aa, _ = _loop(
            params.toi_position_iterations, push_out, ((c[0], c[1]), a, jnp.zeros((), bool)), False
        )
        cc = jnp.stack(cc)
        # velocity solve of the leg's contacts alone, no warm start
        tmp = Bodies(
            com=jnp.stack([cc, cc, cc]),
            angle=jnp.stack([aa, aa, aa]),
            vel=jnp.zeros((3, 2), F32),
            angvel=jnp.zeros((3,), F32),
        )
        m2 = jax.tree.map(lambda x: jnp.stack([x, x]), m)
        ccon = _contact_constraints(tmp, m2, inv_m, inv_i, friction)
        ccon = jax.tree.map(lambda x: x[0] if jnp.ndim(x) else x, ccon)
        mans = [_contact_consts(ccon, None, slot) for slot in range(N_SLOTS)]
        zero = jnp.zeros((), F32)

        def body(_, carry):
            v, w, ni, ti = carry
            ni, ti = list(ni), list(ti)
            for slot in range(N_SLOTS):
                v, w, ni[slot], ti[slot] = _s_contact_velocity(
                    v, w, mans[slot], ni[slot], ti[slot], mb, ib, friction
                )
            return v, w, tuple(ni), tuple(ti)

        none = tuple((zero, zero) for _ in range(N_SLOTS))
        v2_, w2_, _, _ = _loop(
            params.toi_velocity_iterations, body, ((v[0], v[1]), w, none, none), False
        )
        v2_ = jnp.stack(v2_)
        h = (1.0 - alpha) * dt
        touch = jnp.any((seg[:, None] == jnp.arange(N_SEGMENTS)) & (has_points & need)[:, None], 0)
        return (
            jnp.where(need, cc + h * v2_, c1),
            jnp.where(need, aa + h * w2_, a1),
            jnp.where(need, v2_, v),
            jnp.where(need, w2_, w),
            touch,
        )

    com, ang, vel, w, touch = jax.vmap(one_leg)(
        start.com[1:], start.angle[1:], end.com[1:], end.angle[1:], end.vel[1:], end.angvel[1:]
    )
    new = Bodies(
        com=end.com.at[1:].set(com),
        angle=end.angle.at[1:].set(ang),
        vel=end.vel.at[1:].set(vel),
        angvel=end.angvel.at[1:].set(w),
    )
    return new, touch
