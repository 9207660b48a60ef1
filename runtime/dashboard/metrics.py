"""Prometheus metrics at /metrics, read from the same `CellView`s the page shows.

A custom collector reads every view at scrape time, so the figures a scraper sees and the
ones on the page come from one model and cannot drift apart. Every series has a `cell`
label (a dashboard may follow several cells).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector

from runtime.dashboard.model import DURATION_BUCKETS, CellView

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class ViewCollector(Collector):
    """The shopfloor_* series of every followed cell."""

    def __init__(self, views: Iterable[CellView]) -> None:
        self.views = list(views)

    def collect(self) -> Iterator[Metric]:
        parts = CounterMetricFamily("shopfloor_parts_done", "Goal parts finished in the run",
                                    labels=["cell"])
        actions = CounterMetricFamily("shopfloor_actions", "Actions ended, by agent and result",
                                      labels=["cell", "agent", "status"])
        replans = CounterMetricFamily("shopfloor_replans", "Replans, by trigger",
                                      labels=["cell", "trigger"])
        versions = GaugeMetricFamily("shopfloor_plan_versions",
                                     "Plan versions of the run, by whether proven optimal "
                                     "(yes, no, unknown: not said by the daemon)",
                                     labels=["cell", "proven"])
        planning = CounterMetricFamily("shopfloor_planning_seconds",
                                       "Seconds the daemon spent planning", labels=["cell"])
        durations = HistogramMetricFamily("shopfloor_action_duration_seconds",
                                          "Wall-clock seconds from dispatch to result, by action",
                                          labels=["cell", "action"])
        up = GaugeMetricFamily("shopfloor_agents_up",
                               "Agents whose last heartbeat is within the heartbeat timeout",
                               labels=["cell"])
        age = GaugeMetricFamily("shopfloor_heartbeat_age_seconds",
                                "Seconds since each agent's last heartbeat",
                                labels=["cell", "agent"])
        daemon = GaugeMetricFamily("shopfloor_daemon_up", "1 while the cell's daemon is on the bus",
                                   labels=["cell"])
        bounds = [str(b) for b in DURATION_BUCKETS] + ["+Inf"]
        for view in self.views:
            cell, m = view.cell.name, view.metrics()
            parts.add_metric([cell], m["parts_done"])
            for (agent, status), n in sorted(m["actions"].items()):
                actions.add_metric([cell, agent, status], n)
            for trigger, n in sorted(m["replans"].items()):
                replans.add_metric([cell, trigger], n)
            for proven, n in sorted(m["plan_versions"].items()):
                versions.add_metric([cell, proven], n)
            planning.add_metric([cell], m["planning_seconds"])
            for action, (counts, total) in sorted(m["durations"].items()):
                durations.add_metric([cell, action], list(zip(bounds, counts)), total)
            up.add_metric([cell], m["agents_up"])
            for agent, seconds in sorted(m["heartbeat_age"].items()):
                age.add_metric([cell, agent], seconds)
            daemon.add_metric([cell], 1 if m["daemon_up"] else 0)
        yield from (parts, actions, replans, versions, planning, durations, up, age, daemon)


def exposition(views: Iterable[CellView]) -> bytes:
    """The text /metrics answers with."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ViewCollector(views))
    return generate_latest(registry)
