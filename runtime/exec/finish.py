"""The daemon's own check of a worker's finish, and the same check over a journal.

The worker's HMI applies the finish rule (runtime.bus.evidence) before it answers; the
daemon applies it again, because the HMI is not trusted to have checked: a worker's
succeeded status counts only with finish evidence for the delivery that worker's HMI last
reported for that action, from that worker, once. `journal_problems` replays the rule over
what the daemon journaled, for `shopfloor journal check`.
"""

from __future__ import annotations

from typing import Any

from runtime.bus.evidence import DELIVERED, Delivery, EvidenceError, Finish, finish_problem
from runtime.bus.messages import ActionState, Status
from runtime.cell.model import AgentKind, Cell
from runtime.exec import journal as J

LATE_FINISH = ("a worker's finish after the order timed out: the plan had already moved on "
               "without it")


class FinishCheck:
    """What the daemon knows of the orders its workers were given: per (action, worker)
    the last delivery reported, and every nonce that settled an order."""

    def __init__(self, cell: Cell) -> None:
        self._workers = {n for n, a in cell.agents.items() if a.kind is AgentKind.HUMAN}
        self._delivered: dict[tuple[str, str], Delivery] = {}
        self._used: set[str] = set()

    def is_worker(self, agent: str) -> bool:
        """True for a human agent, whose finishes need evidence."""
        return agent in self._workers

    def delivered(self, st: Status) -> Delivery | None:
        """Take note of a worker's delivery report (a progress status with a delivery as
        its evidence); the delivery, or None if `st` is none."""
        if st.agent not in self._workers or st.state != ActionState.PROGRESS or \
                not isinstance(st.evidence, dict) or st.evidence.get("kind") != DELIVERED:
            return None
        try:
            delivery = Delivery.parse(st.evidence)
        except EvidenceError:
            return None
        self._delivered[(st.action_id or "", st.agent)] = delivery
        return delivery

    def restore(self, records: list[dict[str, Any]]) -> None:
        """Take over the deliveries and spent nonces of the status records journaled
        before a restart (each was checked when it was taken)."""
        for data in records:
            key, evidence = (data.get("action_id") or "", data.get("agent", "")), data["evidence"]
            try:
                if evidence.get("kind") == DELIVERED:
                    self._delivered[key] = Delivery.parse(evidence)
                else:
                    self._used.add(Finish.parse(evidence).nonce)
            except EvidenceError:
                continue  # journal check reports it

    def recovered(self, st: Status) -> str | None:
        """Why a worker's success the daemon's journal lost (its tail) does not count, or
        None (its nonce is then spent): the delivery's record was lost with it, so the
        finish is checked against the delivery it names itself."""
        try:
            self._delivered[(st.action_id or "", st.agent)] = own_delivery(st.evidence)
        except EvidenceError as err:
            return f"a finish without valid evidence: {err}"
        return self.refusal(st)

    def refusal(self, st: Status) -> str | None:
        """Why a worker's succeeded status does not count, or None (its nonce is then
        spent). Statuses of robots, and any other state, are not this check's."""
        if st.agent not in self._workers or st.state != ActionState.SUCCEEDED:
            return None
        try:
            finish = Finish.parse(st.evidence)
        except EvidenceError as err:
            return f"a finish without valid evidence: {err}"
        problem = finish_problem(self._delivered.get((st.action_id or "", st.agent)), finish,
                                 st.agent, self._used)
        if problem is None:
            self._used.add(finish.nonce)
        return problem


def own_delivery(evidence: Any) -> Delivery:
    """The delivery a finish names (for a finish whose delivery record was lost)."""
    if not isinstance(evidence, dict):
        raise EvidenceError("no evidence")
    return Delivery.parse({"kind": DELIVERED, **{k: evidence.get(k) for k in (
        "nonce", "channel", "delivered")}})


def journal_problems(cell: Cell, records: list[dict[str, Any]], file: str) -> list[str]:
    """Every worker's success in the journal must rest on a finish the rule lets count:
    its status record's evidence matches the delivery journaled before it for that action
    and worker, from that worker, with its delay as journaled, each nonce once."""
    workers = {n for n, a in cell.agents.items() if a.kind is AgentKind.HUMAN}
    delivered: dict[tuple[str, str], Delivery] = {}
    finished: dict[str, set[str]] = {}  # action id -> workers whose finish was taken
    used: set[str] = set()
    problems = []
    for rec in records:
        data, where = rec["data"], f"{file}: record {rec['seq']}"
        if rec["kind"] == J.STATUS and data.get("agent") in workers and not data.get("ignored"):
            key = (data.get("action_id") or "", data["agent"])
            evidence = data.get("evidence")
            if data.get("state") == ActionState.PROGRESS and evidence is not None:
                try:
                    delivered[key] = Delivery.parse(evidence)
                except EvidenceError as err:
                    problems.append(f"{where}: {err}")
            elif data.get("state") == ActionState.SUCCEEDED and not data.get("late"):
                try:
                    if data.get("recovered"):  # its delivery was in the journal's lost tail
                        delivered[key] = own_delivery(evidence)
                    finish = Finish.parse(evidence)
                except EvidenceError as err:
                    problems.append(f"{where}: {data['agent']}'s finish of {key[0]}: {err}")
                    continue
                problem = finish_problem(delivered.get(key), finish, data["agent"], used)
                if problem is None and abs(evidence.get("delay_s", -1) - finish.delay_s) > 0.01:
                    problem = "its delay since delivery does not match its time stamps"
                if problem is not None:
                    problems.append(f"{where}: {data['agent']}'s finish of {key[0]}: {problem}")
                    continue
                used.add(finish.nonce)
                finished.setdefault(key[0], set()).add(data["agent"])
        elif rec["kind"] in (J.DONE, J.LATE) and (data.get("result") == ActionState.SUCCEEDED
                                                 or data.get("applied")):
            missing = set(data.get("agents", ())) & workers - finished.get(data["action_id"],
                                                                           set())
            if missing:
                problems.append(f"{where}: {data['action_id']} succeeded without a finish "
                                f"from {', '.join(sorted(missing))} that the rule lets count")
    return problems
