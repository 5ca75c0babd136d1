"""Lunar Lander and Lunar Reacher (the paper's Box2D worlds), pure JAX.

Three worlds share one state, one physics and one observation (31 floats, see
`observe`); they differ in reward and termination:

- `LUNAR_LANDER`: goal version (distance-to-pad shaping, 50-step landed rule, success).
- `LUNAR_LANDER_GENERAL`: R_general, the copilot's goal-agnostic reward (no distance
  term, no landed rule, never a success flag; crashes as above).
- `LUNAR_REACHER`: fly into a target circle (not in the observation); success when
  inside it, no end on coming to rest.

Semantics follow the project's spec-lunar.md (shared/docs, beside the repository); the
rigid-body physics is the Box2D-2.3-style solver of `lunar_physics`. Shapes are for one
env; vmap for a batch. Actions are sanitised before use: NaN and +-inf become 0, then
values are clipped to [-1, 1], so no bad number ever enters the state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import lunar_physics as phys
from .core import State, first_info

F32 = jnp.float32

__all__ = [
    "LunarParams",
    "LunarState",
    "LUNAR_LANDER",
    "LUNAR_LANDER_GENERAL",
    "LUNAR_REACHER",
    "OBS_MEAN",
    "OBS_STD",
    "GOAL_OBS_INDICES",
    "OBSERVATION_SIZE",
    "ACTION_SIZE",
    "normalize_obs",
    "engine_powers",
    "validate_params",
    "geometry",
    "observe",
]

SCALE = 30.0
OBSERVATION_SIZE = 31
ACTION_SIZE = 2
CHUNKS = 11
GOAL_OBS_INDICES = (8,)

# The released models' fixed normalisation (spec-lunar.md).
OBS_MEAN = np.asarray(
    [0.0024, 0.7034, 0.0347, -0.2975, -0.0375, -0.0126, 0.0528, 0.0550, -0.0248,
     -1.0000, -0.0947, -0.7991, -0.0927, -0.6008, -0.0884, -0.3996, -0.0877, -0.1998,
     -0.0865, 0.0000, -0.0876, 0.1998, -0.0892, 0.3996, -0.0901, 0.6008, -0.0882,
     0.7991, -0.0827, 1.0000, -0.0851],
    np.float32,
)  # fmt: skip
OBS_STD = np.asarray(
    [0.3812, 0.4952, 0.6652, 0.3537, 0.5616, 0.4115, 0.2236, 0.2279, 0.5270, 0.0000,
     0.1382, 0.0000, 0.1300, 0.0000, 0.1248, 0.0000, 0.1140, 0.0000, 0.1124, 0.0000,
     0.1058, 0.0000, 0.1059, 0.0000, 0.1081, 0.0000, 0.1262, 0.0000, 0.1441, 0.0000,
     0.1496],
    np.float32,
)  # fmt: skip


def normalize_obs(obs: jax.Array) -> jax.Array:
    """(obs - OBS_MEAN) / max(OBS_STD, 0.01); obs [..., 31] -> [..., 31] float32."""
    return (jnp.asarray(obs, F32) - OBS_MEAN) / np.maximum(OBS_STD, 0.01)


# Box2D orders a polygon's vertices counter-clockwise from the lowest rightmost one.
_LANDER_POLY = ((17, -10), (17, 0), (14, 17), (-14, 17), (-17, 0), (-17, -10))
_HULL_VERTICES = tuple((x / SCALE, y / SCALE) for x, y in _LANDER_POLY)


@struct.dataclass
class LunarParams:
    """Every constant of the world (a pytree: non-static fields may be vmapped).

    Lengths in world units (pixels / 30). Iteration counts are static. The defaults are
    Box2D's own (180 velocity sweeps, all with contacts; up to 60 position sweeps with
    its early exit): fewer sweeps were measured to lose the Box2D traces' landing
    outcomes (docs/lunar.md). `contact_iterations` < `velocity_iterations` makes the
    first sweeps joints-only; `block_motor` solves each joint's motor and point
    constraint as one block (faster convergence, not Box2D's sweep order).
    Reset's own step (joints only, high above the terrain) has its own counts.
    """

    dt: float = 1.0 / 50.0
    gravity_x: float = 0.0
    gravity_y: float = -10.0
    world_width: float = 600.0 / SCALE
    world_height: float = 400.0 / SCALE
    main_engine_power: float = 13.0
    side_engine_power: float = 0.6
    main_engine_y: float = 4.0 / SCALE
    side_engine_height: float = 14.0 / SCALE
    side_engine_away: float = 12.0 / SCALE
    side_engine_x: float = 17.0 / SCALE  # gymnasium's literal 17, not SIDE_ENGINE_HEIGHT
    initial_random: float = 1000.0
    # bodies (measured in Box2D; inertias about the centres of mass)
    hull_mass: float = 4.816667
    hull_inertia: float = 0.783881  # Box2D's GetInertia() about the origin is 0.83331
    leg_mass: float = 0.0711111
    leg_inertia: float = 0.00179088
    leg_half_width: float = 2.0 / SCALE
    leg_half_height: float = 8.0 / SCALE
    leg_away: float = 20.0 / SCALE
    leg_down: float = 18.0 / SCALE
    leg_init_angle: float = 0.05
    # joints
    leg0_lower: float = 0.4
    leg0_upper: float = 0.9
    leg1_lower: float = -0.9
    leg1_upper: float = -0.4
    motor_speed: float = 0.3
    motor_torque: float = 40.0
    # friction (Box2D mixes sqrt(a * b)); restitution is 0 everywhere
    hull_friction: float = 0.1
    leg_friction: float = 0.2
    ground_friction: float = 0.1
    # task
    fuel_cost_main: float = 0.3
    fuel_cost_side: float = 0.03
    max_steps: int = 1000
    ground_slack: float = 0.01
    landed_slack: int = 50
    target_radius: float = 25.0 / SCALE
    # static: geometry tables and solver effort
    hull_vertices: tuple = struct.field(pytree_node=False, default=_HULL_VERTICES)
    hull_local_center: tuple = struct.field(pytree_node=False, default=(0.0, 0.10130719))
    velocity_iterations: int = struct.field(pytree_node=False, default=180)
    contact_iterations: int = struct.field(pytree_node=False, default=180)
    position_iterations: int = struct.field(pytree_node=False, default=60)
    reset_velocity_iterations: int = struct.field(pytree_node=False, default=100)
    reset_position_iterations: int = struct.field(pytree_node=False, default=60)
    toi_position_iterations: int = struct.field(pytree_node=False, default=2)
    toi_root_iterations: int = struct.field(pytree_node=False, default=2)
    toi_velocity_iterations: int = struct.field(pytree_node=False, default=4)
    unroll_loops: bool = struct.field(pytree_node=False, default=False)
    # sweeps per iteration of the solver's rolled loops (1 = one sweep per iteration):
    # the same arithmetic, in fewer, longer loop iterations (on a GPU each iteration
    # is its own launch of the sweep's kernels)
    sweep_unroll: int = struct.field(pytree_node=False, default=1)
    # position passes per trip of the early-exit position loop (1 = test the exit after
    # every pass): passes after the exit leave the bodies as they are, so the result is
    # Box2D's for any value; on a GPU every trip of a data-dependent loop waits for the
    # host to read its predicate, so grouping passes trades idle passes for fewer waits
    position_unroll: int = struct.field(pytree_node=False, default=1)
    block_motor: bool = struct.field(pytree_node=False, default=False)
    # the velocity sweeps in closed form (matrix powers) where no clamp changes branch,
    # the sequential sweeps elsewhere: faster, but off by default because float32
    # rounding of the powers moves trajectories away from Box2D's beyond the replay
    # tests' bounds (lunar_physics._affine_sweeps, docs/lunar.md)
    closed_form_sweeps: bool = struct.field(pytree_node=False, default=False)
    # CPU, under vmap: every env takes the joint-only velocity sweeps and up to 4
    # joint-only position passes, and only the envs with contact points (or positions
    # not solved by then) are gathered in chunks and solved in full. An empty manifold
    # slot adds exact zeros, so the in-flight envs solved within 4 passes get the full
    # solver's bits; the gathered envs agree with it to float32 rounding (lunar_physics.
    # _contact_compacted_solver, _compacted_position_solver). Off: every env sweeps its
    # four empty slots, and the batch's position loop runs until its slowest env is done.
    compact_contacts: bool = struct.field(pytree_node=False, default=True)
    # where the solver's loops run (lunar_kernel.MODES): "auto" runs the velocity sweeps
    # and the position passes of a batch as one Pallas kernel each on a GPU (the XLA
    # form's every sweep is a trip of a device loop there: latency-bound) and as XLA
    # loops elsewhere; "xla" and "pallas" force one; "interpret" runs the kernels
    # through Pallas's interpreter on any backend (slow: for checking them on a CPU).
    # Same arithmetic either way: states agree to float32 rounding.
    solver_kernel: str = struct.field(pytree_node=False, default="auto")
    # envs per kernel program (one per GPU thread; a power of two, 32 = one warp)
    kernel_block: int = struct.field(pytree_node=False, default=32)


_STATIC_INT_FIELDS = (
    "sweep_unroll",
    "position_unroll",
    "velocity_iterations",
    "contact_iterations",
    "position_iterations",
    "reset_velocity_iterations",
    "reset_position_iterations",
    "toi_position_iterations",
    "toi_root_iterations",
    "toi_velocity_iterations",
)
_POSITIVE_FIELDS = (
    "dt",
    "world_width",
    "world_height",
    "hull_mass",
    "hull_inertia",
    "leg_mass",
    "leg_inertia",
    "leg_half_width",
    "leg_half_height",
    "target_radius",
)


def validate_params(params: LunarParams) -> LunarParams:
    """Raise ValueError naming the problem if `params` cannot drive the world.

    Checks (before jit, on concrete values): every numeric field finite; leaves scalar
    or with one common leading (batch) dimension; positive dt, masses, inertias, sizes;
    lower < upper joint limits; integer static iteration counts (velocity >= 1).
    Returns params unchanged so it can wrap construction.
    """
    if not isinstance(params, LunarParams):
        raise ValueError(f"expected LunarParams, got {type(params).__name__}")
    batch_shape = None
    for field in params.__dataclass_fields__:
        value = getattr(params, field)
        if field in _STATIC_INT_FIELDS:
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                raise ValueError(f"LunarParams.{field} must be a non-negative int, got {value!r}")
            continue
        if field in (
            "hull_vertices", "hull_local_center", "unroll_loops", "block_motor",
            "closed_form_sweeps", "compact_contacts", "solver_kernel", "kernel_block",
        ):  # fmt: skip
            continue
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"LunarParams.{field} is not numeric: {value!r}") from e
        if arr.ndim > 1:
            raise ValueError(f"LunarParams.{field} must be a scalar or [batch], got {arr.shape}")
        if arr.ndim == 1:
            if batch_shape is not None and arr.shape != batch_shape:
                raise ValueError(
                    f"LunarParams.{field} has shape {arr.shape}, other fields {batch_shape}"
                )
            batch_shape = arr.shape
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"LunarParams.{field} must be finite, got {value!r}")
        if field in _POSITIVE_FIELDS and not np.all(arr > 0):
            raise ValueError(f"LunarParams.{field} must be > 0, got {value!r}")
    if params.velocity_iterations < 1:
        raise ValueError("LunarParams.velocity_iterations must be >= 1")
    if params.reset_velocity_iterations < 1:
        raise ValueError("LunarParams.reset_velocity_iterations must be >= 1")
    if params.sweep_unroll < 1:
        raise ValueError("LunarParams.sweep_unroll must be >= 1")
    if params.position_unroll < 1:
        raise ValueError("LunarParams.position_unroll must be >= 1")
    from .lunar_kernel import check_mode

    check_mode(params.solver_kernel)
    block = params.kernel_block
    if not isinstance(block, int) or block < 1 or block & (block - 1):
        raise ValueError(f"LunarParams.kernel_block must be a power of two, got {block!r}")
    for lo, hi in (("leg0_lower", "leg0_upper"), ("leg1_lower", "leg1_upper")):
        if not np.all(np.asarray(getattr(params, lo)) < np.asarray(getattr(params, hi))):
            raise ValueError(f"LunarParams.{lo} must be < LunarParams.{hi}")
    if not np.all(np.asarray(params.max_steps) >= 1):
        raise ValueError("LunarParams.max_steps must be >= 1")
    hv = np.asarray(params.hull_vertices, np.float64)
    if hv.ndim != 2 or hv.shape[1] != 2 or hv.shape[0] < 3 or not np.all(np.isfinite(hv)):
        raise ValueError(f"LunarParams.hull_vertices must be [n>=3, 2] finite, got {hv.shape}")
    hc = np.asarray(params.hull_local_center, np.float64)
    if hc.shape != (2,) or not np.all(np.isfinite(hc)):
        raise ValueError("LunarParams.hull_local_center must be 2 finite values")
    return params


@struct.dataclass
class LunarState:
    """The world's physical and task state (one env).

    bodies        lunar_physics.Bodies: hull (0), leg 0 (1), leg 1 (2), centre-of-mass
                  positions [3, 2], angles [3], velocities [3, 2], angular velocities [3]
    memory        lunar_physics.SolverMemory: warm-start impulses, joint limit states,
                  contact flags (one step behind, as Box2D reports them), hull contact
                  (game over), sleep timers [3], awake flag
    terrain       [11, 2] ground polyline points (world units)
    helipad       [3] x1, x2, y
    target        [3] reacher target centre x, y and radius (zeros in the lander)
    pad_streak    [] int32 consecutive steps on the pad within GROUND_SLACK
    since_both_legs [] int32 steps since both legs last touched (large if never)
    prev_shaping  [] float32 shaping of the previous step (the reward's baseline)
    steps         [] int32 steps taken, reset's own zero-action step included
    m_power, s_power  [] float32 engine powers of the last step (for rendering)
    """

    bodies: phys.Bodies
    memory: phys.SolverMemory
    terrain: jax.Array
    helipad: jax.Array
    target: jax.Array
    pad_streak: jax.Array
    since_both_legs: jax.Array
    prev_shaping: jax.Array
    steps: jax.Array
    m_power: jax.Array
    s_power: jax.Array


# ----------------------------------------------------------------------------- pieces


def sanitize_action(action: jax.Array) -> jax.Array:
    """[2] any float -> [2] float32 in [-1, 1]; NaN and +-inf become 0."""
    a = jnp.asarray(action, F32).reshape((ACTION_SIZE,))
    a = jnp.where(jnp.isfinite(a), a, 0.0)
    return jnp.clip(a, -1.0, 1.0)


def engine_powers(action: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(m_power, s_power) the engines use for `action` [..., 2] (sanitised first).

    m_power = (clip(a0, 0, 1) + 1) / 2 if a0 > 0 else 0; s_power = clip(|a1|, 0.5, 1)
    if |a1| > 0.5 else 0. Shapes [...].
    """
    a = jnp.asarray(action, F32)
    a = jnp.clip(jnp.where(jnp.isfinite(a), a, 0.0), -1.0, 1.0)
    m = jnp.where(a[..., 0] > 0.0, (jnp.clip(a[..., 0], 0.0, 1.0) + 1.0) * 0.5, 0.0)
    s = jnp.where(jnp.abs(a[..., 1]) > 0.5, jnp.clip(jnp.abs(a[..., 1]), 0.5, 1.0), 0.0)
    return m, s


def hull_origin(bodies: phys.Bodies, params: LunarParams) -> jax.Array:
    """World position [2] of the hull's body origin (what the observation calls pos)."""
    _, _, origin = phys.body_frame(
        bodies.com[0], bodies.angle[0], jnp.asarray(params.hull_local_center, F32)
    )
    return origin


def _engine_impulses(bodies, action, dispersion_raw, params):
    """Apply the main and side engine impulses as Box2D's ApplyLinearImpulse would.

    dispersion_raw [2] in [-1, 1] (divided by SCALE here). Returns (bodies, m, s, fired).
    """
    ang = bodies.angle[0]
    tip = jnp.stack([jnp.sin(ang), jnp.cos(ang)])
    side = jnp.stack([-tip[1], tip[0]])
    d = dispersion_raw.astype(F32) / SCALE
    pos = hull_origin(bodies, params)
    m_power, s_power = engine_powers(action)
    # main engine
    ox = tip[0] * (params.main_engine_y + 2.0 * d[0]) + side[0] * d[1]
    oy = -tip[1] * (params.main_engine_y + 2.0 * d[0]) - side[1] * d[1]
    j_main = jnp.stack([-ox, -oy]) * params.main_engine_power * m_power
    p_main = pos + jnp.stack([ox, oy])
    # side engines
    direction = jnp.sign(action[1])
    lat = 3.0 * d[1] + direction * params.side_engine_away
    sx = tip[0] * d[0] + side[0] * lat
    sy = -tip[1] * d[0] - side[1] * lat
    j_side = jnp.stack([-sx, -sy]) * params.side_engine_power * s_power
    p_side = pos + jnp.stack(
        [sx - tip[0] * params.side_engine_x, sy + tip[1] * params.side_engine_height]
    )
    inv_m = 1.0 / jnp.asarray(params.hull_mass, F32)
    inv_i = 1.0 / jnp.asarray(params.hull_inertia, F32)
    com = bodies.com[0]
    vel = bodies.vel[0]
    w = bodies.angvel[0]
    for j, p in ((j_main, p_main), (j_side, p_side)):  # zero impulses change nothing
        vel = vel + inv_m * j
        r = p - com
        w = w + inv_i * (r[0] * j[1] - r[1] * j[0])
    fired = (m_power > 0.0) | (s_power > 0.0)
    bodies = bodies.replace(vel=bodies.vel.at[0].set(vel), angvel=bodies.angvel.at[0].set(w))
    return bodies, m_power, s_power, fired


def _physics(bodies, memory, terrain, fired, params, reset=False):
    """One world step; a sleeping island stays frozen unless an engine fired."""
    mem = memory.replace(
        awake=memory.awake | fired,
        sleep_time=jnp.where(memory.awake | ~fired, memory.sleep_time, 0.0),
    )
    kw = {}
    if reset:
        # reset's own step flies high above the terrain (y = H, ground <= H/2): joints only
        kw = dict(
            velocity_iterations=params.reset_velocity_iterations,
            position_iterations=params.reset_position_iterations,
            with_contacts=False,
        )
    new_bodies, new_mem = phys.step(bodies, mem, terrain, params, **kw)
    run = mem.awake
    pick = lambda new, old: jnp.where(run, new, old)  # noqa: E731
    return jax.tree.map(pick, new_bodies, bodies), jax.tree.map(pick, new_mem, mem)


def observe(ps: LunarState, params: LunarParams) -> jax.Array:
    """The 31-value observation of spec-lunar.md, float32 [31]."""
    w2 = params.world_width / 2.0
    h2 = params.world_height / 2.0
    fps = 1.0 / params.dt
    pad_x1, pad_x2, pad_y = ps.helipad[0], ps.helipad[1], ps.helipad[2]
    pos = hull_origin(ps.bodies, params)
    vel = ps.bodies.vel[0]
    y_ref = pad_y + params.leg_down
    head = jnp.stack(
        [
            (pos[0] - w2) / w2,
            (pos[1] - y_ref) / h2,
            vel[0] * w2 / fps,
            vel[1] * h2 / fps,
            ps.bodies.angle[0],
            20.0 * ps.bodies.angvel[0] / fps,
            ps.memory.leg_contact[0].astype(F32),
            ps.memory.leg_contact[1].astype(F32),
            ((pad_x1 + pad_x2) / 2.0 - w2) / w2,
        ]
    )
    tx = (ps.terrain[:, 0] - w2) / w2
    ty = (ps.terrain[:, 1] - y_ref) / h2
    return jnp.concatenate([head, jnp.stack([tx, ty], -1).reshape(-1)]).astype(F32)


def _shaping(kind, obs, ps, params):
    s = obs
    common = -100.0 * jnp.sqrt(s[2] ** 2 + s[3] ** 2) - 100.0 * jnp.abs(s[4]) + 10.0 * s[6]
    common = common + 10.0 * s[7]
    if kind == "goal":
        pos = hull_origin(ps.bodies, params)
        pad_x = (ps.helipad[0] + ps.helipad[1]) / 2.0
        dx = (pos[0] - pad_x) / (params.world_width / 2.0)
        return common - 100.0 * jnp.sqrt(dx**2 + s[1] ** 2)
    if kind == "reacher":
        pos = hull_origin(ps.bodies, params)
        d = pos - ps.target[:2]
        return common - 100.0 * jnp.sqrt(d[0] ** 2 + d[1] ** 2) / 2.0
    return common


def make_terrain(heights, pad_chunk, params):
    """Terrain points [11, 2] and helipad [3] from 12 raw heights and the pad chunk."""
    w, h = params.world_width, params.world_height
    pad_y = jnp.asarray(h / 4.0, F32)
    idx = jnp.arange(CHUNKS + 1)
    on_pad = jnp.zeros((CHUNKS + 1,), bool)
    for k in range(-2, 3):  # Python's index -1 wraps to the last height
        on_pad = on_pad | (idx == (pad_chunk + k) % (CHUNKS + 1))
    hts = jnp.where(on_pad, pad_y, jnp.asarray(heights, F32))
    smooth = 0.33 * (jnp.roll(hts, 1)[:CHUNKS] + hts[:CHUNKS] + hts[1 : CHUNKS + 1])
    chunk_x = w / (CHUNKS - 1) * jnp.arange(CHUNKS, dtype=F32)
    terrain = jnp.stack([chunk_x, smooth], -1).astype(F32)
    x1 = jnp.sum(jnp.where(jnp.arange(CHUNKS) == pad_chunk - 1, chunk_x, 0.0))
    x2 = jnp.sum(jnp.where(jnp.arange(CHUNKS) == pad_chunk + 1, chunk_x, 0.0))
    return terrain, jnp.stack([x1, x2, pad_y]).astype(F32)


def initial_bodies(force, params):
    """Bodies as reset creates them, with the initial force's one-step dv on the hull."""
    w, h = params.world_width, params.world_height
    lc = jnp.asarray(params.hull_local_center, F32)
    hull_com = jnp.stack([jnp.asarray(w / 2.0, F32), jnp.asarray(h, F32)]) + lc
    leg0 = jnp.stack([w / 2.0 + params.leg_away, h]).astype(F32)  # i = -1
    leg1 = jnp.stack([w / 2.0 - params.leg_away, h]).astype(F32)  # i = +1
    dv = jnp.asarray(force, F32) / params.hull_mass * params.dt
    return phys.Bodies(
        com=jnp.stack([hull_com, leg0, leg1]).astype(F32),
        angle=jnp.stack([0.0, -params.leg_init_angle, params.leg_init_angle]).astype(F32),
        vel=jnp.zeros((3, 2), F32).at[0].set(dv),
        angvel=jnp.zeros((3,), F32),
    )


def sample_target(key, params):
    """Reacher target (cx, cy, r): cx ~ U(r, W/2 - r), shifted by W/2 when >= W/4."""
    r = params.target_radius
    w, h = params.world_width, params.world_height
    kx, ky = jax.random.split(key)
    cx = jax.random.uniform(kx, (), F32, r, w / 2.0 - r)
    cx = jnp.where(cx >= w / 4.0, cx + w / 2.0, cx)
    cy = jax.random.uniform(ky, (), F32, h / 2.0 + r, h - r)
    return jnp.stack([cx, cy, jnp.asarray(r, F32)])


def geometry(state: State | LunarState, params: LunarParams) -> dict[str, jax.Array]:
    """What a renderer draws, in world units (one env; vmap for a batch).

    hull [6, 2] and legs [2, 4, 2] world-frame polygons (the shapes' core, without
    Box2D's 0.01 skin), terrain [11, 2], pad (x1, x2, y) [3], target (cx, cy, r) [3]
    (zeros outside the reacher), m_power, s_power [] of the last step.
    """
    ps = state.pipeline_state if isinstance(state, State) else state
    b = ps.bodies
    hull_v, _, leg_v, _ = phys.shapes(params)
    c, s, origin = phys.body_frame(b.com[0], b.angle[0], jnp.asarray(params.hull_local_center, F32))
    hull = origin[None, :] + phys._rot(c, s, hull_v)
    legs = []
    for leg in range(2):
        cl, sl = jnp.cos(b.angle[1 + leg]), jnp.sin(b.angle[1 + leg])
        legs.append(b.com[1 + leg][None, :] + phys._rot(cl, sl, leg_v))
    return dict(
        hull=hull,
        legs=jnp.stack(legs),
        terrain=ps.terrain,
        pad=ps.helipad,
        target=ps.target,
        m_power=ps.m_power,
        s_power=ps.s_power,
    )


# ----------------------------------------------------------------------------- worlds


class LunarWorld:
    """One of the three lunar worlds: `reset(key, params)`, `step(state, action, params)`.

    kind: "goal" (LUNAR_LANDER), "general" (LUNAR_LANDER_GENERAL), "reacher".
    """

    observation_size = OBSERVATION_SIZE
    action_size = ACTION_SIZE

    def __init__(self, name: str, kind: str):
        self.name = name
        self.kind = kind

    def __repr__(self) -> str:
        return f"LunarWorld({self.name!r})"

    def default_params(self) -> LunarParams:
        return LunarParams()

    # -- reset
    def reset(self, key: jax.Array, params: LunarParams) -> State:
        """A new episode from `key`: random terrain, pad chunk, initial force (and the
        reacher's target), then reset's own zero-action step, whose observation is
        returned (steps == 1 when the agent first acts)."""
        k_state, k_h, k_pad, k_f, k_t = jax.random.split(key, 5)
        heights = jax.random.uniform(k_h, (CHUNKS + 1,), F32, 0.0, params.world_height / 2.0)
        pad_chunk = jax.random.randint(k_pad, (), 1, CHUNKS - 1)
        force = jax.random.uniform(k_f, (2,), F32, -params.initial_random, params.initial_random)
        target = sample_target(k_t, params) if self.kind == "reacher" else jnp.zeros((3,), F32)
        return self.reset_from_draws(k_state, heights, pad_chunk, force, target, params)

    def reset_from_draws(self, key, heights, pad_chunk, force, target, params) -> State:
        """Reset from given draws: heights [12], pad_chunk [] int in 1..9, force [2],
        target [3]; `key` seeds the episode's later randomness (info["rng"])."""
        terrain, helipad = make_terrain(heights, jnp.asarray(pad_chunk, jnp.int32), params)
        bodies = initial_bodies(force, params)
        memory = phys.initial_memory(params.closed_form_sweeps)
        bodies, memory = _physics(bodies, memory, terrain, jnp.zeros((), bool), params, True)
        ps = LunarState(
            bodies=bodies,
            memory=memory,
            terrain=terrain,
            helipad=helipad,
            target=jnp.asarray(target, F32),
            pad_streak=jnp.zeros((), jnp.int32),
            since_both_legs=jnp.asarray(1 << 20, jnp.int32),
            prev_shaping=jnp.zeros((), F32),
            steps=jnp.ones((), jnp.int32),
            m_power=jnp.zeros((), F32),
            s_power=jnp.zeros((), F32),
        )
        ps = self._update_counters(ps, params)
        obs = observe(ps, params)
        ps = ps.replace(prev_shaping=_shaping(self.kind, obs, ps, params).astype(F32))
        zero = jnp.zeros((), F32)
        info = first_info(key, obs, steps=ps.steps, m_power=zero, s_power=zero)
        return State(pipeline_state=ps, obs=obs, reward=zero, done=zero, metrics={}, info=info)

    # -- step
    def step(self, state: State, action: jax.Array, params: LunarParams) -> State:
        """One agent step: dispersion drawn from info["rng"], engines, physics, reward."""
        rng, k_disp = jax.random.split(state.info["rng"])
        dispersion = jax.random.uniform(k_disp, (2,), F32, -1.0, 1.0)
        return self.step_with_dispersion(state, action, dispersion, params, rng)

    def step_with_dispersion(self, state, action, dispersion_raw, params, rng=None) -> State:
        """`step` with the two raw U(-1, 1) dispersion draws given (for Box2D replays)."""
        ps: LunarState = state.pipeline_state
        a = sanitize_action(action)
        bodies, m_power, s_power, fired = _engine_impulses(
            ps.bodies, a, jnp.asarray(dispersion_raw, F32), params
        )
        bodies, memory = _physics(bodies, ps.memory, ps.terrain, fired, params)
        ps = ps.replace(
            bodies=bodies, memory=memory, steps=ps.steps + 1, m_power=m_power, s_power=s_power
        )
        ps = self._update_counters(ps, params)
        obs = observe(ps, params)
        shaping = _shaping(self.kind, obs, ps, params)
        reward = (
            shaping
            - ps.prev_shaping
            - params.fuel_cost_main * m_power
            - params.fuel_cost_side * s_power
        )
        ps = ps.replace(prev_shaping=shaping.astype(F32))

        pos = hull_origin(bodies, params)
        game_over = memory.hull_touching
        oob = jnp.abs(obs[0]) >= 1.0
        timeout = ps.steps >= params.max_steps
        on_pad = (ps.helipad[0] <= pos[0]) & (pos[0] <= ps.helipad[1])
        crash = game_over | oob
        if self.kind == "reacher":
            d = pos - ps.target[:2]
            at_target = jnp.sqrt(d[0] ** 2 + d[1] ** 2) < ps.target[2]
            event = crash | at_target
            success = at_target & ~crash
        else:
            not_awake = ~memory.awake
            if self.kind == "goal":
                landed = (ps.pad_streak >= params.landed_slack) & (
                    ps.since_both_legs < params.landed_slack
                )
                event = crash | not_awake | landed
                success = ~crash & ((~timeout & on_pad) | landed) & (event | timeout)
            else:
                event = crash | not_awake
                success = jnp.zeros((), bool)
        done = event | timeout
        reward = reward - 100.0 * crash.astype(F32) + 100.0 * success.astype(F32)
        truncated = timeout & ~event
        f = lambda x: x.astype(F32)  # noqa: E731
        info = dict(state.info)
        info.update(
            rng=state.info["rng"] if rng is None else rng,
            steps=ps.steps,
            terminated=f(event),
            truncated=f(truncated),
            success=f(success & done),
            crash=f(crash),
            timeout=f(truncated),
            m_power=m_power,
            s_power=s_power,
        )
        return state.replace(
            pipeline_state=ps, obs=obs, reward=reward.astype(F32), done=f(done), info=info
        )

    def _update_counters(self, ps, params):
        """The landed rule's memory: steps on the pad within slack; since both legs."""
        pos = hull_origin(ps.bodies, params)
        s1 = (pos[1] - (ps.helipad[2] + params.leg_down)) / (params.world_height / 2.0)
        on_pad = (ps.helipad[0] <= pos[0]) & (pos[0] <= ps.helipad[1]) & (s1 <= params.ground_slack)
        both = ps.memory.leg_contact[0] & ps.memory.leg_contact[1]
        return ps.replace(
            pad_streak=jnp.where(on_pad, ps.pad_streak + 1, 0).astype(jnp.int32),
            since_both_legs=jnp.where(both, 0, jnp.minimum(ps.since_both_legs + 1, 1 << 20)).astype(
                jnp.int32
            ),
        )


LUNAR_LANDER = LunarWorld("lunar_lander", "goal")
LUNAR_LANDER_GENERAL = LunarWorld("lunar_lander_general", "general")
LUNAR_REACHER = LunarWorld("lunar_reacher", "reacher")


def default_params() -> LunarParams:
    """The paper's constants with this project's solver effort."""
    return LunarParams()
