"""Speech command recognition: accuracy, false accepts and latency per spoken word.

    .venv/bin/python -m benchmarks.asr [--backend pocketsphinx|vosk] [--voices 24] [--seeds 1]
                                       [--held-out] [--json]

Utterances are synthesized offline (flite and espeak-ng voices at three speeds, 16 kHz mono,
noise padded; see tests/support/speechgen.py). `--seeds N` repeats the corpus with N room-noise
draws (seed 0 is the one the tests hear), to show how far a verdict rests on the noise;
`--held-out` swaps in voices and distractors the tests never use. For command words "ok" is
the share recognized as their command; for distractors and silence it is the share
rejected. "false" counts utterances taken for a command they are not (for distractors: any
command at all).
Latency is from the end of speech to the event; the target is below 300 ms.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from hmi.asr import BACKENDS, PHRASES
from hmi.asr.recognizer import make_recognizer
from hmi.audio import PcmSource
from tests.support import speechgen  # the test corpus generator, shared with the tests

LATENCY_TARGET_MS = 300.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", default="pocketsphinx", choices=BACKENDS)
    parser.add_argument("--vosk-model", default=None, help="vosk model dir (or env)")
    parser.add_argument("--voices", type=int, default=24, help="voices per word (max 24)")
    parser.add_argument("--held-out", action="store_true",
                        help="use the held-out voices and extra distractors instead of the "
                        "tests' corpus")
    parser.add_argument("--seeds", type=int, default=1,
                        help="room-noise draws per utterance (default 1: the tests' audio)")
    parser.add_argument("--audio-dir", default=None, help="keep/reuse generated audio here")
    parser.add_argument("--json", action="store_true", help="print rows as JSON")
    args = parser.parse_args()

    voices = speechgen.held_out_voices() if args.held_out else speechgen.some_voices(args.voices)
    words = list(speechgen.COMMAND_WORDS) + list(speechgen.DISTRACTORS)
    if args.held_out:
        words += speechgen.HELD_OUT_DISTRACTORS
    with tempfile.TemporaryDirectory() as tmp:
        audio = Path(args.audio_dir or tmp)
        print(f"synthesizing {len(words) * len(voices) * args.seeds} utterances ...",
              file=sys.stderr)
        items = []
        for seed in range(args.seeds):
            items += speechgen.corpus(words, voices, audio, seed=seed)
            quiet = speechgen.silence(audio / f"silence__s{seed}.wav", seed=seed)
            items.append(("<silence>", None, quiet))
        recognizer = make_recognizer(args.backend, args.vosk_model)
        rows = _measure(recognizer, items)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _table(rows, args.backend, args.seeds, "held-out" if args.held_out else "tests'")
    return 0


def _measure(recognizer, items) -> list[dict]:
    results: dict[str, list] = {}
    t0 = time.perf_counter()
    for i, (word, _voice, path) in enumerate(items, 1):
        heard = recognizer.recognize(PcmSource.from_wav(path))
        results.setdefault(word, []).append(heard)
        if i % 25 == 0:
            print(f"  {i}/{len(items)} recognized ({time.perf_counter() - t0:.0f} s)",
                  file=sys.stderr)
    rows = []
    for word, heard in results.items():
        expected = PHRASES.get(word)
        ok = sum(h.command == expected for h in heard)
        false = sum(h.command is not None and h.command != expected for h in heard)
        lat = [h.latency_ms for h in heard if h.text]
        rows.append({
            "word": word, "kind": "command" if expected else "distractor", "n": len(heard),
            "ok": ok / len(heard), "false": false,
            "false_finish": sum(h.command == "finish" for h in heard) if not expected else 0,
            "latency_mean_ms": statistics.fmean(lat) if lat else None,
            "latency_p95_ms": sorted(lat)[int(0.95 * (len(lat) - 1))] if lat else None,
        })
    return rows


def _table(rows: list[dict], backend: str, seeds: int, corpus: str) -> None:
    print(f"\nbackend: {backend}   corpus: {corpus}   noise draws: {seeds}   "
          f"latency target < {LATENCY_TARGET_MS:.0f} ms")
    print(f"{'word':<36}{'kind':<12}{'n':>4}{'ok':>7}{'false':>7}{'finish':>7}"
          f"{'mean ms':>9}{'p95 ms':>8}")
    for r in rows:
        mean = "-" if r["latency_mean_ms"] is None else f"{r['latency_mean_ms']:.0f}"
        p95 = "-" if r["latency_p95_ms"] is None else f"{r['latency_p95_ms']:.0f}"
        print(f"{r['word']:<36}{r['kind']:<12}{r['n']:>4}{r['ok']:>7.0%}{r['false']:>7}"
              f"{r['false_finish']:>7}{mean:>9}{p95:>8}")
    # The target is for commands: they are the events the cell waits for.
    lat = [r["latency_p95_ms"] for r in rows
           if r["kind"] == "command" and r["latency_p95_ms"] is not None]
    verdict = "meets" if lat and max(lat) < LATENCY_TARGET_MS else "misses"
    print(f"worst command p95 latency {max(lat):.1f} ms: {verdict} the "
          f"{LATENCY_TARGET_MS:.0f} ms target ('finish' = distractors taken for finish)")


if __name__ == "__main__":
    sys.exit(main())
