"""The paper's Tables I and II (Schaff & Walter, RSS 2020) as data.

Source: the project's spec-training.md (shared/docs, beside the repository), "Scoring".
Rows name the pilot the copilot was trained with ("none" = no copilot), columns the pilot
flown; each pair flew 1000 episodes of the goal world (Lunar Lander, Drone Reacher).

The drone table's return column is not the goal return this project computes: the
released drone models, flown in the original simulator, reproduce the paper's rates
(within ~0.03) but give mean returns 30 to 170 lower. Compare the drone's rates only.
"""

from __future__ import annotations

__all__ = [
    "COPILOT_ROWS",
    "PILOT_COLUMNS",
    "METRICS",
    "PAPER_EPISODES",
    "PAPER_TABLES",
    "RETURNS_COMPARABLE",
    "paper_value",
]

COPILOT_ROWS = ("none", "laggy", "noisy", "imitation")
PILOT_COLUMNS = ("laggy", "noisy", "imitation")
METRICS = ("success", "crash", "reward")
PAPER_EPISODES = 1000


def _table(rows: dict[str, tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]]):
    """{copilot: (success x3, crash x3, reward x3)} -> {metric: {copilot: {pilot: value}}}."""
    out: dict[str, dict[str, dict[str, float]]] = {m: {} for m in METRICS}
    for copilot, triples in rows.items():
        for metric, values in zip(METRICS, triples, strict=True):
            out[metric][copilot] = dict(zip(PILOT_COLUMNS, values, strict=True))
    return out


# Table I: Lunar Lander.
_LUNAR = _table(
    {
        "none": ((0.389, 0.199, 0.003), (0.567, 0.794, 0.996), (86, 74, -145)),
        "laggy": ((0.552, 0.493, 0.009), (0.397, 0.495, 0.988), (154, 147, -104)),
        "noisy": ((0.828, 0.866, 0.147), (0.073, 0.036, 0.481), (242, 250, -85)),
        "imitation": ((0.624, 0.602, 0.003), (0.293, 0.161, 0.015), (186, 170, -101)),
    }
)

# Table II: Drone Reacher.
_DRONE = _table(
    {
        "none": ((0.676, 0.772, 0.018), (0.234, 0.212, 0.900), (-24, -25, -109)),
        "laggy": ((0.060, 0.008, 0.005), (0.008, 0.075, 0.183), (-0.3, -7.7, -19)),
        "noisy": ((0.700, 0.917, 0.004), (0.202, 0.002, 0.758), (-21, 5.5, -82)),
        "imitation": ((0.686, 0.868, 0.003), (0.200, 0.002, 0.001), (-21, 5.9, -0.1)),
    }
)

# world name -> metric -> copilot row -> pilot column -> value
PAPER_TABLES: dict[str, dict[str, dict[str, dict[str, float]]]] = {
    "lunar_lander": _LUNAR,
    "drone_reacher": _DRONE,
}

# Whether the paper's reward column is comparable with this project's goal return.
RETURNS_COMPARABLE = {"lunar_lander": True, "drone_reacher": False}


def paper_value(world: str, metric: str, copilot: str, pilot: str) -> float | None:
    """The paper's number for a cell, or None where the paper has no table for the world."""
    table = PAPER_TABLES.get(world)
    if table is None:
        return None
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    return table[metric].get(copilot, {}).get(pilot)
