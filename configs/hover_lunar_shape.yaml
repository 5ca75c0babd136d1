# Issue 33, item 2: the paper-exact noisy preset (configs/paper/lunar_noisy.yaml) with
# batch-wide and per-env pilot draws, for the arms that change the collection shape at a
# fixed 32768-transition update (2048 x 16, 512 x 64, 256 x 128; the paper's 32 x 1024 on
# the CPU) or env.stagger_start; the shape comes from the command line
# (benchmarks/device/recipe_sweeps.sh, NAMES=hover16_sync hover64 hover128).
seeds: [0, 1, 2]
variants:
  - {preset: paper/lunar_noisy.yaml, name: noisy}
  - {preset: paper/lunar_noisy.yaml, name: noisy_perenv, set: [pilot.shared_draws=false]}
