# The paper's three Lunar Lander copilots (Table I's laggy, noisy and imitation rows) x
# three seeds, trained in one vmapped call: `python -m rsajax.sweep --config
# configs/sweep_lunar_3x3.yaml --run-dir runs/lunar_3x3`. Each run is its preset as it
# stands (paper settings, 32 envs x 1024 steps); the nine share one compile and every
# update runs for all nine at once (docs/training.md, "Several seeds and sweeps").
members:
  - lunar_laggy.yaml
  - lunar_noisy.yaml
  - lunar_imitation.yaml
seeds: [0, 1, 2]
