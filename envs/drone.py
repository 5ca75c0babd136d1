"""Drone Reacher and Drone Stabilizer: the paper's quadrotor simulated in MuJoCo MJX.

Two worlds share one body, one action map and one observation (spec-drone.md):

    DRONE_REACHER     goal version (pilots, scoring): reward = shaping difference
                      - 0.01 * distance; +10 and success at distance < 3; crash -100.
    DRONE_STABILIZER  R_general (the copilot's): reward = shaping difference; crash -10;
                      the target never ends the episode and gives nothing.

Frames. MuJoCo's world is x, y, z-up; the spec's reference is north-east-down (NED).
This module uses the mapping

    world:  north = x,  east = -y,  down = -z      (so h = -z, the ground is z = 0)
    body:   forward = x_b, right = -y_b, down = -z_b  (MuJoCo body x forward, y left, z up)

i.e. both are the same diagonal flip S = diag(1, -1, -1), a rotation by pi about x. The
NED attitude is R_ned = S R_mj S (a proper rotation), from which roll phi, pitch theta
and yaw psi are the Z-Y-X Euler angles of Beard (2008), each wrapped to [-pi, pi). Body
velocity (u, v, w) = S R_mj^T v_world, rates (p, q, r) = S omega_body (MuJoCo's free joint
keeps its angular velocity in the body frame). Thrust F_z is along NED body z (down
positive, so hover is F_z = -m g) and becomes the MuJoCo body-z force -F_z; NED body
torques tau become S tau in the MuJoCo body frame. tests/test_drone_world.py checks
signs: flying north/east/up, rolling right, pitching nose-up, yawing to the east.

Action (spec): a in [-1, 1]^4. Non-finite components are replaced by 0 (NaN never enters
the state), then Gaussian noise of standard deviation `action_noise_std` (0.05) is added
to each component and the result is clipped to [-1, 1]. 0.05 is a standard deviation:
the paper code draws `np.random.normal(scale=ACTION_NOISE)` with ACTION_NOISE = 0.05
(github.com/cbschaff/rsa, drone_sim/env.py). Then
    F_z = -m (range * (-a0) + g), range = 20 - g;  tau = (a1 Jx, a2 Jy, a3 Jz) * 1 rad/s^2.

Forces. Thrust and torques are written into `xfrc_applied` (world frame, at the centre
of mass) from the body's current attitude, i.e. a zero-order hold of the body-frame
wrench over the step, as the reference's explicit Euler step holds it. We chose
`xfrc_applied` over actuators with gear because the spec's map is an exact affine
function of the action with no control range, actuator dynamics or transmission to
model; one line of rotation does it and no MJCF actuator limits can clip it silently.

Timestep and integrator. One MuJoCo step of dt = 0.02 s per agent step (50 Hz, the
reference's rate) with MuJoCo's Euler integrator, which is semi-implicit (velocity
first, then position with the new velocity; the quaternion integrates exactly along the
new angular velocity). Measured (benchmarks/drone_fidelity.py --integrators, docs/drone.md):
against a 100-substep solution, one 20 ms step is off by ~1 cm in position after 1 s
and ~0.3 m after 5 s of random flight, 10 substeps by ~0.1 mm / 2 cm, the reference's
explicit Euler at 20 ms by ~2 cm / 0.7 m. One step is thus already closer to the
continuous dynamics than the simulator the released pilots were trained in, at a tenth
of the cost of 10 substeps; `DroneWorld(substeps=k)` is there for whoever needs more.

Physics: correct rigid-body dynamics by default. The reference code's Coriolis term
reads the Euler angles where the body velocity belongs (spec note); the released pilots
were trained with that error and fly measurably worse without it (docs/drone.md).
`DroneParams.coriolis_quirk = 1.0` adds the difference, m * omega x ((u,v,w) - euler),
as a body force (`quirk_force`), which turns MJX's dynamics into the reference's in
continuous time (tests/test_drone_reference.py checks both against each other).

Reset. Drone at (0, 0, h = -1), at rest, level; target from three U(-40, 0) draws:
x, y = draw + 20, h = draw / 4 - 3. The spec's "the first step only sets the shaping
baseline" is implemented by computing the baseline from the reset state (at rest and
level, shaping = 0) so every step, the first one included, is rewarded with the
shaping difference; the reference code instead gave its first step no shaping term.
The two differ by shaping(first state) ~ -1e-2, negligible against the returns.

Termination. crash: |x| >= 40 or |y| >= 40 or h < -100 or h >= 0 (or a non-finite state,
which the guard below makes unreachable); success (Reacher only): distance < 3 and no
crash; timeout: 1000 agent steps with neither -> truncated, not terminated.

Guard. After each MJX step the velocities are clipped to |v| <= 1e4 m/s, |omega| <= 1e4
rad/s (never reached in an episode: 1000 steps of full thrust give < 300 m/s) and a
non-finite result keeps the previous body and ends the episode as a crash, so a drone
that flies on out of bounds never integrates to NaN.

info: rng, steps, terminated, truncated, success, crash, timeout (envs/core.py), plus
"distance" [] to the target, "applied_action" [4] (after sanitising, noise and clip) and
"final_obs" [15] (set by reset to the first observation, so `autoreset_step`, which
writes it, keeps the info pytree's structure inside lax.scan).

State: Brax `State` (envs/core.py) with `pipeline_state = DronePipelineState(body,
target, prev_shaping)`; `body` is an `MjxBody` (qpos [7], qvel [6] in MuJoCo's frame)
or, for the reference integrator (envs/drone_reference.py), any object with the same
`ned_state()` / `advance()` / `at_rest()` protocol. `target` [3] is NED (n, e, h).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from .core import State, first_info

__all__ = [
    "DRONE_REACHER",
    "DRONE_STABILIZER",
    "DroneParams",
    "DronePipelineState",
    "DroneWorld",
    "MjxBody",
    "OBS_MEAN",
    "OBS_STD",
    "GOAL_OBS_INDICES",
    "OBSERVATION_SIZE",
    "ACTION_SIZE",
    "MASS",
    "INERTIA",
    "GRAVITY",
    "DT",
    "action_to_force_torque",
    "body_from_ned",
    "euler_zyx_from_quat",
    "normalize_obs",
    "observe",
    "quirk_force",
    "shaping",
    "validate_params",
]

OBSERVATION_SIZE = 15
ACTION_SIZE = 4
# Observation indices of the goal (the target vector); the project's copilots drop them.
GOAL_OBS_INDICES = (12, 13, 14)
# Fixed observation scales of the released models: (x/40, y/40, h/-100). They are
# constants, not params, so that a world with other bounds still feeds the released
# pilots the inputs they were trained on.
OBS_POSITION_SCALE = (40.0, 40.0, -100.0)

OBS_MEAN = np.array(
    [0.0043, -0.0065, 0.0965, 0.7479, -0.0983, -2.4260, -0.0219, -0.0484, 0.3360, -0.0124]
    + [-0.0320, 0.0437, 0.0000, 0.0000, 0.0570],
    dtype=np.float32,
)
OBS_STD = np.array(
    [0.2092, 0.2249, 0.0903, 4.4870, 4.4999, 4.6344, 0.4893, 0.2624, 2.6024, 0.2528]
    + [0.2541, 0.5348, 0.3333, 0.3333, 0.0455],
    dtype=np.float32,
)

# --------------------------------------------------------------------------------------
# The MuJoCo model, loaded once at import and put on the default device.

_XML_PATH = importlib.resources.files(__package__) / "drone.xml"
with importlib.resources.as_file(_XML_PATH) as _path:
    MJ_MODEL = mujoco.MjModel.from_xml_path(str(_path))
MJX_MODEL = mjx.put_model(MJ_MODEL)
_MJX_DATA0 = mjx.make_data(MJX_MODEL)
_BODY_ID = int(MJ_MODEL.body("drone").id)
MASS = float(MJ_MODEL.body_mass[_BODY_ID])
INERTIA = tuple(float(j) for j in MJ_MODEL.body_inertia[_BODY_ID])  # (Jx, Jy, Jz)
GRAVITY = float(-MJ_MODEL.opt.gravity[2])
DT = float(MJ_MODEL.opt.timestep)

_MAX_LINEAR_SPEED = 1e4  # m/s, numerical guard only (see module docstring)
_MAX_ANGULAR_SPEED = 1e4  # rad/s
_FLIP = jnp.array([1.0, -1.0, -1.0], jnp.float32)  # S = diag(1, -1, -1), MuJoCo <-> NED


# --------------------------------------------------------------------------------------
# Rotations


def _quat_to_mat(quat: jax.Array) -> jax.Array:
    """[4] unit quaternion (w, x, y, z), body -> world -> [3, 3] rotation matrix."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def _wrap_angle(angle: jax.Array) -> jax.Array:
    """Wrap to [-pi, pi) (atan2 can return +pi; the spec's interval excludes it)."""
    wrapped = jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi
    return jnp.where(wrapped >= jnp.pi, wrapped - 2 * jnp.pi, wrapped)


def _ned_rotation(quat_mj: jax.Array) -> jax.Array:
    """[4] MuJoCo body quaternion -> [3, 3] NED body-to-NED-world rotation S R S."""
    return _quat_to_mat(quat_mj) * _FLIP[:, None] * _FLIP[None, :]


def _euler_zyx_from_ned_rotation(rot: jax.Array) -> jax.Array:
    """[3, 3] Beard's R (body -> inertial) -> [3] (phi, theta, psi), each in [-pi, pi)."""
    phi = jnp.arctan2(rot[2, 1], rot[2, 2])
    theta = -jnp.arcsin(jnp.clip(rot[2, 0], -1.0, 1.0))
    psi = jnp.arctan2(rot[1, 0], rot[0, 0])
    return _wrap_angle(jnp.stack([phi, theta, psi]))


def euler_zyx_from_quat(quat_mj: jax.Array) -> jax.Array:
    """[4] MuJoCo body quaternion -> [3] NED roll, pitch, yaw (Z-Y-X), in [-pi, pi)."""
    return _euler_zyx_from_ned_rotation(_ned_rotation(quat_mj))


def _quat_from_euler_zyx(euler: jax.Array) -> jax.Array:
    """[3] NED (phi, theta, psi) -> [4] MuJoCo body quaternion (w, x, y, z).

    The NED quaternion is q_z(psi) q_y(theta) q_x(phi); conjugating by S (a half turn
    about x) maps its vector part (x, y, z) to (x, -y, -z).
    """
    half = 0.5 * jnp.asarray(euler, jnp.float32)
    cr, cp, cy = jnp.cos(half[0]), jnp.cos(half[1]), jnp.cos(half[2])
    sr, sp, sy = jnp.sin(half[0]), jnp.sin(half[1]), jnp.sin(half[2])
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    return jnp.stack([w, x, -y, -z])


# --------------------------------------------------------------------------------------
# The MJX body


@struct.dataclass
class MjxBody:
    """The drone's MuJoCo state: qpos [7] (x, y, z, quat wxyz), qvel [6] (world linear
    velocity, body angular velocity), MuJoCo's frame, float32."""

    qpos: jax.Array
    qvel: jax.Array

    @staticmethod
    def at_rest(position_ned: jax.Array) -> MjxBody:
        """Level and at rest at [3] NED position (n, e, h)."""
        return body_from_ned(position_ned, jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))

    def ned_state(self) -> jax.Array:
        """[12] float32 (n, e, h, u, v, w, phi, theta, psi, p, q, r), the reference layout."""
        rot_mj = _quat_to_mat(self.qpos[3:7])
        position = _FLIP * self.qpos[:3]
        velocity_body = _FLIP * (rot_mj.T @ self.qvel[:3])
        euler = _euler_zyx_from_ned_rotation(rot_mj * _FLIP[:, None] * _FLIP[None, :])
        rates = _FLIP * self.qvel[3:6]
        return jnp.concatenate([position, velocity_body, euler, rates]).astype(jnp.float32)

    def advance(
        self,
        thrust_z: jax.Array,
        torque: jax.Array,
        coriolis_quirk: jax.Array | float = 0.0,
        substeps: int = 1,
    ) -> MjxBody:
        """One agent step (DT) under NED body thrust F_z [] (down positive) and NED body
        torques [3]; `substeps` MuJoCo steps of DT / substeps, the body-frame wrench
        re-rotated into the world at each. `coriolis_quirk` in [0, 1] adds that fraction
        of the reference simulator's Coriolis error as a body force (see `quirk_force`)."""
        model = MJX_MODEL
        if substeps != 1:
            model = MJX_MODEL.replace(opt=MJX_MODEL.opt.replace(timestep=DT / substeps))
        thrust_body = jnp.stack([0.0, 0.0, thrust_z]).astype(jnp.float32)  # NED body
        torque_body_mj = (_FLIP * torque).astype(jnp.float32)

        def one_step(data, _):
            rot = _quat_to_mat(data.qpos[3:7])
            ned = MjxBody(qpos=data.qpos, qvel=data.qvel).ned_state()
            force_body = thrust_body + coriolis_quirk * quirk_force(ned)
            wrench = jnp.concatenate([rot @ (_FLIP * force_body), rot @ torque_body_mj])
            xfrc = jnp.zeros_like(data.xfrc_applied).at[_BODY_ID].set(wrench)
            return mjx.step(model, data.replace(xfrc_applied=xfrc)), None

        data = _MJX_DATA0.replace(qpos=self.qpos, qvel=self.qvel)
        data, _ = jax.lax.scan(one_step, data, None, length=substeps)
        qvel = jnp.concatenate(
            [
                jnp.clip(data.qvel[:3], -_MAX_LINEAR_SPEED, _MAX_LINEAR_SPEED),
                jnp.clip(data.qvel[3:6], -_MAX_ANGULAR_SPEED, _MAX_ANGULAR_SPEED),
            ]
        )
        return MjxBody(qpos=data.qpos.astype(jnp.float32), qvel=qvel.astype(jnp.float32))


def quirk_force(ned_state: jax.Array) -> jax.Array:
    """[12] NED state -> [3] NED body force m * omega x ((u, v, w) - (phi, theta, psi)).

    The reference code's translational equation reads (u, v, w) from the Euler angles in
    its Coriolis term: it has -omega x euler where -omega x v_body belongs. Adding this
    force to correct rigid-body physics turns one into the other (in continuous time).
    """
    velocity_body, euler, rates = ned_state[3:6], ned_state[6:9], ned_state[9:12]
    return MASS * jnp.cross(rates, velocity_body - euler)


def body_from_ned(
    position: jax.Array, velocity_body: jax.Array, euler: jax.Array, rates: jax.Array
) -> MjxBody:
    """An `MjxBody` from NED quantities: position (n, e, h) [3], body velocity (u, v, w)
    [3], Z-Y-X Euler angles (phi, theta, psi) [3], body rates (p, q, r) [3]."""
    quat = _quat_from_euler_zyx(euler)
    rot_mj = _quat_to_mat(quat)
    qpos = jnp.concatenate([_FLIP * jnp.asarray(position, jnp.float32), quat])
    velocity_world = rot_mj @ (_FLIP * jnp.asarray(velocity_body, jnp.float32))
    qvel = jnp.concatenate([velocity_world, _FLIP * jnp.asarray(rates, jnp.float32)])
    return MjxBody(qpos=qpos.astype(jnp.float32), qvel=qvel.astype(jnp.float32))


# --------------------------------------------------------------------------------------
# Params, task quantities


@struct.dataclass
class DroneParams:
    """Task constants (a pytree, so they can be vmapped). The body (mass, inertia,
    gravity, dt) is fixed in drone.xml and exposed as MASS, INERTIA, GRAVITY, DT.

    Target sampling: three draws U(target_draw_low, target_draw_high); n and e get
    `target_xy_offset`; h = draw * target_h_scale + target_h_offset.
    """

    action_noise_std: float = 0.05  # standard deviation of the per-step action noise
    max_upward_acc: float = 20.0  # thrust acceleration at a0 = -1 (m/s^2)
    max_angular_acc: float = 1.0  # rad/s^2 at |a_i| = 1
    bound_xy: float = 40.0  # crash when |n| or |e| >= this
    bound_h_low: float = -100.0  # crash when h < this (100 m up)
    ground_h: float = 0.0  # crash when h >= this (touching the ground)
    start_h: float = -1.0
    target_radius: float = 3.0
    target_draw_low: float = -40.0
    target_draw_high: float = 0.0
    target_xy_offset: float = 20.0
    target_h_scale: float = 0.25
    target_h_offset: float = -3.0
    distance_coef: float = 0.01  # Reacher only
    success_bonus: float = 10.0  # Reacher only
    crash_penalty: float = 100.0  # 100 Reacher, 10 Stabilizer
    # 0: correct rigid-body physics (default). 1: the reference simulator's Coriolis quirk
    # (see `quirk_force`), with which the released pilots were trained; values between
    # blend the two.
    coriolis_quirk: float = 0.0
    time_limit: int = 1000  # agent steps; ends as truncated


def validate_params(params: DroneParams) -> DroneParams:
    """Check concrete params (scalars or batched arrays); raise ValueError naming the
    field. Call before jit; returns params unchanged."""
    if not isinstance(params, DroneParams):
        raise ValueError(f"expected DroneParams, got {type(params).__name__}")
    values = {f.name: np.asarray(getattr(params, f.name)) for f in dataclasses.fields(params)}
    for name, value in values.items():
        if not np.issubdtype(value.dtype, np.number) or not np.all(np.isfinite(value)):
            raise ValueError(f"DroneParams.{name} must be finite numbers, got {value!r}")

    def require(ok, message):
        if not np.all(ok):
            raise ValueError(f"DroneParams: {message}")

    v = values
    require(v["action_noise_std"] >= 0, "action_noise_std must be >= 0")
    require(v["max_upward_acc"] > GRAVITY, f"max_upward_acc must exceed g = {GRAVITY}")
    require(v["max_angular_acc"] > 0, "max_angular_acc must be > 0")
    require(v["bound_xy"] > 0, "bound_xy must be > 0")
    require(v["bound_h_low"] < v["start_h"], "start_h must be above bound_h_low")
    require(v["start_h"] < v["ground_h"], "start_h must be above the ground (h < ground_h)")
    require(v["target_radius"] > 0, "target_radius must be > 0")
    require(v["target_draw_low"] < v["target_draw_high"], "target_draw_low < target_draw_high")
    require(v["target_h_scale"] > 0, "target_h_scale must be > 0")
    xy_lo = v["target_draw_low"] + v["target_xy_offset"]
    xy_hi = v["target_draw_high"] + v["target_xy_offset"]
    require(
        (np.abs(xy_lo) < v["bound_xy"]) & (np.abs(xy_hi) < v["bound_xy"]),
        "target n/e range must lie inside the xy bounds",
    )
    h_lo = v["target_draw_low"] * v["target_h_scale"] + v["target_h_offset"]
    h_hi = v["target_draw_high"] * v["target_h_scale"] + v["target_h_offset"]
    require(
        (h_lo > v["bound_h_low"]) & (h_hi < v["ground_h"]),
        "target h range must lie between bound_h_low and ground_h",
    )
    require(v["distance_coef"] >= 0, "distance_coef must be >= 0")
    require(
        (v["coriolis_quirk"] >= 0) & (v["coriolis_quirk"] <= 1), "coriolis_quirk must be in [0, 1]"
    )
    require(v["crash_penalty"] >= 0, "crash_penalty must be >= 0 (it is subtracted)")
    time_limit = v["time_limit"]
    require(np.issubdtype(time_limit.dtype, np.integer), "time_limit must be an integer")
    require(time_limit >= 1, "time_limit must be >= 1")
    return params


def action_to_force_torque(action: jax.Array, params: DroneParams) -> tuple[jax.Array, jax.Array]:
    """[4] applied action in [-1, 1] -> (NED body F_z [] down positive, NED body torques [3])."""
    thrust_range = params.max_upward_acc - GRAVITY
    thrust_z = -MASS * (thrust_range * -action[0] + GRAVITY)
    torque = params.max_angular_acc * action[1:4] * jnp.asarray(INERTIA, jnp.float32)
    return thrust_z.astype(jnp.float32), torque.astype(jnp.float32)


def shaping(ned_state: jax.Array) -> jax.Array:
    """[12] NED state -> [] -||(u,v,w)|| - ||(p,q,r)|| - ||(phi,theta)|| (unscaled)."""
    return (
        -jnp.linalg.norm(ned_state[3:6])
        - jnp.linalg.norm(ned_state[9:12])
        - jnp.linalg.norm(ned_state[6:8])
    )


def observe(ned_state: jax.Array, target: jax.Array) -> jax.Array:
    """[12] NED state, [3] NED target -> [15] float32 observation (spec layout)."""
    scale = jnp.asarray(OBS_POSITION_SCALE, jnp.float32)
    position = ned_state[:3]
    return jnp.concatenate([position / scale, ned_state[3:12], (target - position) / scale]).astype(
        jnp.float32
    )


def normalize_obs(obs: jax.Array) -> jax.Array:
    """[..., 15] raw observation -> (obs - OBS_MEAN) / max(OBS_STD, 0.01)."""
    return (obs - OBS_MEAN) / np.maximum(OBS_STD, 0.01)


@struct.dataclass
class DronePipelineState:
    """body: MjxBody (or a reference body); target [3] NED (n, e, h); prev_shaping []."""

    body: Any
    target: jax.Array
    prev_shaping: jax.Array


def _raw_key(key: jax.Array) -> jax.Array:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def _sanitize_action(action: jax.Array) -> jax.Array:
    action = jnp.asarray(action)
    if action.shape != (ACTION_SIZE,):
        raise ValueError(
            f"drone action must have shape ({ACTION_SIZE},) per env, got {action.shape}; "
            "vmap over envs for a batch"
        )
    action = action.astype(jnp.float32)
    return jnp.where(jnp.isfinite(action), action, 0.0)


@dataclasses.dataclass(frozen=True)
class DroneWorld:
    """A drone world: pure `reset(key, params)` and `step(state, action, params)` for one
    env (vmap for a batch). `goal_in_reward`: Reacher (True) or Stabilizer (False).
    `body_at_rest`: makes the body; `MjxBody.at_rest` here, the reference integrator in
    envs/drone_reference.py. `substeps`: MuJoCo steps per agent step (1 by default)."""

    name: str
    goal_in_reward: bool
    body_at_rest: Callable[[jax.Array], Any] = MjxBody.at_rest
    substeps: int = 1
    observation_size: int = OBSERVATION_SIZE
    action_size: int = ACTION_SIZE

    def default_params(self) -> DroneParams:
        return DroneParams(crash_penalty=100.0 if self.goal_in_reward else 10.0)

    def reset(self, key: jax.Array, params: DroneParams) -> State:
        """key [2] uint32 (or a typed key) -> the first State of an episode."""
        rng, target_key = jax.random.split(_raw_key(jnp.asarray(key)))
        draws = jax.random.uniform(
            target_key,
            (3,),
            jnp.float32,
            minval=params.target_draw_low,
            maxval=params.target_draw_high,
        )
        target = jnp.stack(
            [
                draws[0] + params.target_xy_offset,
                draws[1] + params.target_xy_offset,
                draws[2] * params.target_h_scale + params.target_h_offset,
            ]
        ).astype(jnp.float32)
        start = jnp.stack([0.0, 0.0, jnp.asarray(params.start_h, jnp.float32)])
        body = self.body_at_rest(start)
        ned = body.ned_state()
        zero = jnp.zeros((), jnp.float32)
        obs = observe(ned, target)
        info = first_info(
            rng,
            obs,
            distance=jnp.linalg.norm(target - ned[:3]).astype(jnp.float32),
            applied_action=jnp.zeros((ACTION_SIZE,), jnp.float32),
        )
        pipeline_state = DronePipelineState(
            body=body, target=target, prev_shaping=shaping(ned).astype(jnp.float32)
        )
        return State(
            pipeline_state=pipeline_state,
            obs=obs,
            reward=zero,
            done=zero,
            metrics={},
            info=info,
        )

    def step(self, state: State, action: jax.Array, params: DroneParams) -> State:
        """One agent step (DT = 0.02 s). action [4]; NaN/inf components count as 0."""
        clean_action = _sanitize_action(action)
        rng, noise_key = jax.random.split(state.info["rng"])
        noise = params.action_noise_std * jax.random.normal(noise_key, (ACTION_SIZE,))
        applied_action = jnp.clip(clean_action + noise, -1.0, 1.0).astype(jnp.float32)
        thrust_z, torque = action_to_force_torque(applied_action, params)

        previous = state.pipeline_state
        moved = previous.body.advance(
            thrust_z, torque, params.coriolis_quirk, substeps=self.substeps
        )
        moved_ned = moved.ned_state()
        finite = jnp.all(jnp.isfinite(moved_ned))
        body = jax.tree.map(lambda new, old: jnp.where(finite, new, old), moved, previous.body)
        ned = jnp.where(finite, moved_ned, previous.body.ned_state())

        position = ned[:3]
        out_of_bounds = (
            (jnp.abs(position[0]) >= params.bound_xy)
            | (jnp.abs(position[1]) >= params.bound_xy)
            | (position[2] < params.bound_h_low)
            | (position[2] >= params.ground_h)
        )
        crash = out_of_bounds | ~finite
        distance = jnp.linalg.norm(previous.target - position)
        new_shaping = shaping(ned)
        reward = new_shaping - previous.prev_shaping
        if self.goal_in_reward:
            success = (distance < params.target_radius) & ~crash
            reward = reward - params.distance_coef * distance
            reward = reward + jnp.where(success, params.success_bonus, 0.0)
        else:
            success = jnp.zeros((), bool)
        reward = reward - jnp.where(crash, params.crash_penalty, 0.0)

        steps = state.info["steps"] + 1
        terminated = crash | success
        timeout = (steps >= params.time_limit) & ~terminated
        done = terminated | timeout
        f32 = jnp.float32
        info = dict(state.info)
        info.update(
            rng=rng,
            steps=steps,
            terminated=terminated.astype(f32),
            truncated=timeout.astype(f32),
            success=success.astype(f32),
            crash=crash.astype(f32),
            timeout=timeout.astype(f32),
            distance=distance.astype(f32),
            applied_action=applied_action,
        )
        pipeline_state = DronePipelineState(
            body=body, target=previous.target, prev_shaping=new_shaping.astype(f32)
        )
        return state.replace(
            pipeline_state=pipeline_state,
            obs=observe(ned, previous.target),
            reward=reward.astype(f32),
            done=done.astype(f32),
            info=info,
        )


DRONE_REACHER = DroneWorld(name="drone_reacher", goal_in_reward=True)
DRONE_STABILIZER = DroneWorld(name="drone_stabilizer", goal_in_reward=False)
