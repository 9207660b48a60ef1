"""A cell daemon as a member of a factory (`shopfloor run --factory FACTORY CELL`).

It answers the factory's calls for quotes (`QuoteDesk`), and when it starts it gives back
what the factory moved away while it was down: the coordinator's state lists, per order,
the cells it was moved from and the ids they had there; each such order of this cell is
removed with an `order_remove` control sent to the daemon's own control key before the run
begins, so it is handled before anything is dispatched (the control waits in the
dispatcher's queue). A coordinator that does not answer is said, and the run goes on: the
coordinator then finds the order still open here when it next looks.
"""

from __future__ import annotations

import json
import logging
from typing import Any

from runtime.bus.keys import FactoryKeys
from runtime.bus.messages import Control, ControlCommand
from runtime.bus.session import ZenohBus
from runtime.cell.model import Cell
from runtime.exec.dispatcher import Dispatcher
from runtime.factory.model import Factory
from runtime.factory.quote import QuoteDesk

log = logging.getLogger(__name__)

ASK_TIMEOUT = 3.0  # s to wait for the coordinator's state at start


class FactoryMember:
    """The factory side of one cell's daemon."""

    def __init__(self, factory: Factory, cell: Cell, bus: ZenohBus, dispatcher: Dispatcher,
                 *, planner: str, time_scale: float) -> None:
        self.factory, self.cell = factory, cell
        makes = {kind: cells[cell.name] for kind, cells in factory.products.items()
                 if cell.name in cells}
        # A quote is two plans: each gets a third of the time the coordinator waits.
        self.desk = QuoteDesk(bus.session, cell, dispatcher, makes, planner=planner,
                              time_limit=factory.routing.quote_timeout / 3,
                              time_scale=time_scale)

    def give_back(self, bus: ZenohBus) -> list[str]:
        """Remove from this cell the orders the factory moved elsewhere; their ids here."""
        state = _coordinator_state(bus, self.factory.name)
        if state is None:
            log.warning("factory %s: no coordinator answered within %g s; orders it moved "
                        "away while this cell was down are not given back yet",
                        self.factory.name, ASK_TIMEOUT)
            return []
        mine = [m["cell_order"] for o in state.get("orders") or [] for m in o.get("moved") or []
                if m.get("cell") == self.cell.name and m.get("cell_order")]
        for order_id in mine:
            bus.publish(bus.keys.control(), Control(
                cell=self.cell.name, command=ControlCommand.ORDER_REMOVE, target=order_id,
                reason=f"moved to another cell by factory {self.factory.name}",
                by=f"factory {self.factory.name}"))
        return mine

    def close(self) -> None:
        self.desk.close()


def _coordinator_state(bus: ZenohBus, factory: str) -> dict[str, Any] | None:
    for reply in bus.session.get(FactoryKeys(factory).state(), timeout=ASK_TIMEOUT):
        if reply.ok is not None:
            try:
                data = json.loads(reply.ok.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError):
                continue
            if isinstance(data, dict):
                return data
    return None
