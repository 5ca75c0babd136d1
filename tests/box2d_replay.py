"""Replay the recorded Box2D Lunar Lander episodes in the JAX world.

The traces (`../shared/box2d_traces/traces.npz`, see its README) hold every random draw
of the original world, so an episode can be restarted from its recorded terrain, pad
and initial force and flown open loop with its recorded actions and dispersions. This
module does that for all episodes at once (vmap over episodes, scan over steps) and
summarises where our bodies follow Box2D's. Used by tests/test_lunar_replay.py and
benchmarks/lunar_fidelity.py; does no I/O except reading the trace file.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rsajax.envs import lunar

TRACES = Path(__file__).resolve().parents[2] / "shared" / "box2d_traces" / "traces.npz"
BODY_FIELDS = ("origin_x", "origin_y", "com_x", "com_y", "angle", "vel_x", "vel_y", "angvel")
BODY_NAMES = ("hull", "leg0", "leg1")


def load_traces(path: Path | str = TRACES) -> dict[str, np.ndarray]:
    """The trace file as a dict of numpy arrays; FileNotFoundError if absent."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Box2D traces not found at {path}")
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _col(tr, name):
    return list(tr["columns"]).index(name)


def padded_episodes(tr: dict[str, np.ndarray], episodes=None) -> dict[str, np.ndarray]:
    """Per-episode arrays padded to the longest episode, with a validity mask.

    Returns actions, dispersions [E, T, 2]; bodies [E, T, 3, 8] (BODY_FIELDS per body);
    contacts [E, T, 2]; obs [E, T, 31]; reward, done, success, crash, game_over,
    hull_awake [E, T]; mask [E, T]; length [E]; and the per-episode reset inputs.
    """
    if episodes is None:
        episodes = np.arange(len(tr["ep_start"]))
    episodes = np.asarray(episodes)
    lengths = (tr["ep_end"] - tr["ep_start"])[episodes]
    t_max = int(lengths.max())
    steps = tr["steps"]
    n = len(episodes)
    out = {
        "actions": np.zeros((n, t_max, 2)),
        "dispersions": np.zeros((n, t_max, 2)),
        "bodies": np.zeros((n, t_max, 3, len(BODY_FIELDS))),
        "contacts": np.zeros((n, t_max, 2)),
        "obs": np.zeros((n, t_max, 31)),
        "mask": np.zeros((n, t_max), bool),
    }
    for key in ("reward", "done", "success", "crash", "game_over", "hull_awake"):
        out[key] = np.zeros((n, t_max))
    body_cols = [[_col(tr, f"{b}_{f}") for f in BODY_FIELDS] for b in BODY_NAMES]  # [3, 8]
    obs_cols = [_col(tr, f"obs{i}") for i in range(31)]
    for row, e in enumerate(episodes):
        rows = steps[tr["ep_start"][e] : tr["ep_end"][e]]
        t = len(rows)
        out["actions"][row, :t] = rows[:, [_col(tr, "action0"), _col(tr, "action1")]]
        out["dispersions"][row, :t] = rows[:, [_col(tr, "dispersion0"), _col(tr, "dispersion1")]]
        out["bodies"][row, :t] = rows[:, np.asarray(body_cols)]
        out["contacts"][row, :t] = rows[:, [_col(tr, "leg0_contact"), _col(tr, "leg1_contact")]]
        out["obs"][row, :t] = rows[:, obs_cols]
        out["mask"][row, :t] = True
        for key in ("reward", "done", "success", "crash", "game_over", "hull_awake"):
            out[key][row, :t] = rows[:, _col(tr, key)]
    out["length"] = lengths
    out["episodes"] = episodes
    out["reset_draws"] = tr["ep_reset_draws"][episodes]
    out["pad_chunk"] = tr["ep_pad_chunk"][episodes]
    out["init"] = tr["ep_init"][episodes]
    out["terrain"] = tr["ep_terrain"][episodes]
    out["ep_success"] = tr["ep_success"][episodes]
    out["ep_crash"] = tr["ep_crash"][episodes]
    return out


def body_table(ps: lunar.LunarState, params: lunar.LunarParams) -> jax.Array:
    """Our bodies in the traces' layout: [3, 8] (BODY_FIELDS for hull, leg0, leg1)."""
    b = ps.bodies
    origin = lunar.hull_origin(b, params)
    origins = jnp.stack([origin, b.com[1], b.com[2]])
    return jnp.concatenate([origins, b.com, b.angle[:, None], b.vel, b.angvel[:, None]], axis=-1)


def replay(ep: dict[str, np.ndarray], params=None, world=lunar.LUNAR_LANDER):
    """Reset from each episode's draws, then step its recorded actions/dispersions.

    Returns numpy dict: init_bodies [E, 3, 8], init_obs [E, 31], bodies [E, T, 3, 8],
    contacts [E, T, 2], obs [E, T, 31], reward, done, success, crash, game_over [E, T]
    (steps after our own episode end keep stepping the finished world; use the masks).
    """
    params = lunar.LunarParams() if params is None else params
    draws = jnp.asarray(ep["reset_draws"], jnp.float32)
    pad = jnp.asarray(ep["pad_chunk"], jnp.int32)

    def one(draw, pad_chunk, actions, dispersions):
        state = world.reset_from_draws(
            jax.random.PRNGKey(0), draw[:12], pad_chunk, draw[12:14], jnp.zeros(3), params
        )
        init = (body_table(state.pipeline_state, params), state.obs)

        def body(state, xs):
            a, d = xs
            nxt = world.step_with_dispersion(state, a, d, params)
            ps = nxt.pipeline_state
            out = dict(
                bodies=body_table(ps, params),
                contacts=ps.memory.leg_contact.astype(jnp.float32),
                obs=nxt.obs,
                reward=nxt.reward,
                done=nxt.done,
                success=nxt.info["success"],
                crash=nxt.info["crash"],
                game_over=ps.memory.hull_touching.astype(jnp.float32),
            )
            return nxt, out

        _, outs = jax.lax.scan(body, state, (actions, dispersions))
        return init, outs

    fn = jax.jit(jax.vmap(one))
    (init_b, init_o), outs = fn(
        draws,
        pad,
        jnp.asarray(ep["actions"], jnp.float32),
        jnp.asarray(ep["dispersions"], jnp.float32),
    )
    res = {k: np.asarray(v) for k, v in outs.items()}
    res["init_bodies"] = np.asarray(init_b)
    res["init_obs"] = np.asarray(init_o)
    return res


def init_reference(ep):
    """Box2D's bodies after reset in our layout [E, 3, 8] and its observation [E, 31]."""
    init = ep["init"]
    bodies = init[:, :24].reshape(-1, 3, 8)
    return bodies, init[:, 26:57]


def first_true(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Index of the first True along the last axis where mask, else -1."""
    x = x & mask
    idx = np.argmax(x, axis=-1)
    return np.where(x.any(axis=-1), idx, -1)


def summarise(ep, res, tol=1e-3) -> list[dict]:
    """Per-episode agreement of our replay with Box2D.

    free_flight_steps: steps before Box2D's first leg contact or game over;
    free_flight_err: max abs error of hull/leg positions, angles, velocities over them;
    first_contact (ours, box2d): first step with any leg contact flag;
    diverge_step: first step where the hull origin differs by more than `tol`;
    outcome (ours, box2d): "success", "crash" or "none" at Box2D's episode end.
    """
    rows = []
    mask = ep["mask"]
    ref_contact = ep["contacts"] > 0.5
    our_contact = res["contacts"] > 0.5
    for i, e in enumerate(ep["episodes"]):
        t = int(ep["length"][i])
        m = mask[i]
        touch_ref = (ref_contact[i].any(-1) | (ep["game_over"][i] > 0.5)) & m
        ff = int(np.argmax(touch_ref)) if touch_ref.any() else t
        err = np.abs(res["bodies"][i, :ff] - ep["bodies"][i, :ff])
        hull_err = np.abs(res["bodies"][i, :, 0, :2] - ep["bodies"][i, :, 0, :2]).max(-1)
        div = np.argmax((hull_err > tol) & m) if ((hull_err > tol) & m).any() else -1
        fc_ours = first_true(our_contact[i].any(-1), m)
        fc_ref = first_true(ref_contact[i].any(-1), m)
        # our outcome: the first step our world ended, within Box2D's episode length
        ours_done = (res["done"][i] > 0.5) & m
        end = int(np.argmax(ours_done)) if ours_done.any() else t - 1
        ours = (
            "crash"
            if res["crash"][i, end] > 0.5
            else ("success" if res["success"][i, end] > 0.5 else "none")
        )
        ref = "crash" if ep["ep_crash"][i] else ("success" if ep["ep_success"][i] else "none")
        rows.append(
            dict(
                episode=int(e),
                length=t,
                free_flight_steps=ff,
                free_flight_err=float(err.max()) if ff > 0 else 0.0,
                diverge_step=int(div),
                first_contact_ours=int(fc_ours),
                first_contact_box2d=int(fc_ref),
                end_ours=end + 1 if ours_done.any() else -1,
                outcome_ours=ours,
                outcome_box2d=ref,
                contact_agreement=float((our_contact[i] == ref_contact[i])[m].mean()),
            )
        )
    return rows
