"""Speech in: the worker's spoken commands, recognized offline.

This package's top level is only what the command line needs without loading a speech
stack (no numpy, scipy or decoder): the command phrases, the backend names and the verdict
type. The recognizer is in `hmi.asr.recognizer`, its noise front end in `hmi.asr.frontend`,
its backends in `hmi.asr.pocketsphinx_decoder` and `hmi.asr.vosk_decoder`, the learned
"finish" detector in `hmi.asr.detector`, per-worker voice profiles in `hmi.asr.enrolment`,
and for enrolled workers the word embedding (`hmi.asr.embedding`) and its fusion with the
detector (`hmi.asr.fusion`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

# Spoken phrase -> command, in English (a phrasebook may bring another language's).
# Several phrases may mean one command. "yes" and "no" answer a confirmation question.
PHRASES: dict[str, str] = {
    "finish": "finish",
    "repeat": "repeat",
    "problem": "problem",
    "cannot": "problem",
    "i cannot": "problem",
    "help": "help",
    "yes": "yes",
    "yeah": "yes",
    "yep": "yes",
    "no": "no",
}
# Commands whose false accept is unsafe: a false "finish" marks unfinished work done. They get
# the strict verification. "yes" gets the lighter one: it only confirms a finish-like
# candidate, so a false finish by confirmation needs two independent errors.
STRICT = frozenset({"finish"})
# The words of the command phrases: what every decoder must be able to hear.
COMMAND_WORDS = frozenset(w for phrase in PHRASES for w in phrase.split())
BACKENDS = ("pocketsphinx", "vosk")
VOSK_MODEL_ENV = "SHOPFLOOR_VOSK_MODEL"


@dataclass(frozen=True)
class Hypothesis:
    """A decoder's verdict on one utterance.

    `command` is set only when the command is verified. `candidate` is a command the
    utterance sounds like but that is not verified, with `doubt` saying why (a sound after
    the word, a near-tie with a word that sounds like it, another word in the first pass):
    the HMI asks back instead of ignoring it."""

    text: str
    command: str | None = None
    candidate: str | None = None
    doubt: str = ""


class Enrolled(Protocol):
    """An enrolled worker's voice as the recognizer and its decoder use it
    (`hmi.asr.enrolment.VoiceProfile`)."""

    worker: str

    def confirms(self, command: str, pcm: bytes) -> bool:
        """Whether `pcm` matches the worker's samples of `command` and no other command."""
        ...

    def similarity(self, command: str, pcm: bytes) -> float | None:
        """The word-embedding cosine of `pcm` to the worker's samples of `command`."""
        ...


# The doubt of a strict command that passed every check but was heard in too much noise to
# be taken on its own: the one doubt an enrolled voice profile may lift.
NOISE_DOUBT = "too much noise to verify it alone"


def normalize(text: str) -> str:
    """Lower case, punctuation gone, single spaces: how phrases are compared."""
    return " ".join(re.sub(r"[^\w' \[\]]+", " ", text.lower()).split())


def command_for(text: str, phrases: Mapping[str, str] = PHRASES) -> str | None:
    """The command an utterance is, or None: the whole utterance must be a command phrase."""
    return phrases.get(normalize(text))
