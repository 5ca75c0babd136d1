"""Scoring pilot-copilot pairs: the rollout engine, the model resolver, statistics, the
paper's tables, reports, figures and video."""
