"""Speech out: orders rendered with pyttsx3 on the espeak-ng driver, offline.

`Speaker.say` renders to a WAV and hands it to an audio sink (a headset, or a directory on
machines without a sound card); `to_wav` only renders; `repeat` says the last text again,
which is what a worker's "repeat" asks for.
"""

from __future__ import annotations

import contextlib
import functools
import io
import tempfile
import threading
import wave
from pathlib import Path
from typing import Protocol

from hmi.audio import AudioSink
from runtime.errors import ShopfloorError

DEFAULT_VOICE = "gmw/en-us"  # espeak-ng voice identifier (see `espeak-ng --voices=en`)
DEFAULT_RATE = 160  # words per minute: slower than espeak's 175, clearer on a shop floor
RENDER_ATTEMPTS = 3


class Speaker(Protocol):
    """Anything that can speak an order to the worker."""

    def say(self, text: str) -> Path:
        """Speak `text` to the sink; returns the WAV that was played."""
        ...

    def to_wav(self, text: str, path: str | Path) -> Path:
        """Render `text` into a WAV file without playing it."""
        ...

    def repeat(self) -> Path:
        """Speak the last text again."""
        ...


class Pyttsx3Speaker:
    """pyttsx3 with the espeak-ng driver (espeak-ng's library, no sound card needed).

    The espeak driver can only be initialised once per process, so one engine is shared and
    guarded by a lock and switched to a speaker's voice and rate when needed. pyttsx3 prints a
    line per saved file, which is swallowed so that `--json` output stays clean.
    """

    _lock = threading.Lock()
    _applied: tuple[str, int] | None = None  # the shared engine's voice and rate now

    def __init__(
        self, sink: AudioSink | None = None, voice: str = DEFAULT_VOICE, rate: int = DEFAULT_RATE
    ) -> None:
        self.sink = sink
        self.voice = voice
        self.rate = rate
        self.last_text: str | None = None
        self._engine = _engine()
        known = {v.id for v in self._engine.getProperty("voices")}
        if voice not in known:
            raise ShopfloorError(
                f"unknown espeak-ng voice {voice!r}; list them with `espeak-ng --voices`"
            )
        self._workdir = Path(tempfile.mkdtemp(prefix="shopfloor-tts-"))

    def to_wav(self, text: str, path: str | Path) -> Path:
        if not text or not text.strip():
            raise ShopfloorError("nothing to say: the text is empty")
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.unlink(missing_ok=True)  # a stale file must never pass for this render
        with self._lock, contextlib.redirect_stdout(io.StringIO()):
            if Pyttsx3Speaker._applied != (self.voice, self.rate):
                self._apply()
            # pyttsx3's espeak driver now and then writes the WAV before any audio reached
            # its buffer (about one fresh process in three here): wait for espeak and render
            # again, a bounded number of times.
            for _ in range(RENDER_ATTEMPTS):
                self._engine.save_to_file(text, str(target))
                self._engine.runAndWait()
                _espeak_sync()
                if _frames(target) > 0:
                    break
        _check_rendered(target)
        return target

    def _apply(self) -> None:
        """Switch the shared engine to this speaker's voice and rate.

        espeak-ng applies parameter changes lazily, partway into the next render, so the
        first render after a change comes out partly at the old rate. A throwaway render
        absorbs that; speakers that keep their settings never pay for it.
        """
        self._engine.setProperty("voice", self.voice)
        self._engine.setProperty("rate", self.rate)
        _espeak_sync()
        scratch = self._workdir / "settle.wav"
        self._engine.save_to_file("settle.", str(scratch))
        self._engine.runAndWait()
        _espeak_sync()
        Pyttsx3Speaker._applied = (self.voice, self.rate)

    def say(self, text: str) -> Path:
        if self.sink is None:
            raise ShopfloorError("this speaker has no audio sink; use to_wav or give a sink")
        wav = self.to_wav(text, self._workdir / "utterance.wav")
        self.last_text = text
        self.sink.play(wav)
        return wav

    def repeat(self) -> Path:
        if self.last_text is None:
            raise ShopfloorError("nothing to repeat: no order has been spoken yet")
        return self.say(self.last_text)


@functools.cache
def _engine():  # -> pyttsx3.Engine; pyttsx3 ships no type hints
    """The one espeak-ng engine of this process, held for good.

    pyttsx3 keeps engines only weakly; when one is collected its driver unregisters the
    espeak synth callback that a newer engine registered, and renders then silently go
    nowhere. Holding a single engine avoids that. Missing library -> clear message.
    """
    import pyttsx3

    try:
        engine = pyttsx3.init("espeak")
    except (OSError, RuntimeError, ImportError) as err:
        raise ShopfloorError(
            f"text to speech unavailable ({err}); install the espeak-ng package"
        ) from err
    # A new engine queues commands until its first loop; run an empty one so property
    # changes apply at once and the first real render is not cancelled by that flush.
    engine.runAndWait()
    return engine


def _espeak_sync() -> None:
    """Block until espeak-ng has applied every queued command (espeak_Synchronize)."""
    from pyttsx3.drivers import _espeak

    _espeak.Synchronize()


def _frames(path: Path) -> int:
    """Frames in a rendered WAV; 0 when it is missing or unreadable."""
    try:
        with wave.open(str(path), "rb") as w:
            return w.getnframes()
    except (FileNotFoundError, wave.Error, EOFError):
        return 0


def _check_rendered(path: Path) -> None:
    """pyttsx3 reports no errors from the synth callback, so verify the file it wrote."""
    try:
        with wave.open(str(path), "rb") as w:
            frames = w.getnframes()
    except (FileNotFoundError, wave.Error, EOFError) as err:
        raise ShopfloorError(f"text to speech wrote no usable WAV to {path}: {err}") from err
    if frames == 0:
        raise ShopfloorError(f"text to speech wrote an empty WAV to {path}")
