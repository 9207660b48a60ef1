"""Choosing how the worker is addressed: speech where there is audio, else the text console.

This sits above both `hmi.node` (speech) and `hmi.console`, so neither needs the other.
"""

from __future__ import annotations

import sys
from typing import Any

from hmi.asr.recognizer import make_recognizer
from hmi.audio import DeviceSink, DirectorySink, find_input_device
from hmi.console import ConsoleResponder
from hmi.node import SpeechResponder, directory_input, microphone_input
from hmi.phrasing import Phrasebook
from hmi.tts import Pyttsx3Speaker


def build_responder(phrasebook: Phrasebook, *, console: bool = False,
                    audio_in: str | None = None, audio_out: str | None = None,
                    backend: str = "pocketsphinx", vosk_model: str | None = None,
                    silence_s: float = 30.0, console_out: Any = None) -> Any:
    """Speech when there is audio in (a WAV directory or a microphone), else the console.

    A machine without an input device falls back to the console with one notice, so a
    headless cell still runs; the speech stack is only loaded when it will be used.
    `console_out` is where a console writes (default stdout; the daemon keeps its stdout
    for its report and passes stderr).
    """
    if console:
        return ConsoleResponder(phrasebook, stdout=console_out)
    if audio_in is not None:
        next_audio = directory_input(audio_in)
    else:
        device = find_input_device()
        if device is None:
            print("shopfloor hmi: no audio input device found; using the text console",
                  file=sys.stderr, flush=True)
            return ConsoleResponder(phrasebook, stdout=console_out)
        next_audio = microphone_input(device)
    sink = DirectorySink(audio_out) if audio_out else DeviceSink()
    return SpeechResponder(Pyttsx3Speaker(sink), make_recognizer(backend, vosk_model),
                           next_audio, phrasebook, silence_s=silence_s)
