"""Order phrasing: names spoken nicely, every worker action phrased, cell overrides win."""

from __future__ import annotations

import pytest

from hmi.phrasing import OrderRequest, Phrasebook, load_templates, noun_phrase, speak_name
from runtime.errors import ShopfloorError


@pytest.mark.parametrize(
    ("identifier", "spoken"),
    [
        ("storage_3", "storage three"),
        ("robot2", "robot two"),
        ("finished_part", "finished part"),
        ("base_1", "base one"),
        ("cell_42", "cell forty-two"),
        ("bay_100", "bay one hundred"),
        ("ringHolder7", "ring holder seven"),
    ],
)
def test_speak_name(identifier: str, spoken: str) -> None:
    assert speak_name(identifier) == spoken


def test_numbered_names_take_no_article() -> None:
    assert noun_phrase("storage_3") == "storage three"
    assert noun_phrase("workspace") == "the workspace"


def test_paper_orders() -> None:
    book = Phrasebook()
    pick = OrderRequest("pick", "lead", {"part": "finished_part", "location": "workspace",
                                         "to": "storage_3"})
    assert book.order(pick) == (
        "Worker, please pick the finished part at the workspace and take it to storage three."
    )
    guide = OrderRequest("cooperate", "partner", {"partner": ["robot2"], "part": "ring",
                                                  "base": "base", "location": "workspace"})
    assert book.order(guide) == (
        "Worker, please guide robot two to place the ring on the base at the workspace."
    )


@pytest.mark.parametrize(
    ("action", "role", "details", "words"),
    [
        ("pick", "lead", {"part": "ring", "location": "storage_2"}, ["pick", "ring", "two"]),
        ("place", "lead", {"part": "ring", "location": "workspace", "base": "base_1"},
         ["place", "ring", "base one"]),
        ("move", "lead", {"part": "base", "from": "storage_1", "to": "workspace"},
         ["carry", "storage one", "the workspace"]),
        ("assemble", "lead", {"part": "ring", "base": "base_1", "location": "workspace"},
         ["assemble", "base one"]),
        ("cooperate", "partner", {"partner": "robot1", "location": "workspace"},
         ["guide robot one"]),
    ],
)
def test_every_worker_action_is_phrased(action, role, details, words) -> None:
    text = Phrasebook().order(OrderRequest(action, role, details), addressee="Anna")
    assert text.startswith("Anna, please")
    assert text.endswith(".")
    for word in words:
        assert word in text
    assert "{" not in text and "_" not in text and not any(c.isdigit() for c in text)


def test_missing_details_fall_back_to_a_shorter_variant() -> None:
    full = Phrasebook().order(OrderRequest("pick", "lead", {"part": "ring", "location": "s_1",
                                                            "to": "s_3"}))
    short = Phrasebook().order(OrderRequest("pick", "lead", {"part": "ring", "location": "s_1"}))
    assert "take it to" in full and "take it to" not in short


def test_no_template_fits_names_missing_details() -> None:
    with pytest.raises(ShopfloorError, match="missing details"):
        Phrasebook().order(OrderRequest("place", "lead", {}))


def test_cell_templates_override_defaults(tmp_path) -> None:
    overrides = {"pick": "{addressee}, grab {part} from {location}, thanks.",
                 "confirm.finish": "Done, thank you."}
    book = Phrasebook(overrides)
    request = OrderRequest("pick", "lead", {"part": "ring", "location": "storage_2"})
    assert book.order(request) == "Worker, grab the ring from storage two, thanks."
    assert book.reply("confirm.finish") == "Done, thank you."
    assert "guide" in book.order(OrderRequest("cooperate", "partner",
                                              {"partner": "robot2", "location": "workspace"}))
    path = tmp_path / "templates.yaml"
    path.write_text("move: '{addressee}, walk {part} over to {to}.'\n")
    moved = Phrasebook(path).order(OrderRequest("move", "lead", {"part": "ring", "to": "s_3"}))
    assert moved == "Worker, walk the ring over to s three."


@pytest.mark.parametrize(
    ("source", "message"),
    [({"pick": 3}, "string or list"), ({"pick": "{part"}, "malformed"), (["pick"], "mapping")],
)
def test_bad_templates_are_rejected_at_load(source, message) -> None:
    with pytest.raises(ShopfloorError, match=message):
        load_templates(source)


def test_missing_templates_file(tmp_path) -> None:
    with pytest.raises(ShopfloorError, match="cannot read templates file"):
        Phrasebook(tmp_path / "nope.yaml")
