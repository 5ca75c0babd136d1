# Table I's noisy Lunar Lander copilot, six seeds in one vmapped call:
# `python -m rsajax.sweep --config configs/sweep_lunar_noisy.yaml --run-dir runs/noisy6`.
# The noisy row is the one whose targets (issue 5) the 3x3 sweep's 11.5M steps did not
# reach and whose seeds diverged (one hovered); six seeds show the spread of one setting
# rather than one lucky or unlucky draw. Each run is lunar_noisy.yaml as it stands.
members:
  - lunar_noisy.yaml
seeds: [0, 1, 2, 3, 4, 5]
