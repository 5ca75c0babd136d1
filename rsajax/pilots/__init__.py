"""Pilots: the surrogate pilots, behavioural cloning, the project's own experts and the
one factory that builds a pilot from a config or an evaluation spec."""
