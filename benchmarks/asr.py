"""Voice confirmations: how often "finish" gets through, in how many turns, and whether
anything else ever does.

    .venv/bin/python -m benchmarks.asr [--set test|v1|...|v10|held-out|enrolment-test|enrolment|all]
                                       [--limit N] [--audio-dir DIR] [--json]
                                       [--no-finish-detector] [--enrolled]

Every trial is a real dialogue: the real `SpeechResponder` (its confirmation policy from the
phrasebook) hears synthesized audio through the real recognizer. The simulated worker says
the trial's text; asked "did you say finish?" they answer "yes" for a finish trial and "no"
for a distractor; asked to say it again (or told what to say) they repeat the trial's text.
Each answer is the same voice under the same condition with a fresh noise draw. Spoken
orders are not rendered (the transcript is kept): what is measured is hearing.
`--no-finish-detector` measures the recognizer without the learned detector (on by default,
as in the phrasebook).

Sets:
- `test`: the tuning corpus (lab/speechgen.py: the tests' and the issue's voices,
  quiet and 50 Hz factory noise) - the numbers the thresholds were tuned on;
- `v1` ... `v10`: earlier held-out sets (tests/corpora/held_out_v1.json, v3-v10, each
  reported once; v2, looked at during tuning): tuning data since;
- `held-out`: the frozen set v11, tests/corpora/held_out_v11.json (espeak-ng's Icelandic
  voice and hibari's heart by British rules, and other distractors), checked against
  HELD_OUT_SHA256 so a changed set cannot be reported;
- `enrolment`: the held-out trials again, each voice first enrolled (`shopfloor enroll`'s
  code) with three samples of each command under conditions of its own;
  `enrolment-test` does the same on the tuning corpus (where its thresholds were set),
  and `--enrolled` on an earlier set (`--set v10 --enrolled`). An enrolled voice's profile
  holds its word embeddings too, so with the detector on its finish candidates are
  scored by the enrolled fusion (hmi/asr/fusion.py).

Targets: "finish" accepted within two turns >= 95 %, within one >= 85 %, no distractor
taken for finish, p95 end of speech -> event < 300 ms.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from agents.human import FinishGate
from agents.protocol import Outcome
from hmi.asr.recognizer import Recognizer, make_recognizer
from hmi.audio import read_wav
from hmi.node import SpeechResponder
from hmi.phrasing import Phrasebook
from lab import speechgen  # the corpus generator, shared with the tests
from runtime.bus.messages import Command

HELD_OUT_SHA256 = "4c1ca2e68259ddd94ad3b8f126273cf547c7be8a1ab4037b5c3c2018c8fb10d8"  # v11
EARLIER_SHA256 = {  # the sets in speechgen.EARLIER_MANIFESTS, as they were frozen
    "v1": "e5ac9b64749512bbd2d466f6a29f60153f54c109b25ff0a22297b15827aa9911",
    "v2": "35af501b98d7d0a46def01a42b9042c398d99cd6f1b250c88506f4b96dd7ba41",
    "v3": "6992e5ec48d9612eb29e6e2cddefb132550c1250b734cd09970425e8e7c3fa52",
    "v4": "cc47e95e776793cc8d183cceacf4f15a7eedca0300f9193a1f5b81581774720a",
    "v5": "944e0f4b99f44e54fcdce82d5da06a1ed21715d790a28e0d849c0609d7ca99cf",
    "v6": "83ce21b43602e45535eb66208091228716af32c16a4c72da2b60dcc8766c9df4",
    "v7": "3d4554f9182b5484dcd4182fb0084e879a1b53a6a4702b93297d7e49dab61d73",
    "v8": "417e438f8fd1b9a584e9e4cb0e43daaaf7adf73c73c345ecebd516b746e70951",
    "v9": "be3c724a09c3eaf3b30f832f35d2e585e1d93e3932a1c5dc7e1faa4b255c29e0",
    "v10": "af46cd452993e1ea5169f2335b6684dcaaf9eb0cffbdc8ee1080050390f203b7",
}
TARGETS = {"within_two": 0.95, "within_one": 0.85, "latency_p95_ms": 300.0}
WAIT_CHUNKS = 100  # 3 s of room noise at most while the simulated worker waits to be asked


class TranscriptSpeaker:
    """Keeps what the HMI says instead of rendering it: the benchmark measures hearing."""

    def __init__(self) -> None:
        self.said: list[str] = []

    def say(self, text: str) -> Path:
        self.said.append(text)
        return Path("/dev/null")

    def to_wav(self, text: str, path: str | Path) -> Path:
        return Path(path)

    def repeat(self) -> Path:
        return self.say(self.said[-1])


class FallbackCounter:
    """The fallback HMI of a trial: counts hand-overs, answers nothing."""

    def __init__(self) -> None:
        self.orders = 0

    def order(self, cmd: Command, gate: FinishGate | None = None) -> Outcome:
        self.orders += 1
        return Outcome(False, "handed to the fallback HMI")


class SimulatedWorker:
    """An audio source that answers what the HMI last said, as the trial's worker would."""

    def __init__(self, item: speechgen.Item, finish_trial: bool, speaker: TranscriptSpeaker,
                 book: Phrasebook, audio: Path, offset: int, max_turns: int = 5) -> None:
        self._item, self._finish = item, finish_trial
        self._speaker, self._book, self._audio = speaker, book, audio
        self._offset, self._max = offset, max_turns

    def chunks(self) -> Iterator[bytes]:
        step = 960  # 30 ms
        room, spoken = b"", 0
        for turn in range(self._max):
            # A worker answers what was asked: until the HMI speaks after the last answer
            # (the endpointer reads on past the last word before it decides), room noise.
            for _ in range(WAIT_CHUNKS if turn else 0):
                if len(self._speaker.said) > spoken:
                    break
                yield room
            said = self._speaker.said[-1] if turn else ""
            if turn and said in (self._book.reply("confirm.finish"),
                                 self._book.reply("confirm.problem"),
                                 self._book.reply("fallback"), self._book.reply("confirm.no")):
                return
            asked = said in (self._book.reply("ask.finish"), self._book.reply("unclear"))
            text = ("yes" if self._finish else "no") if asked else self._item.text
            utterance = self._item if turn == 0 else self._item.answer(text, self._offset * turn)
            pcm = read_wav(utterance.render(self._audio))
            room = pcm[-step:]  # the utterance's trailing room noise, no speech
            spoken = len(self._speaker.said)
            for start in range(0, len(pcm), step):
                yield pcm[start : start + step]

    def close(self) -> None:
        pass


@dataclass
class Trial:
    text: str
    finish_trial: bool
    accepted: bool
    turns: int
    fallback: bool
    asked: bool  # the HMI asked back ("did you say finish?")
    latencies: list[float]


def run_trial(recognizer: Recognizer, book: Phrasebook, item: speechgen.Item,
              finish_trial: bool, audio: Path, offset: int) -> Trial:
    speaker, fallback = TranscriptSpeaker(), FallbackCounter()
    worker = SimulatedWorker(item, finish_trial, speaker, book, audio, offset)
    node = SpeechResponder(speaker, recognizer, lambda: worker, book, silence_s=3.0,
                           max_prompts=1, fallback=fallback)
    cmd = Command(cell="bench", action_id="b1", plan_version=1, agent="worker",
                  action="pick", args=["worker"],
                  details={"kind": "ring", "location": "storage_1"})
    outcome = node.order(cmd)
    lines = [e for e in node.dialogue if e.speaker == "worker"]
    asked = book.reply("ask.finish") in speaker.said
    return Trial(item.text, finish_trial, outcome.succeeded, len(lines), fallback.orders > 0,
                 asked, [e.latency_ms for e in lines if e.latency_ms is not None])


def measure(recognizer: Recognizer, finish: list[speechgen.Item],
            distractors: list[speechgen.Item], audio: Path, offset: int,
            label: str) -> dict:
    """Run every trial of a set; returns its summary row."""
    book = Phrasebook()
    trials = []
    t0 = time.perf_counter()
    items = [(i, True) for i in finish] + [(i, False) for i in distractors]
    for n, (item, is_finish) in enumerate(items, 1):
        recognizer.new_stream()
        trials.append(run_trial(recognizer, book, item, is_finish, audio, offset))
        if n % 40 == 0:
            print(f"  {label}: {n}/{len(items)} trials ({time.perf_counter() - t0:.0f} s)",
                  file=sys.stderr)
    return summarize(label, trials)


def summarize(label: str, trials: list[Trial]) -> dict:
    finish = [t for t in trials if t.finish_trial]
    other = [t for t in trials if not t.finish_trial]
    accepted = [t for t in finish if t.accepted]
    latencies = sorted(x for t in trials for x in t.latencies)
    false = [t.text for t in other if t.accepted]
    return {
        "set": label, "finish_trials": len(finish), "distractor_trials": len(other),
        "within_one": sum(t.turns == 1 for t in accepted) / max(1, len(finish)),
        "within_two": sum(t.turns <= 2 for t in accepted) / max(1, len(finish)),
        "accepted_any": len(accepted) / max(1, len(finish)),
        "turns_per_finish": statistics.fmean(t.turns for t in accepted) if accepted else None,
        "fallbacks": sum(t.fallback for t in finish),
        "false_finish": len(false), "false_finish_texts": sorted(set(false)),
        "distractors_asked_back": sum(t.asked for t in other),
        "latency_p95_ms": latencies[int(0.95 * (len(latencies) - 1))] if latencies else None,
        "latency_mean_ms": statistics.fmean(latencies) if latencies else None,
    }


def enrolled_rows(finish: list[speechgen.Item], distractors: list[speechgen.Item],
                  audio: Path, offset: int, label: str, detector: bool = False) -> dict:
    """A set's trials, each voice enrolled first with samples of its own (`detector`: with
    the learned finish detector)."""
    from hmi.asr.enrolment import enrol

    trials = []
    book = Phrasebook()
    voices = sorted({i.voice for i in finish}, key=lambda v: v.label)
    for n, voice in enumerate(voices, 1):
        recognizer = make_recognizer(finish_detector=detector)
        recognizer.profile = enrol(voice.label, speechgen.enrolment_samples(voice, audio))
        for item in [i for i in finish if i.voice == voice]:
            recognizer.new_stream()
            trials.append(run_trial(recognizer, book, item, True, audio, offset))
        for item in [i for i in distractors if i.voice == voice]:
            recognizer.new_stream()
            trials.append(run_trial(recognizer, book, item, False, audio, offset))
        print(f"  {label}: {n}/{len(voices)} voices", file=sys.stderr)
    return summarize(label, trials)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", default="all",
                        choices=("test", *speechgen.EARLIER_MANIFESTS, "held-out",
                                 "enrolment-test", "enrolment", "all"))
    parser.add_argument("--limit", type=int, default=None,
                        help="at most N trials of each kind per set (a quick look)")
    parser.add_argument("--audio-dir", default=None, help="keep/reuse generated audio here")
    parser.add_argument("--json", action="store_true", help="print rows as JSON")
    parser.add_argument("--enrolled", action="store_true",
                        help="with --set v1 ... v10: each voice enrolled first, as for "
                             "`enrolment`")
    parser.add_argument("--finish-detector", action=argparse.BooleanOptionalAction,
                        default=Phrasebook().speech("finish_detector") is True,
                        help="with the learned finish detector (default: as the phrasebook "
                             "says, on)")
    args = parser.parse_args()
    detector = args.finish_detector
    tag = "" if detector else " -detector"

    held = speechgen.held_out_set()
    version = speechgen.HELD_OUT_MANIFEST.stem.removeprefix("held_out_")  # in the row's name
    earlier = {name: speechgen.held_out_set(manifest)
               for name, manifest in speechgen.EARLIER_MANIFESTS.items()}
    frozen = {"held-out": HELD_OUT_SHA256, **EARLIER_SHA256}
    for name, found in (("held-out", held), *earlier.items()):
        if found.sha256 != frozen[name]:
            print(f"{name} manifest changed after it was frozen (sha256 {found.sha256}); "
                  "refusing to report on it", file=sys.stderr)
            return 2
    cut = slice(args.limit)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        audio = Path(args.audio_dir or tmp)
        if args.set in ("test", *earlier, "held-out", "all"):
            recognizer = make_recognizer(finish_detector=detector)
        if args.set in ("test", "all"):
            finish = speechgen.tuning_finish_items()[cut]
            other = speechgen.tuning_items(speechgen.TUNING_DISTRACTORS)[cut]
            rows.append(measure(recognizer, finish, other, audio, speechgen.ANSWER_SEED_OFFSET,
                                f"test (tuning corpus){tag}"))
        for name, old in earlier.items():
            if args.set in (name, "all") and args.enrolled:
                rows.append(enrolled_rows(old.finish[cut], old.distractors[cut], audio,
                                          old.answer_offset,
                                          f"{name} enrolled (now tuning data){tag}", detector))
            elif args.set in (name, "all"):
                rows.append(measure(recognizer, old.finish[cut], old.distractors[cut], audio,
                                    old.answer_offset, f"{name} (now tuning data){tag}"))
        if args.set in ("held-out", "all"):
            rows.append(measure(recognizer, held.finish[cut], held.distractors[cut], audio,
                                held.answer_offset, f"held-out {version} (frozen){tag}"))
        if args.set in ("enrolment-test", "all"):
            rows.append(enrolled_rows(speechgen.tuning_finish_items()[cut],
                                      speechgen.tuning_items(speechgen.TUNING_DISTRACTORS)[cut],
                                      audio, speechgen.ANSWER_SEED_OFFSET,
                                      f"enrolment (tuning voices){tag}", detector))
        if args.set in ("enrolment", "all"):
            rows.append(enrolled_rows(held.finish[cut], held.distractors[cut], audio,
                                      held.answer_offset, f"enrolment (held-out voices){tag}",
                                      detector))
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        table(rows)
    return 0


def table(rows: list[dict]) -> None:
    print(f"\n{'set':<30}{'finish':>7}{'1 turn':>8}{'<=2':>7}{'any':>7}{'turns':>7}"
          f"{'fallbk':>7}{'distr':>7}{'false':>7}{'asked':>7}{'p95 ms':>8}")
    for r in rows:
        turns = "-" if r["turns_per_finish"] is None else f"{r['turns_per_finish']:.2f}"
        p95 = "-" if r["latency_p95_ms"] is None else f"{r['latency_p95_ms']:.0f}"
        print(f"{r['set']:<30}{r['finish_trials']:>7}{r['within_one']:>8.0%}"
              f"{r['within_two']:>7.0%}{r['accepted_any']:>7.0%}{turns:>7}{r['fallbacks']:>7}"
              f"{r['distractor_trials']:>7}{r['false_finish']:>7}"
              f"{r['distractors_asked_back']:>7}{p95:>8}")
        if r["false_finish_texts"]:
            print(f"    taken for finish: {', '.join(r['false_finish_texts'])}")
    print(f"targets: 1 turn >= {TARGETS['within_one']:.0%}, <= 2 turns >= "
          f"{TARGETS['within_two']:.0%}, false = 0, p95 < {TARGETS['latency_p95_ms']:.0f} ms")


if __name__ == "__main__":
    sys.exit(main())
