"""The networks: the paper's MLPs, the copilot's input and model layout, and the
shared-control step (pilot action + residual, clip, world step)."""
