"""Speech out through real pyttsx3 + espeak-ng: orders become audible, plausible WAVs."""

from __future__ import annotations

import json
import subprocess
import sys
import wave
from pathlib import Path

import pytest

from hmi.audio import DirectorySink
from hmi.phrasing import OrderRequest, Phrasebook
from hmi.tts import Pyttsx3Speaker
from runtime.errors import ShopfloorError

SHOPFLOOR = Path(sys.executable).with_name("shopfloor")

ORDERS = {
    "pick": OrderRequest("pick", "lead", {"part": "finished_part", "location": "workspace",
                                          "to": "storage_3"}),
    "place": OrderRequest("place", "lead", {"part": "ring", "base": "base_1",
                                            "location": "workspace"}),
    "move": OrderRequest("move", "lead", {"part": "base", "from": "storage_1",
                                          "to": "workspace"}),
    "cooperate": OrderRequest("cooperate", "partner", {"partner": ["robot2"], "part": "ring",
                                                       "base": "base", "location": "workspace"}),
    "assemble": OrderRequest("assemble", "lead", {"part": "ring", "base": "base_1",
                                                  "location": "workspace"}),
}


def sox_rms(path: Path) -> float:
    """RMS amplitude as sox measures it (0 = digital silence, 1 = full scale)."""
    out = subprocess.run(["sox", str(path), "-n", "stat"], capture_output=True, text=True,
                         check=True).stderr
    line = next(x for x in out.splitlines() if x.startswith("RMS     amplitude"))
    return float(line.split(":")[1])


def seconds(path: Path) -> float:
    with wave.open(str(path), "rb") as w:
        return w.getnframes() / w.getframerate()


@pytest.fixture(scope="module")
def speaker() -> Pyttsx3Speaker:
    return Pyttsx3Speaker()


@pytest.mark.parametrize("action", sorted(ORDERS))
def test_orders_for_every_worker_action_are_audible(speaker, tmp_path, action) -> None:
    text = Phrasebook().order(ORDERS[action])
    wav = speaker.to_wav(text, tmp_path / f"{action}.wav")
    assert sox_rms(wav) > 0.01, "order rendered as silence"
    words = len(text.split())
    # Speech runs at roughly 2-4 words a second; far outside that, something broke.
    assert words / 5 < seconds(wav) < words / 1.2


def test_cell_templates_change_what_is_said(speaker, tmp_path) -> None:
    request = ORDERS["pick"]
    default = speaker.to_wav(Phrasebook().order(request), tmp_path / "default.wav")
    book = Phrasebook({"pick": "{addressee}, {part}, now."})
    assert book.order(request) == "Worker, the finished part, now."
    short = speaker.to_wav(book.order(request), tmp_path / "short.wav")
    assert seconds(short) < 0.6 * seconds(default)


def test_say_goes_to_the_sink_and_repeat_says_it_again(tmp_path) -> None:
    sink = DirectorySink(tmp_path / "headset")
    talker = Pyttsx3Speaker(sink, rate=200)
    talker.say("Worker, please pick the ring.")
    talker.repeat()
    assert [p.name for p in sink.played] == ["0001.wav", "0002.wav"]
    first, again = sink.played
    assert sox_rms(first) > 0.01
    assert abs(seconds(first) - seconds(again)) < 0.05


def test_slower_rate_gives_longer_speech(tmp_path) -> None:
    text = "Worker, please place the ring on the base."
    fast = Pyttsx3Speaker(rate=220).to_wav(text, tmp_path / "fast.wav")
    slow = Pyttsx3Speaker(rate=120).to_wav(text, tmp_path / "slow.wav")
    assert seconds(slow) > 1.3 * seconds(fast)


def test_user_errors(speaker, tmp_path) -> None:
    with pytest.raises(ShopfloorError, match="empty"):
        speaker.to_wav("  ", tmp_path / "x.wav")
    with pytest.raises(ShopfloorError, match="unknown espeak-ng voice"):
        Pyttsx3Speaker(voice="klingon")
    with pytest.raises(ShopfloorError, match="nothing to repeat"):
        Pyttsx3Speaker(DirectorySink(tmp_path)).repeat()
    with pytest.raises(ShopfloorError, match="no audio sink"):
        speaker.say("hello")


def test_cli_say_writes_wav_and_clean_json(tmp_path) -> None:
    out = tmp_path / "order.wav"
    run = subprocess.run([str(SHOPFLOOR), "say", "Worker, please finish.", "--out", str(out),
                          "--json"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout) == {"out": str(out), "text": "Worker, please finish."}
    assert sox_rms(out) > 0.01
    bad = subprocess.run([str(SHOPFLOOR), "say", "", "--out", str(out)], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode != 0
    assert bad.stderr.startswith("shopfloor: error:") and "Traceback" not in bad.stderr
