# What hiding the goal costs the lunar noisy copilot, and which setting buys it back.
# Base: the paper-exact noisy preset (configs/paper/lunar_noisy.yaml: sees the goal,
# gamma 0.99, initial lambda 10, time-limit ends terminal, the original loss form, batch-
# wide pilot draws). Grid: {sees goal, goal-blind} x {gamma 0.99, 0.999} x {initial
# lambda 10, 20}; then the time-limit treatment at gamma 0.99 / lambda 10 (bootstrapped
# instead of terminal), and this project's earlier preset settings (goal-blind, lambda 20,
# bootstrapped time limits, value and entropy inside the multiplier's factor, per-env
# pilot draws), all three seeds each. Arm names: goal|blind, g99|g999, l10|l20.
#   python -m rsajax.sweep --config configs/ablation_lunar_noisy.yaml --run-dir RUN \
#       --set total_steps=40370176
seeds: [0, 1, 2]
variants:
  - {preset: paper/lunar_noisy.yaml, name: goal_g99_l10}
  - {preset: paper/lunar_noisy.yaml, name: goal_g99_l20, set: [lagrange.init=20]}
  - {preset: paper/lunar_noisy.yaml, name: goal_g999_l10, set: [ppo.gamma=0.999]}
  - {preset: paper/lunar_noisy.yaml, name: goal_g999_l20, set: [ppo.gamma=0.999, lagrange.init=20]}
  - {preset: paper/lunar_noisy.yaml, name: blind_g99_l10, set: [copilot.sees_goal=false]}
  - preset: paper/lunar_noisy.yaml
    name: blind_g99_l20
    set: [copilot.sees_goal=false, lagrange.init=20]
  - preset: paper/lunar_noisy.yaml
    name: blind_g999_l10
    set: [copilot.sees_goal=false, ppo.gamma=0.999]
  - preset: paper/lunar_noisy.yaml
    name: blind_g999_l20
    set: [copilot.sees_goal=false, ppo.gamma=0.999, lagrange.init=20]
  - preset: paper/lunar_noisy.yaml
    name: goal_g99_l10_bootstrap
    set: [ppo.time_limit=bootstrap]
  - preset: paper/lunar_noisy.yaml
    name: blind_g99_l10_bootstrap
    set: [copilot.sees_goal=false, ppo.time_limit=bootstrap]
  - preset: paper/lunar_noisy.yaml
    name: blind_g99_l20_earlier
    set: [copilot.sees_goal=false, lagrange.init=20, ppo.time_limit=bootstrap,
          ppo.loss_form=scaled, pilot.shared_draws=false]
