# Table I's lunar copilot rows with the paper-exact presets (configs/paper/lunar_*.yaml),
# three seeds each, beside the same presets made goal-blind (copilot.sees_goal=false:
# what hiding the goal costs each row), and the imitation copilot trained on three of the
# release's six people (bc0-bc2), to be flown by the other three (unseen pilots).
# The same seed gives a paper run and its goal-blind twin the same initial weights (the
# goal rows aside) and the same episodes' randomness.
#   python -m rsajax.sweep --config configs/paper/sweep_lunar_table1.yaml --run-dir RUN
# On a GPU, collect the paper's update (32768 transitions) from more envs:
#   --set env.n_envs=2048 --set ppo.rollout_steps=16 --set env.stagger_start=true
#   --set env.solver_unroll=8 --set env.reset_pool=512 (benchmarks/device/recipe_sweeps.sh)
seeds: [0, 1, 2]
variants:
  - {preset: lunar_laggy.yaml, name: paper_laggy}
  - {preset: lunar_noisy.yaml, name: paper_noisy}
  - {preset: lunar_imitation.yaml, name: paper_imitation}
  - {preset: lunar_laggy.yaml, name: blind_laggy, set: [copilot.sees_goal=false]}
  - {preset: lunar_noisy.yaml, name: blind_noisy, set: [copilot.sees_goal=false]}
  - {preset: lunar_imitation.yaml, name: blind_imitation, set: [copilot.sees_goal=false]}
  - preset: lunar_imitation.yaml
    name: paper_imitation_bc012
    set: ["pilot.bc_models=[bc0, bc1, bc2]"]
    seeds: [0]
  - preset: lunar_imitation.yaml
    name: blind_imitation_bc012
    set: ["pilot.bc_models=[bc0, bc1, bc2]", copilot.sees_goal=false]
    seeds: [0]
  # candidates for the main job (configs/lunar_default.yaml): goal-blind, the noisy pilot
  # built on the project's own expert (models/experts/lunar_lander.npz), at gamma 0.99
  # and 0.999; everything else the paper-exact preset's
  - preset: lunar_noisy.yaml
    name: main_blind_g99
    set: [copilot.sees_goal=false, pilot.source=project]
    seeds: [0, 1]
  - preset: lunar_noisy.yaml
    name: main_blind_g999
    set: [copilot.sees_goal=false, pilot.source=project, ppo.gamma=0.999]
    seeds: [0, 1]
