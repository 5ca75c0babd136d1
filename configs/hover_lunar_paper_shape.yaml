# Issue 33, item 2: the paper-exact presets at the paper's own collection shape (32 envs x
# 1024 steps, configs/paper/lunar_{noisy,imitation}.yaml unchanged), the arm that a GPU
# cannot run fast yet. With the noisy run of seed 0 made earlier (docs/results.md,
# "The hover"), this completes the noisy arm's three seeds and tries the imitation row
# at this shape. On the 2-core CPU:
#   python -m rsajax.sweep --config configs/hover_lunar_paper_shape.yaml \
#       --run-dir runs/hover1024 --set total_steps=40370176
variants:
  - {preset: paper/lunar_noisy.yaml, name: noisy, seeds: [1, 2]}
  - {preset: paper/lunar_imitation.yaml, name: imitation, seeds: [0]}
