# Issue 21's GPU job as one vmapped sweep, so that one compile serves every run and a lent
# GPU's few minutes go to training: the ablation of configs/ablation_lunar_noisy.yaml
# (33 runs), Table I's other two paper-exact rows (laggy, imitation; the noisy row is the
# ablation's goal_g99_l10), the imitation copilot trained on three of the six released
# people (bc0-bc2, paper-exact and goal-blind), and the two candidates for the main job
# (goal-blind, the noisy pilot on the project's own expert, gamma 0.99 and 0.999): 45 runs.
#   python -m rsajax.sweep --config configs/sweep_lunar_recipe.yaml --run-dir RUN \
#       --set env.n_envs=2048 --set ppo.rollout_steps=16 --set env.stagger_start=true \
#       --set env.solver_unroll=8 --set env.reset_pool=512   (benchmarks/device/recipe_sweeps.sh)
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
  - {preset: paper/lunar_laggy.yaml, name: paper_laggy}
  - {preset: paper/lunar_imitation.yaml, name: paper_imitation}
  - preset: paper/lunar_imitation.yaml
    name: paper_imitation_bc012
    set: ["pilot.bc_models=[bc0, bc1, bc2]"]
    seeds: [0]
  - preset: paper/lunar_imitation.yaml
    name: blind_imitation_bc012
    set: ["pilot.bc_models=[bc0, bc1, bc2]", copilot.sees_goal=false]
    seeds: [0]
  - preset: paper/lunar_noisy.yaml
    name: main_blind_g99
    set: [copilot.sees_goal=false, pilot.source=project]
    seeds: [0, 1]
  - preset: paper/lunar_noisy.yaml
    name: main_blind_g999
    set: [copilot.sees_goal=false, pilot.source=project, ppo.gamma=0.999]
    seeds: [0, 1]
