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

from runtime.bus.messages import Command
from runtime.cell.actions import NOTHING
from runtime.config import load_yaml
from runtime.errors import ShopfloorError

DEFAULT_TEMPLATES = Path(__file__).with_name("templates.yaml")
# Sections of a phrasebook file that are settings, not sentences.
SECTIONS = ("commands", "background", "dialogue", "speech")
CONFIRM_MODES = ("yes-no", "repeat", "off")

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


def noun_phrase(identifier: str, article: bool = True) -> str:
    """A name as said in a sentence: numbered things are proper names ("storage three"),
    other things get an article ("the workspace") where the language has articles."""
    spoken = speak_name(identifier)
    proper = re.search(r"[0-9]$", str(identifier).strip())
    return spoken if proper or not article else f"the {spoken}"


def speak_list(items: Sequence[Any], article: bool = True) -> str:
    """Join noun phrases the way people list them: "a, b and c"."""
    names = [noun_phrase(str(i), article) for i in items]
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
    The settings sections (`SECTIONS`) are left out; `load_phrasebook` reads them.
    """
    return load_phrasebook(source)[0]


def load_phrasebook(source: Mapping[str, Any] | str | Path | None = None
                    ) -> tuple[dict[str, list[str]], dict[str, Any]]:
    """Read a phrasebook: its templates and its settings sections, checked."""
    if source is None:
        return {}, {}
    if isinstance(source, str | Path):
        path = Path(source)
        data = load_yaml(path) or {}  # a key given twice is refused, with its line
        origin = str(path)
    else:
        data, origin = source, "templates"
    if not isinstance(data, Mapping):
        raise ShopfloorError(f"{origin}: templates must be a mapping of key to text")
    out: dict[str, list[str]] = {}
    settings = {key: _section(origin, key, data[key]) for key in SECTIONS if key in data}
    for key, value in data.items():
        if key in SECTIONS:
            continue
        variants = [value] if isinstance(value, str) else value
        if not isinstance(variants, list) or not all(isinstance(v, str) for v in variants):
            raise ShopfloorError(f"{origin}: template {key!r} must be a string or list of strings")
        for text in variants:
            _check_syntax(origin, str(key), text)
        out[str(key)] = list(variants)
    return out, settings


def _section(origin: str, key: str, value: Any) -> dict[str, Any]:
    """One settings section, checked so a bad phrasebook fails at load, naming the field."""
    if key == "background":  # words that are no command: somewhere for other speech to go
        if not isinstance(value, list) or not all(isinstance(w, str) and w.strip() for w in value):
            raise ShopfloorError(f"{origin}: background must be a list of words")
        return {"words": list(value)}
    if not isinstance(value, Mapping):
        raise ShopfloorError(f"{origin}: {key} must be a mapping")
    if key == "commands":  # spoken phrase -> command
        for phrase, command in value.items():
            if not isinstance(phrase, str) or not isinstance(command, str) or not phrase.strip():
                raise ShopfloorError(f"{origin}: commands.{phrase}: a phrase maps to a command "
                                     "name in quotes (YAML reads a bare yes or no as true/false)")
        return dict(value)
    if key == "dialogue":  # command -> {confirm: mode, turns: n}
        for command, policy in value.items():
            field_ = f"{origin}: dialogue.{command}"
            if not isinstance(policy, Mapping) or set(policy) - {"confirm", "turns"}:
                raise ShopfloorError(f"{field_} must be a mapping with confirm and turns")
            if policy.get("confirm", "yes-no") not in CONFIRM_MODES:
                raise ShopfloorError(f"{field_}.confirm must be one of {', '.join(CONFIRM_MODES)}")
            turns = policy.get("turns", 2)
            if type(turns) is not int or not 1 <= turns <= 5:
                raise ShopfloorError(f"{field_}.turns must be a whole number from 1 to 5")
        return {c: {"confirm": p.get("confirm", "yes-no"), "turns": p.get("turns", 2)}
                for c, p in value.items()}
    for name, setting in value.items():  # backend, model, voice: text; finish_detector: bool
        if name == "finish_detector":
            if not isinstance(setting, bool):
                raise ShopfloorError(f"{origin}: speech.finish_detector: expected true or false")
        elif name not in ("backend", "model", "voice") or not isinstance(setting, str):
            raise ShopfloorError(f"{origin}: speech.{name}: expected backend, model or voice "
                                 "as text, or finish_detector as true or false")
    return dict(value)


@dataclass(frozen=True)
class Confirmation:
    """How the HMI treats a command that sounds right but is not verified: ask "did you
    say ...? yes or no" (`yes-no`), ask for the word again (`repeat`) or ignore it
    (`off`), for at most `turns` questions before the order goes to the fallback HMI."""

    mode: str = "off"
    turns: int = 2


def _check_syntax(origin: str, key: str, text: str) -> None:
    """Fail at load time on a broken template, not in front of a waiting worker."""
    try:
        list(string.Formatter().parse(text))
    except ValueError as err:
        raise ShopfloorError(f"{origin}: template {key!r} is malformed: {err}") from err


def _placeholders(text: str) -> set[str]:
    return {name for _, name, _, _ in string.Formatter().parse(text) if name}


class Phrasebook:
    """Default templates with a cell's overrides on top; phrases orders and HMI replies.

    A phrasebook is one language: `language: ko` among the overrides (a cell's
    `templates:` may say it) starts from `templates.ko.yaml` instead of the English
    `templates.yaml`. Besides sentences it holds settings: the spoken `commands` (phrase ->
    command; English falls back to the recognizer's built-in phrases), `background` words
    that are no command, the `dialogue` policy per command (`confirmation`), and `speech`
    (recognizer backend and model, TTS voice).
    """

    def __init__(self, overrides: Mapping[str, Any] | str | Path | None = None) -> None:
        extra, extra_settings = load_phrasebook(overrides)
        language = extra.pop("language", ["en"])[0]
        base = DEFAULT_TEMPLATES if language == "en" else DEFAULT_TEMPLATES.with_name(
            f"templates.{language}.yaml")
        if not base.exists():
            raise ShopfloorError(f"no phrasebook for language {language!r} ({base.name} is "
                                 "not shipped with the HMI)")
        self.language = language
        self.templates, self.settings = load_phrasebook(base)
        self.templates.update(extra)
        for key, section in extra_settings.items():
            self.settings[key] = {**self.settings.get(key, {}), **section}

    @property
    def commands(self) -> dict[str, str] | None:
        """Spoken phrase -> command for this language; None: the recognizer's English."""
        return self.settings.get("commands")

    @property
    def background(self) -> list[str]:
        """Words of this language that are no command, for a grammar-mode recognizer: other
        speech decodes as them instead of as the nearest command."""
        return self.settings.get("background", {}).get("words", [])

    def speech(self, name: str) -> str | bool | None:
        """A speech setting (`backend`, `model`, `voice`, `finish_detector`), or None when
        not set."""
        return self.settings.get("speech", {}).get(name)

    def confirmation(self, command: str) -> Confirmation:
        """The dialogue policy for an unverified `command` (off when not configured)."""
        policy = self.settings.get("dialogue", {}).get(command)
        return Confirmation(policy["confirm"], policy["turns"]) if policy else Confirmation()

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
            article = self.language == "en"  # names only: other languages' words are theirs
            values[name] = (speak_list(value, article) if is_list
                            else noun_phrase(str(value), article))
        for key in keys:
            for text in self.templates.get(key, []):
                if _placeholders(text) <= values.keys():
                    return re.sub(r"\s{2,}", " ", text.format(**values)).strip()
        missing = sorted(_placeholders(self.templates.get(keys[-1], [""])[-1]) - values.keys())
        raise ShopfloorError(
            f"cannot phrase order {request.action!r} (role {request.role}): "
            f"no template fits; missing details {', '.join(missing) or 'unknown'}"
        )

    def reply(self, key: str, **values: str) -> str:
        """A fixed HMI sentence such as `confirm.finish`, `reprompt` or `help`, with any
        {placeholders} filled from `values`."""
        variants = self.templates.get(key)
        if not variants:
            raise ShopfloorError(f"no template {key!r} for the speech HMI")
        try:
            return variants[0].format(**values)
        except KeyError as err:
            raise ShopfloorError(f"template {key!r} has an unknown placeholder {err}") from err


def order_request(cmd: Command) -> OrderRequest:
    """What to say for a bus command: the dispatcher's details, renamed to what the
    templates speak (a part's kind reads better than its instance id; coordinates are
    never read out). An empty hand carries the kind `nothing`: that is no part, so a
    template without {part} is chosen ("go from storage three to the workspace"), never
    "carry the nothing"."""
    d = cmd.details
    others = [a for a in cmd.agents if a != cmd.agent]
    kind = None if d.get("kind") == NOTHING else d.get("kind")
    part = None if d.get("part") == NOTHING else d.get("part")
    details: dict[str, Any] = {
        "part": kind or part,
        "location": d.get("location"),
        "from": d.get("from"),
        "to": d.get("to"),
        "base": d.get("host"),
        "partner": others or None,
    }
    return OrderRequest(cmd.action, cmd.role, {k: v for k, v in details.items() if v})
