"""Constrained residual PPO: the losses, the trainer, the device mesh, several processes,
the run driver and its run folder, and the export of a run's copilot."""
