"""Published success rates (%, overall over the 5 evaluation tasks) to set beside the ledger's.

These are other people's numbers, as their papers report them, at the update count given
(8 seeds, 5 tasks x 50 episodes there). The report prints them in their own columns,
labelled with their source; they never enter a mean or a curve of ours.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Published:
    dataset: str
    agent: str
    success: float
    """Success rate in percent."""
    updates: int
    source: str


OGBENCH = 'OGBench paper'
PI_HIQL = 'Pi-HIQL paper'
PI_GCIVL = 'Pi-HIQL paper, Pi-GCIVL table'


def _rows(source, agent, updates, table):
    return [Published(dataset, agent, float(v), updates, source) for dataset, v in table.items()]


PUBLISHED = tuple(
    _rows(OGBENCH, 'hiql', 1_000_000, {
        'pointmaze-medium-navigate': 79, 'pointmaze-large-navigate': 58, 'pointmaze-giant-navigate': 46,
        'pointmaze-teleport-navigate': 18, 'pointmaze-medium-stitch': 74, 'pointmaze-large-stitch': 13,
        'pointmaze-giant-stitch': 0, 'pointmaze-teleport-stitch': 34,
        'antmaze-medium-navigate': 96, 'antmaze-large-navigate': 91, 'antmaze-giant-navigate': 65,
        'antmaze-teleport-navigate': 42, 'antmaze-medium-stitch': 94, 'antmaze-large-stitch': 67,
        'antmaze-teleport-stitch': 36, 'antmaze-medium-explore': 37, 'antmaze-large-explore': 4,
        'antmaze-teleport-explore': 42, 'humanoidmaze-medium-navigate': 89, 'humanoidmaze-large-navigate': 49,
        'humanoidmaze-giant-navigate': 12})
    + _rows(OGBENCH, 'gcivl', 1_000_000, {
        'pointmaze-medium-navigate': 63, 'pointmaze-large-navigate': 45, 'pointmaze-giant-navigate': 0})
    + _rows(PI_HIQL, 'pi-hiql', 1_000_000, {
        'pointmaze-medium-navigate': 93, 'pointmaze-giant-navigate': 79, 'pointmaze-medium-stitch': 96,
        'pointmaze-teleport-stitch': 43})
    + _rows(PI_GCIVL, 'pi-gcivl', 1_000_000, {
        'pointmaze-medium-navigate': 90, 'pointmaze-large-navigate': 82, 'pointmaze-giant-navigate': 86,
        'pointmaze-teleport-navigate': 49, 'pointmaze-medium-stitch': 95, 'pointmaze-large-stitch': 67,
        'pointmaze-giant-stitch': 23, 'pointmaze-teleport-stitch': 38, 'antmaze-medium-navigate': 50,
        'antmaze-large-navigate': 15})
    + _rows(PI_GCIVL, 'gcivl', 1_000_000, {
        'pointmaze-medium-navigate': 63, 'pointmaze-large-navigate': 38, 'pointmaze-giant-navigate': 0,
        'pointmaze-teleport-navigate': 38, 'pointmaze-medium-stitch': 57, 'pointmaze-large-stitch': 11,
        'pointmaze-giant-stitch': 0, 'pointmaze-teleport-stitch': 41, 'antmaze-medium-navigate': 36,
        'antmaze-large-navigate': 16})
)


def published_for(dataset: str, agent: str) -> list[Published]:
    """Every published figure for (dataset, agent), in the table's order (one per source)."""
    return [p for p in PUBLISHED if p.dataset == dataset and p.agent == agent]
