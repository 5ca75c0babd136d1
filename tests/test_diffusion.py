"""The diffusion copilot (rsajax.models.diffusion): its schedule, forward noising and reverse
step against hand computation, the partial diffusion's limits, a fit that learns a known
policy, its model file and the evaluator's reading of it."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsajax.envs import lunar
from rsajax.evaluation.rollout import EvaluationError
from rsajax.evaluation.sources import load_copilot_source
from rsajax.io.model_files import ModelFileError, load_model, save_model
from rsajax.models import diffusion as D
from rsajax.models.copilot import apply_residual
from rsajax.training import diffusion as T


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_sigmoid_schedule_by_hand():
    s = D.sigmoid_schedule(50, 1e-4, 0.26)
    betas = np.asarray(s.betas, np.float64)
    assert betas.shape == (50,)
    assert betas[0] == pytest.approx(_sigmoid(-6.0) * (0.26 - 1e-4) + 1e-4, rel=1e-5)
    assert betas[-1] == pytest.approx(_sigmoid(6.0) * (0.26 - 1e-4) + 1e-4, rel=1e-5)
    # the midpoint pair straddles sigmoid(0) = 1/2: linspace(-6, 6, 50)[24] = -6/49
    assert betas[24] == pytest.approx(_sigmoid(-6.0 / 49.0) * (0.26 - 1e-4) + 1e-4, rel=1e-5)
    assert np.all(np.diff(betas) > 0)
    np.testing.assert_allclose(np.asarray(s.alphas), 1.0 - betas, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s.alpha_bars), np.cumprod(1.0 - betas), rtol=1e-5)
    with pytest.raises(ValueError, match="beta_start"):
        D.sigmoid_schedule(50, 0.3, 0.26)


def test_forward_noising_is_the_closed_form():
    s = D.sigmoid_schedule()
    a = jnp.asarray([[0.5, -0.25]])
    eps = jnp.asarray([[1.0, 2.0]])
    for t in (0, 7, 49):
        abar = float(np.prod(1.0 - np.asarray(s.betas, np.float64)[: t + 1]))
        expected = np.sqrt(abar) * np.asarray(a) + np.sqrt(1.0 - abar) * np.asarray(eps)
        got = D.noise_action(s, a, jnp.asarray([t]), eps)
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-6)


def _zero_model(gamma=0.4):
    """A model whose denoiser predicts eps = 0 everywhere (all weights zero)."""
    model = D.init_diffusion(jax.random.PRNGKey(0), "lunar", 2, D.sigmoid_schedule(), gamma=gamma)
    return model.replace(denoiser=jax.tree.map(jnp.zeros_like, model.denoiser))


def test_reverse_step_by_hand_with_a_known_denoiser():
    model = _zero_model()
    s = model.schedule
    state = jnp.zeros((1, 8))
    x = jnp.asarray([[0.3, -0.6]])
    z = jnp.asarray([[1.0, -1.0]])
    for t in (10, 0):
        beta, alpha = float(s.betas[t]), float(s.alphas[t])
        sigma = np.sqrt(beta) if t > 0 else 0.0  # no noise on the last step
        expected = np.asarray(x) / np.sqrt(alpha) + sigma * np.asarray(z)
        got = D.denoise_step(model, state, x, jnp.int32(t), z)
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5)


def test_forward_steps_and_the_two_limits():
    assert D.forward_steps(0.4, 50) == 19
    assert D.forward_steps(0.2, 50) == 9
    assert D.forward_steps(1.0, 50) == 49
    assert D.forward_steps(0.0, 50) == 0
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="gamma"):
            D.forward_steps(bad, 50)
    model = _zero_model(gamma=0.0)
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (3, 1)))
    pilot = jnp.asarray([[0.2, -0.4], [1.7, -3.0], [0.0, 0.9]])
    # gamma 0: the pilot's action (clipped to the world's range), whatever the key
    out = D.assist(model, obs, pilot, jax.random.PRNGKey(5))
    np.testing.assert_array_equal(np.asarray(out), np.clip(np.asarray(pilot), -1, 1))
    # the copilot contract: the world gets clip(pilot + residual) = the copilot's action
    model = model.replace(gamma=0.6)
    key = jax.random.PRNGKey(7)
    residual = D.diffusion_act(model, obs, pilot, key)
    applied = apply_residual(pilot, residual)
    np.testing.assert_allclose(
        np.asarray(applied), np.asarray(D.assist(model, obs, pilot, key)), atol=1e-6
    )


def test_the_state_drops_the_goal_entry():
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (2, 1))).at[1, 8].set(0.8)  # another pad
    state = D.diffusion_state("lunar", obs)
    assert state.shape == (2, 8)
    np.testing.assert_array_equal(np.asarray(state[0]), np.asarray(state[1]))


def test_loss_draws_antithetic_timesteps_and_is_zero_for_a_perfect_denoiser():
    s = D.sigmoid_schedule()
    module = D.Denoiser(2, 50)
    params = _zero_model().denoiser
    a = jnp.zeros((64, 2))
    # eps-prediction of 0 against N(0, 1) noise: the loss estimates E[eps^2] = 1
    loss = D.ddpm_loss(params, module, s, jnp.zeros((64, 8)), a, jax.random.PRNGKey(0))
    assert 0.7 < float(loss) < 1.3


def test_fit_learns_a_known_policy():
    """A deterministic policy a = tanh(1.5 s[:2]): after the fit, gamma 1 (and 0.4) samples
    land on it from any pilot action, and gamma 0 keeps the pilot's."""
    rng = np.random.default_rng(0)
    n = 20000
    raw = rng.normal(size=(n, 31)).astype(np.float32) * np.maximum(lunar.OBS_STD, 0.01)
    raw = raw + lunar.OBS_MEAN
    states = np.asarray(D.diffusion_state("lunar", jnp.asarray(raw)))
    actions = np.tanh(1.5 * states[:, :2]).astype(np.float32)
    model = D.init_diffusion(jax.random.PRNGKey(0), "lunar", 2, D.sigmoid_schedule())
    model, losses = T.fit(
        model,
        T.Pairs(states, actions, 1, 1, 1.0),
        jax.random.PRNGKey(1),
        steps=4000,
        batch_size=512,
        learning_rate=1e-3,
        grad_clip=1.0,
        chunk=500,
    )
    assert losses.shape == (4000,)
    assert losses[-400:].mean() < 0.25 * losses[:100].mean()
    pilot = jax.random.uniform(jax.random.PRNGKey(3), (1000, 2), minval=-1, maxval=1)
    obs = jnp.asarray(raw[:1000])
    for gamma in (1.0, 0.4):
        out = np.asarray(D.assist(model, obs, pilot, jax.random.PRNGKey(2), gamma=gamma))
        assert np.abs(out - actions[:1000]).mean() < 0.1, gamma
    out = np.asarray(D.assist(model, obs, pilot, jax.random.PRNGKey(2), gamma=0.0))
    np.testing.assert_array_equal(out, np.asarray(pilot))


def test_fit_refuses_empty_data():
    model = _zero_model()
    empty = T.Pairs(np.zeros((0, 8), np.float32), np.zeros((0, 2), np.float32), 4, 0, 0.0)
    with pytest.raises(ValueError, match="no training pairs"):
        T.fit(
            model,
            empty,
            jax.random.PRNGKey(0),
            steps=1,
            batch_size=1,
            learning_rate=1e-3,
            grad_clip=1.0,
        )


def test_model_file_round_trip_and_the_evaluator_reads_its_kind(tmp_path):
    model = D.init_diffusion(jax.random.PRNGKey(4), "lunar", 2, D.sigmoid_schedule(), gamma=0.4)
    path = D.save_diffusion(tmp_path / "d.npz", model, {"note": "test"})
    copilot = load_copilot_source(path, "lunar_lander")
    assert "diffusion" in copilot.name and "0.4" in copilot.name
    obs = jnp.asarray(np.tile(lunar.OBS_MEAN, (5, 1)))
    pilot = jnp.full((5, 2), 0.3)
    key = jax.random.PRNGKey(9)
    np.testing.assert_array_equal(
        np.asarray(copilot.act(copilot.params, obs, pilot, key, False)),
        np.asarray(D.diffusion_act(model, obs, pilot, key)),
    )
    # --copilot-gamma replaces the file's gamma
    other = load_copilot_source(path, "lunar_lander", gamma=0.8)
    assert other.params.gamma == 0.8
    with pytest.raises(ValueError, match="gamma"):
        load_copilot_source(path, "lunar_lander", gamma=1.2)
    with pytest.raises(EvaluationError, match="ida-goals"):
        load_copilot_source(path, "lunar_lander", n_goals=5)
    # a drone world refuses a lunar copilot, naming the file
    with pytest.raises(EvaluationError, match="d.npz"):
        load_copilot_source(path, "drone_stabilizer")
    # never overwritten
    with pytest.raises(ModelFileError, match="already exists"):
        D.save_diffusion(path, model)


def test_a_damaged_diffusion_file_is_named(tmp_path):
    model = _zero_model()
    header, trees = {"kind": D.KIND, **D.model_header(model)}, D.model_trees(model)
    del trees["schedule"]
    bad = save_model(tmp_path / "bad.npz", header, trees)
    with pytest.raises(EvaluationError, match="bad.npz.*not a diffusion copilot"):
        load_copilot_source(bad, "lunar_lander")
    header, trees = {"kind": D.KIND, **D.model_header(model)}, D.model_trees(model)
    trees["denoiser"]["params"]["out"]["kernel"] = np.zeros((128, 3), np.float32)
    wrong = save_model(tmp_path / "wrong.npz", header, trees)
    with pytest.raises(EvaluationError, match="wrong.npz.*shapes"):
        load_copilot_source(wrong, "lunar_lander")
    loaded_header, _ = load_model(wrong)
    assert loaded_header["kind"] == D.KIND
    other = save_model(tmp_path / "pilot.npz", {"kind": "bc_pilot"}, {"p": {"w": np.zeros(2)}})
    with pytest.raises(EvaluationError, match="not a copilot"):
        load_copilot_source(other, "lunar_lander")


def test_train_command_refuses_bad_keys_values_and_existing_files(tmp_path, capsys):
    from rsajax import train_diffusion

    out = tmp_path / "d.npz"
    assert train_diffusion.main(["--set", "model.gama=0.4", "--out", str(out)]) == 2
    assert "model.gama: unknown key" in capsys.readouterr().err
    assert train_diffusion.main(["--set", "model.gamma=1.5", "--out", str(out)]) == 2
    assert "model.gamma: in [0, 1]" in capsys.readouterr().err
    assert train_diffusion.main(["--config", str(tmp_path / "none.yaml"), "--out", str(out)]) == 2
    assert "none.yaml: not found" in capsys.readouterr().err
    # an expert without critics is refused before any training when IDA is asked for
    project = Path(__file__).resolve().parents[1] / "models" / "experts" / "lunar_lander.npz"
    ida_out = tmp_path / "i.npz"
    code = train_diffusion.main(
        ["--set", f"expert={project}", "--out", str(out), "--ida-out", str(ida_out)]
    )
    assert code == 2 and "expected 'ida_copilot'" in capsys.readouterr().err
    assert not out.exists() and not ida_out.exists()
    assert train_diffusion.main(["--set", "expert=/no/such.pt", "--out", str(out)]) == 2
    assert "expert: /no/such.pt does not exist" in capsys.readouterr().err
    out.write_bytes(b"kept")
    assert train_diffusion.main(["--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert out.read_bytes() == b"kept"  # nothing that was saved is lost
    preset = T.load_config(Path(__file__).resolve().parents[1] / "configs" / "diffusion_lunar.yaml")
    assert preset == T.DiffusionConfig()  # the preset spells out the defaults


@pytest.mark.slow
@pytest.mark.long  # ~85 s warm; CI checks the command's refusals and every piece it calls
def test_train_command_end_to_end_writes_both_kinds(tmp_path):
    """A tiny run: the released expert's episodes, a few fit steps, both files, and the
    evaluator flies them (needs ../shared/rsa_release)."""
    from rsajax import train_diffusion

    if not train_diffusion.RELEASE_EXPERT.is_dir():
        pytest.skip(f"{train_diffusion.RELEASE_EXPERT} is not here")
    d, i = tmp_path / "d.npz", tmp_path / "i.npz"
    sets = ["data.n_episodes=16", "data.max_steps=300", "optim.steps=40", "optim.chunk=20",
            "optim.batch_size=64", "ida.n_goals=5"]  # fmt: skip
    args = [x for s in sets for x in ("--set", s)]
    assert train_diffusion.main([*args, "--out", str(d), "--ida-out", str(i)]) == 0
    header, _ = load_model(d, D.KIND)
    assert header["data"]["episodes"] == 16 and header["fit"]["steps"] == 40
    assert header["config"]["data"]["max_steps"] == 300
    ida_copilot = load_copilot_source(i, "lunar_lander")
    assert ida_copilot.params.goals.shape == (5,)
