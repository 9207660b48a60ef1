"""What operators ask of a run: orders, and the controls (pause, resume, cancel, orders
removed, agents out of and back in service, bans lifted). A control is refused with a
reason or journaled, then applied, and always answered with a `control` event."""

from __future__ import annotations

from typing import Any

from runtime.bus.messages import (
    Control,
    ControlCommand,
    EventKind,
    Order,
)
from runtime.exec import journal as J
from runtime.exec.run_state import Place
from runtime.exec.screening import order_problem, short
from runtime.planning.task import Unit


class OperatorEvents:
    """The dispatcher's handling of orders and controls."""

    def _on_order(self, o: Order) -> None:
        """An order on the `order` key: an `order_add` control by its older name."""
        problem = order_problem(self._kb, o)
        if problem is None and self._run.controls.cancelled:
            problem = "the run is being cancelled"
        if problem is not None:
            self._noise.refuse(problem, security=False, msg_type=o.type, event=EventKind.ORDER_REJECTED)
            self._answer(ControlCommand.ORDER_ADD, None, False, problem, "", o.stamp)
            return
        self._add_order(o.goal, "", o.stamp)

    def _add_order(self, goal: list[dict[str, Any]], by: str, stamp: float) -> None:
        units = [Unit(g["kind"], g["at"]) for g in goal for _ in range(g["count"])]
        order_id = self._run.controls.next_order_id()
        self.record(J.GOAL, {"units": [[u.kind, u.at] for u in units], "order": order_id,
                              "goal": goal, "by": short(by, 60)})
        what = ", ".join(f"{g['count']} {g['kind']} at {g['at']}" for g in goal if g["count"])
        self._answer(ControlCommand.ORDER_ADD, order_id, True, "", by, stamp,
                     f"order {order_id}: {what}")
        self._want("order", f"order {order_id}, {len(units)} more: {what}")

    def _answer(self, command: str, target: str | None, applied: bool, reason: str, by: str,
                stamp: float, detail: str = "") -> None:
        """The `control` event that answers a control (`stamp`: the control's own, so its
        sender can tell its answer from others')."""
        answer = {"command": str(command), "target": target, "applied": applied,
                  "reason": short(reason), "by": short(by, 60), "stamp": stamp,
                  "detail": short(detail)}
        self._answers.append(answer)
        self._emit(EventKind.CONTROL, **answer)

    def _on_control(self, c: Control) -> None:
        """An operator's control: refused with a reason, or journaled, then applied."""
        problem = self._control_problem(c)
        who = short(c.by, 60) or "an operator"
        if problem is not None:
            self._say(f"refused {c.command}{' ' + c.target if c.target else ''} from {who}: "
                      f"{problem}", "warning")
            self._answer(c.command, c.target, False, problem, c.by, c.stamp)
            return
        if c.command == ControlCommand.ORDER_ADD:
            return self._add_order(c.goal, c.by, c.stamp)
        record = {"command": str(c.command), "target": c.target, "reason": short(c.reason),
                  "by": short(c.by, 60)}
        why = f" ({short(c.reason, 120)})" if c.reason else ""
        match c.command:
            case ControlCommand.PAUSE:
                self.record(J.CONTROL, record)
                detail = f"paused: nothing new is dispatched; {len(self._run.flights)} in flight finish"
                self._emit(EventKind.PAUSED, reason=record["reason"], by=record["by"],
                           in_flight=len(self._run.flights))
            case ControlCommand.RESUME:
                self.record(J.CONTROL, record)
                detail = "resumed"
                self._emit(EventKind.RESUMED, reason=record["reason"], by=record["by"])
            case ControlCommand.CANCEL:
                self.record(J.CONTROL, record)
                self._cancel_background()
                detail = f"cancelling: the run ends once {len(self._run.flights)} in flight finish"
            case ControlCommand.ORDER_REMOVE:
                units, left = self._run.controls.removable(self._kb, self._projected(), c.target)
                self.record(J.CONTROL, {**record, "units": [[u.kind, u.at] for u in units]})
                detail = f"order {c.target}: {len(units)} unit(s) removed" + (
                    f"; {left}" if left else "")
                self._want("order_removed", detail + why)
            case ControlCommand.AGENT_OUT:
                self.record(J.CONTROL, record)
                busy = [f.action_id for f in self._run.flights.values() if c.target in f.step.agents]
                detail = f"{c.target} out of service" + (
                    f"; {', '.join(busy)} in flight finishes" if busy else "")
                self._emit(EventKind.AGENT_OUT, agent=c.target, reason=record["reason"], by=record["by"])
                self._want("agent_out", f"{c.target} out of service{why}")
            case ControlCommand.AGENT_IN:
                self.record(J.CONTROL, record)
                self._health.succeeded(c.target)  # a fresh start: its failures are forgiven
                self._lift_bans(self._bans_of(c.target), f"{c.target} back in service", c.by)
                detail = f"{c.target} back in service"
                self._emit(EventKind.AGENT_IN, agent=c.target, reason=record["reason"], by=record["by"])
                self._want("agent_in", f"{c.target} back in service{why}", self._no_plan is None)
            case ControlCommand.UNBAN:
                places = self._bans_of(c.target)
                self.record(J.CONTROL, record)
                self._lift_bans(places, "lifted by an operator", c.by)
                detail = f"{len(places)} ban(s) lifted: " + ", ".join(" ".join(p) for p in places)
        self._say(f"{who}: {detail}{why}", "warning" if c.command in (
            ControlCommand.CANCEL, ControlCommand.AGENT_OUT) else "info")
        self._answer(c.command, c.target, True, c.reason, c.by, c.stamp, detail)

    def _control_problem(self, c: Control) -> str | None:
        """Why a control cannot be honoured now, or None."""
        controls, agents = self._run.controls, self._kb.cell.agents
        if controls.cancelled and c.command != ControlCommand.AGENT_IN:
            return "the run is being cancelled" if c.command != ControlCommand.CANCEL else \
                "already cancelling"
        match c.command:
            case ControlCommand.PAUSE:
                return "already paused" if controls.paused else None
            case ControlCommand.RESUME:
                return None if controls.paused else "not paused"
            case ControlCommand.ORDER_ADD:
                return order_problem(self._kb, Order(cell=c.cell, goal=c.goal))
            case ControlCommand.ORDER_REMOVE:
                if c.target not in controls.orders:
                    known = ", ".join(controls.orders) or "none yet"
                    return f"unknown order {short(c.target, 60)!r} (orders: {known})"
                units, why = controls.removable(self._kb, self._projected(), c.target)
                return None if units else why
            case ControlCommand.UNBAN:
                if not self._bans_of(c.target):
                    banned = ", ".join(" ".join(p) for p in self._run.bans) or "none"
                    return f"nothing banned for {short(c.target, 60)!r} (bans: {banned})"
            case ControlCommand.AGENT_OUT | ControlCommand.AGENT_IN:
                if c.target not in agents:
                    return f"unknown agent {short(c.target, 60)!r} (agents: {', '.join(agents)})"
                out = c.target in controls.out_of_service
                if c.command == ControlCommand.AGENT_OUT and out:
                    return f"{c.target} is already out of service"
                if c.command == ControlCommand.AGENT_IN and not out:
                    return f"{c.target} is not out of service"
        return None

    def _bans_of(self, target: str | None) -> list[Place]:
        """The bans an unban names: an agent's, or one "agent:action:place"."""
        wanted = tuple((target or "").split(":"))
        return [p for p in self._run.bans if p == wanted or p[0] == target]
