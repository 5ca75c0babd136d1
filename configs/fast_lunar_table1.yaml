# Issue 33, item 3(b): Table I's three copilot rows from one fast GPU recipe, collected
# as 2048 envs x 16 steps (benchmarks/device/recipe_sweeps.sh, NAMES=fast). The recipe is
# the main job's (configs/lunar_default.yaml): each row's paper-exact preset
# (configs/paper/lunar_{laggy,noisy,imitation}.yaml) with the goal hidden from the copilot
# and gamma 0.999, the laggy and noisy pilots built on the project's own expert. Its
# noisy row at seeds 0-1 is the table1 sweep's main_blind_g999 (docs/results.md; seed 0
# shipped as models/copilots/lunar_fast_noisy.npz), so only seed 2 is run here.
#   python -m rsajax.sweep --config configs/fast_lunar_table1.yaml --run-dir RUN \
#       --set env.n_envs=2048 --set ppo.rollout_steps=16 --set env.stagger_start=true \
#       --set env.solver_unroll=8 --set env.reset_pool=512
seeds: [0, 1, 2]
variants:
  - preset: paper/lunar_laggy.yaml
    name: fast_laggy
    set: [copilot.sees_goal=false, ppo.gamma=0.999, pilot.source=project]
  - preset: paper/lunar_noisy.yaml
    name: fast_noisy
    set: [copilot.sees_goal=false, ppo.gamma=0.999, pilot.source=project]
    seeds: [2]
  - preset: paper/lunar_imitation.yaml
    name: fast_imitation
    set: [copilot.sees_goal=false, ppo.gamma=0.999]
  # item 5: the imitation copilot trained on three of the six people (bc0-bc2), to be
  # flown by the other three (imitation:bc3+bc4+bc5 in eval_many.py)
  - preset: paper/lunar_imitation.yaml
    name: fast_imitation_bc012
    set: [copilot.sees_goal=false, ppo.gamma=0.999, "pilot.bc_models=[bc0, bc1, bc2]"]
    seeds: [0]
