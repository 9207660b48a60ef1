"""What every bus refuses before a receiver acts on a message (runtime.bus.screen)."""

from __future__ import annotations

import json

import pytest

from runtime.bus.keys import Keys
from runtime.bus.messages import MAX_DEPTH, Heartbeat, Knowledge, Rejected, Status
from runtime.bus.screen import screen

CELL = "testcell"
KEYS = Keys(CELL)
LIMIT = 1 << 20


def status(**over) -> dict:
    doc = Status(cell=CELL, action_id="r1-v1s0", plan_version=1, agent="robot1",
                 state="succeeded").to_dict()
    doc.update(over)
    return doc


def knowledge(**over) -> dict:
    doc = Knowledge(cell=CELL, agent="robot2", item="base_pose_at_workspace", known=True,
                    source="test").to_dict()
    doc.update(over)
    return doc


def compact(doc: dict) -> str:
    return json.dumps(doc, separators=(",", ":"))


def refused(key: str, payload: bytes | str) -> str:
    raw = payload.encode() if isinstance(payload, str) else payload
    result = screen(KEYS, key, raw, LIMIT)
    assert isinstance(result, Rejected), result
    assert result.size == len(raw)
    assert len(result.reason) < 400  # never the payload itself
    return result.reason


def test_a_valid_status_on_its_own_key_passes():
    msg = screen(KEYS, KEYS.status("robot1"), json.dumps(status()).encode(), LIMIT)
    assert isinstance(msg, Status) and msg.agent == "robot1"


@pytest.mark.parametrize("text", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_refused(text):
    raw = compact(knowledge()).replace('"value":null', f'"value":{text}')
    assert text in raw
    reason = refused(KEYS.knowledge("robot2"), raw)
    assert "NaN" in reason or "range" in reason


def test_nan_inside_learned_is_refused():
    raw = compact(status()).replace('"learned":[]', '"learned":[{"item":"x","value":NaN}]')
    assert "NaN" in raw
    assert "NaN" in refused(KEYS.status("robot1"), raw)


def test_deep_nesting_is_refused_without_recursion():
    raw = '{"type":"order","cell":"testcell","goal":' + "[" * 100_000 + "]" * 100_000 + "}"
    assert f"deeper than {MAX_DEPTH}" in refused(KEYS.order(), raw)


def test_brackets_inside_strings_do_not_count_as_depth():
    msg = screen(KEYS, KEYS.status("robot1"),
                 json.dumps(status(reason="[" * 100 + "{" * 100)).encode(), LIMIT)
    assert isinstance(msg, Status)


def test_an_oversized_message_is_refused_unread():
    raw = json.dumps(status(reason="x" * (LIMIT + 10)))
    assert "over the limit" in refused(KEYS.status("robot1"), raw)


def test_a_lone_surrogate_is_refused():
    raw = json.dumps(knowledge(item="\ud800"))
    assert "surrogate" in refused(KEYS.knowledge("robot2"), raw)


@pytest.mark.parametrize("item", ["a) (b", "", "x" * 200, "tab\there", "a/b", "#"])
def test_item_names_that_are_not_names_are_refused(item):
    assert "not a valid name" in refused(KEYS.knowledge("robot2"), json.dumps(knowledge(item=item)))


@pytest.mark.parametrize("field", ["agent", "action_id", "cell"])
def test_empty_ids_are_refused(field):
    refused(KEYS.status("robot1"), json.dumps(status(**{field: ""})))


def test_a_status_on_another_agents_key_is_refused():
    reason = refused(KEYS.status("intruder"), json.dumps(status()))
    assert "robot1" in reason and "intruder" in reason


def test_a_heartbeat_for_another_agent_is_refused():
    beat = Heartbeat(cell=CELL, agent="robot1", seq=1).to_dict()
    refused(KEYS.heartbeat("robot2"), json.dumps(beat))


def test_another_cells_message_is_refused():
    assert "cell" in refused(KEYS.status("robot1"), json.dumps(status(cell="other")))


@pytest.mark.parametrize("raw", [b"\xff\xfe\x00garbage", b"", b"[]", b'"just text"',
                                 b'{"type":"status"}', b'{"type":"nope","cell":"testcell"}',
                                 b'{"type":"status","cell":"testcell","agent":1,"state":"x"}'])
def test_garbage_and_wrong_shapes_are_refused(raw):
    refused(KEYS.status("robot1"), raw)


def test_a_message_of_the_wrong_kind_for_its_key_is_refused():
    from runtime.bus.messages import Order

    order = Order(cell=CELL, goal=[{"kind": "base", "at": "storage_1", "count": 1}]).to_json()
    reason = refused(KEYS.status("robot1"), order)
    assert "order" in reason and "status" in reason


def test_only_speaking_for_another_agent_is_flagged_as_an_impostor():
    impostor = screen(KEYS, KEYS.status("intruder"), compact(status()).encode(), LIMIT)
    garbage = screen(KEYS, KEYS.status("robot1"), b"not json", LIMIT)
    assert isinstance(impostor, Rejected) and impostor.impostor
    assert isinstance(garbage, Rejected) and not garbage.impostor


def test_a_flood_of_refusals_logs_a_bounded_number_of_lines(caplog):
    from runtime.bus.screen import RefusalLog

    log = RefusalLog(burst=5, period=60.0)
    with caplog.at_level("WARNING", logger="runtime.bus.screen"):
        for _ in range(10_000):
            log(Rejected("k", "garbage", 3))
    assert len(caplog.records) == 5
