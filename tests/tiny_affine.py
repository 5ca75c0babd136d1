"""The tiny training setup the trainer's tests share, on the zero-cost affine world.

Updates of 4 envs x 16 steps (64 env steps); warm-up covers the first 2 updates and
lambda thaws from update 4 (steps before >= 192); d = +100 per episode cannot be met
(rewards are negative), so the constraint is violated and lambda must grow. Sharing it
means the tests share one compiled chunk (and the persistent compile cache). Each test
module adds its own `log.*` and `total_steps` settings.
"""

TINY_AFFINE = [
    "env.name=affine",
    "env.fuel_term=false",
    "env.n_envs=4",
    "pilot.kind=noisy",
    "ppo.rollout_steps=16",
    "ppo.minibatch_size=32",
    "ppo.epochs=2",
    "ppo.hidden=[32, 32]",
    "ppo.warmup_steps=128",
    "lagrange.start_step=192",
    "lagrange.threshold=100",
    "lagrange.lr=0.05",
    "log.updates_per_chunk=1",
]
