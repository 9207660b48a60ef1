"""Spoken orders for human workers, phrased from an action and its details.

The planner speaks in identifiers (`storage_3`, `robot2`); a worker wearing a headset needs
a sentence. Templates are data (`hmi/templates.yaml`), and a cell may override any of them,
so wording changes never need code. Input is a plain dict so this module does not depend on
the runtime model.
"""

from __future__ import annotations

import re
import string
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from runtime.bus.messages import Command
from runtime.errors import ShopfloorError

DEFAULT_TEMPLATES = Path(__file__).with_name("templates.yaml")

_ONES = (
    "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen "
    "fifteen sixteen seventeen eighteen nineteen"
).split()
_TENS = "_ _ twenty thirty forty fifty sixty seventy eighty ninety".split()


def number_words(n: int) -> str:
    """Say a non-negative integer in words; digits read badly through TTS ("storage 3")."""
    if n < 0:
        raise ValueError(f"cannot speak negative number {n}")
    if n < 20:
        return _ONES[n]
    if n < 100:
        tens, ones = divmod(n, 10)
        return _TENS[tens] + ("" if ones == 0 else "-" + _ONES[ones])
    if n < 1000:
        hundreds, rest = divmod(n, 100)
        return f"{_ONES[hundreds]} hundred" + ("" if rest == 0 else " " + number_words(rest))
    return " ".join(_ONES[int(d)] for d in str(n))  # long ids: digit by digit


def speak_name(identifier: str) -> str:
    """Turn an identifier into words: storage_3 -> "storage three", robot2 -> "robot two"."""
    words = []
    for token in re.split(r"[_\-\s]+", str(identifier).strip()):
        # Split letter/digit runs and camelCase so every piece is a speakable word.
        for piece in re.findall(r"[0-9]+|[A-Z]?[a-z]+|[A-Z]+(?![a-z])", token):
            words.append(number_words(int(piece)) if piece.isdigit() else piece.lower())
    return " ".join(words)


def noun_phrase(identifier: str) -> str:
    """A name as said in a sentence: numbered things are proper names ("storage three"),
    other things get an article ("the workspace")."""
    spoken = speak_name(identifier)
    return spoken if re.search(r"[0-9]$", str(identifier).strip()) else f"the {spoken}"


def speak_list(items: Sequence[Any]) -> str:
    """Join noun phrases the way people list them: "a, b and c"."""
    names = [noun_phrase(str(i)) for i in items]
    if len(names) <= 1:
        return "".join(names)
    return ", ".join(names[:-1]) + " and " + names[-1]


@dataclass(frozen=True)
class OrderRequest:
    """What to tell the worker: the action, the worker's role in it and its details.

    `details` keys match template placeholders (location, part, from, to, path, partner,
    base, ...). Values are identifiers or lists of identifiers.
    """

    action: str
    role: str = "lead"
    details: Mapping[str, Any] = field(default_factory=dict)


def load_templates(source: Mapping[str, Any] | str | Path | None = None) -> dict[str, list[str]]:
    """Read templates from a mapping or a YAML file into {key: [template, ...]}.

    Accepting a plain mapping lets a cell file's `templates:` section pass straight through.
    """
    if source is None:
        return {}
    if isinstance(source, str | Path):
        path = Path(source)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        except OSError as err:
            raise ShopfloorError(f"cannot read templates file {path}: {err.strerror}") from err
        except yaml.YAMLError as err:
            raise ShopfloorError(f"templates file {path} is not valid YAML: {err}") from err
        origin = str(path)
    else:
        data, origin = source, "templates"
    if not isinstance(data, Mapping):
        raise ShopfloorError(f"{origin}: templates must be a mapping of key to text")
    out: dict[str, list[str]] = {}
    for key, value in data.items():
        variants = [value] if isinstance(value, str) else value
        if not isinstance(variants, list) or not all(isinstance(v, str) for v in variants):
            raise ShopfloorError(f"{origin}: template {key!r} must be a string or list of strings")
        for text in variants:
            _check_syntax(origin, str(key), text)
        out[str(key)] = list(variants)
    return out


def _check_syntax(origin: str, key: str, text: str) -> None:
    """Fail at load time on a broken template, not in front of a waiting worker."""
    try:
        list(string.Formatter().parse(text))
    except ValueError as err:
        raise ShopfloorError(f"{origin}: template {key!r} is malformed: {err}") from err


def _placeholders(text: str) -> set[str]:
    return {name for _, name, _, _ in string.Formatter().parse(text) if name}


class Phrasebook:
    """Default templates with a cell's overrides on top; phrases orders and HMI replies."""

    def __init__(self, overrides: Mapping[str, Any] | str | Path | None = None) -> None:
        self.templates = load_templates(DEFAULT_TEMPLATES)
        self.templates.update(load_templates(overrides))

    def order(self, request: OrderRequest, addressee: str = "Worker") -> str:
        """The sentence that orders `request`; the first template whose fields all exist wins."""
        action = request.action.lower()
        own = [k for k in (f"{action}.{request.role.lower()}", action) if k in self.templates]
        keys = own or ["default"]  # the default is for actions without templates only
        values = {"addressee": addressee, "action": speak_name(action)}
        for name, value in request.details.items():
            if value is None or value == "" or value == []:
                continue  # an empty detail counts as absent, so a shorter variant is used
            is_list = isinstance(value, list | tuple)
            values[name] = speak_list(value) if is_list else noun_phrase(str(value))
        for key in keys:
            for text in self.templates.get(key, []):
                if _placeholders(text) <= values.keys():
                    return re.sub(r"\s{2,}", " ", text.format(**values)).strip()
        missing = sorted(_placeholders(self.templates.get(keys[-1], [""])[-1]) - values.keys())
        raise ShopfloorError(
            f"cannot phrase order {request.action!r} (role {request.role}): "
            f"no template fits; missing details {', '.join(missing) or 'unknown'}"
        )

    def reply(self, key: str) -> str:
        """A fixed HMI sentence such as `confirm.finish`, `reprompt` or `help`."""
        variants = self.templates.get(key)
        if not variants:
            raise ShopfloorError(f"no template {key!r} for the speech HMI")
        return variants[0]


def order_request(cmd: Command) -> OrderRequest:
    """What to say for a bus command: the dispatcher's details, renamed to what the
    templates speak (a part's kind reads better than its instance id; coordinates are
    never read out)."""
    d = cmd.details
    others = [a for a in cmd.agents if a != cmd.agent]
    details: dict[str, Any] = {
        "part": d.get("kind") or d.get("part"),
        "location": d.get("location"),
        "from": d.get("from"),
        "to": d.get("to"),
        "base": d.get("host"),
        "partner": others or None,
    }
    return OrderRequest(cmd.action, cmd.role, {k: v for k, v in details.items() if v})
