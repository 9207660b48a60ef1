"""Speech in: the worker's spoken commands, recognized offline.

This package's top level is only what the command line needs without loading a speech
stack (no numpy, scipy or decoder): the command phrases and the backend names. The
recognizer is in `hmi.asr.recognizer`, its backends in `hmi.asr.pocketsphinx_decoder` and
`hmi.asr.vosk_decoder`.
"""

from __future__ import annotations

import re

# Spoken phrase -> command. Several phrases may mean one command.
PHRASES: dict[str, str] = {
    "finish": "finish",
    "repeat": "repeat",
    "problem": "problem",
    "cannot": "problem",
    "i cannot": "problem",
    "help": "help",
}
# The words of the command phrases: what every decoder must be able to hear.
COMMAND_WORDS = frozenset(w for phrase in PHRASES for w in phrase.split())
BACKENDS = ("pocketsphinx", "vosk")
VOSK_MODEL_ENV = "SHOPFLOOR_VOSK_MODEL"


def command_for(text: str) -> str | None:
    """The command an utterance is, or None: the whole utterance must be a command phrase."""
    words = re.sub(r"[^a-z' ]+", " ", text.lower()).split()
    return PHRASES.get(" ".join(words))
