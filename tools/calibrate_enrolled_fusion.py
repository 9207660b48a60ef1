"""Set the enrolled fusion (`hmi/asr/fusion.py`) on the tuning data and say what it gains.

    .venv/bin/python -m tools.calibrate_enrolled_fusion [--out PATH] [--margin M] [--json]

1. The tuning corpora (the test set and the earlier held-out sets) go through the real
   recognizer as `tools/train_finish_detector.py` sends them (`tuning_pass`, cached): what
   the decoder hands the detector of each "finish" trial, and every distractor as the
   decoder heard it, handed over or not (in another noise draw, or a later turn, it may be).
2. Each voice is enrolled as the benchmark enrols it (`lab.speechgen.enrolment_samples`:
   three samples of "finish", "yes" and "no" under conditions of their own).
3. Each utterance gets the shipped detector's score and its cosine to its own voice's
   "finish" samples. The negatives' two score lists rank every score; the fused score is
   the sum of the two ranks. The threshold is the highest fused score of any tuning
   distractor plus `--margin`.
4. Two ways are compared with the detector alone (its shipped threshold): the fused
   score alone, and the fused score or the detector alone over a threshold set anew above
   every tuning distractor. The one that takes the most tuning "finish" trials in one turn
   is written, if it takes no tuning distractor. Whether it ships is the rule of
   docs/speech.md (no distractor on the tuning data, and a gain); the figures say.

Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import pickle
import sys
import zlib
from functools import lru_cache
from pathlib import Path

import numpy as np

from hmi.asr.detector import WEIGHTS, FinishDetector, load_detector
from hmi.asr.fusion import FUSION, EnrolledFusion
from lab import speechgen
from runtime.errors import ShopfloorError
from tools.train_finish_detector import Heard, tuning_pass

COMMANDS = ("finish", "yes", "no")  # what the fusion uses of an enrolment
TOP = 8  # the highest-scoring distractors the summary names


def _enrolled(job: tuple[speechgen.Voice, Path]) -> tuple[str, np.ndarray | None]:
    """A voice's "finish" embeddings, enrolled as `shopfloor enroll` enrols a worker."""
    from hmi.asr.enrolment import enrol

    voice, audio = job
    try:
        profile = enrol(voice.label, speechgen.enrolment_samples(voice, audio, COMMANDS))
    except ShopfloorError as err:  # a voice whose samples hold no speech: not enrolled
        print(f"  {voice.label}: not enrolled ({err})", file=sys.stderr)
        return voice.label, None
    return voice.label, profile.embeddings.get("finish")


@lru_cache(maxsize=1)
def _detector() -> FinishDetector:
    return load_detector()


def _scored(heard: Heard) -> tuple[float, np.ndarray]:
    from hmi.asr.embedding import load_embedder

    assert heard.pcm is not None
    return _detector().score(heard.pcm), load_embedder().embed(heard.pcm)


def scores(heard: list[Heard], audio: Path, cache: Path) -> dict[str, np.ndarray]:
    """Detector score and own-voice cosine of every "finish" trial the decoder handed to
    the detector and of every distractor; and the counts the one-turn rate needs. Cached
    in `cache` per tuning pass and shipped detector."""
    key = zlib.crc32(pickle.dumps([(h.kind, h.item.label, h.verified) for h in heard])
                     + WEIGHTS.read_bytes())
    path = cache / f"fusion-scores-{key:08x}.npz"
    if path.exists():
        with np.load(path) as data:
            return dict(data)
    arrays = _scores(heard, audio)
    np.savez_compressed(path, **arrays)
    return arrays


def _scores(heard: list[Heard], audio: Path) -> dict[str, np.ndarray]:
    wanted = [h for h in heard if h.kind in ("finish", "other") and h.pcm is not None
              and not (h.kind == "finish" and h.verified)]
    voices = sorted({h.item.voice for h in wanted}, key=lambda v: v.label)
    with multiprocessing.Pool() as workers:
        enrolled = dict(workers.imap_unordered(_enrolled, [(v, audio) for v in voices]))
        print(f"  enrolled {len(enrolled)} voices", file=sys.stderr)
        scored = workers.map(_scored, wanted, chunksize=16)
    out: dict[str, list] = {k: [] for k in ("finish_det", "finish_cos", "other_det",
                                            "other_cos", "other_label")}
    for h, (det, vec) in zip(wanted, scored):
        own = enrolled.get(h.item.voice.label)
        cos = float(np.max(own @ vec)) if own is not None else -1.0
        kind = "finish" if h.kind == "finish" else "other"
        out[f"{kind}_det"].append(det)
        out[f"{kind}_cos"].append(cos)
        if kind == "other":
            out["other_label"].append(h.item.label)
    arrays = {k: np.array(v) for k, v in out.items()}
    arrays["finish_items"] = np.array(sum(h.kind == "finish" for h in heard))
    arrays["finish_verified"] = np.array(sum(h.kind == "finish" and h.verified for h in heard))
    arrays["other_items"] = np.array(sum(h.kind == "other" for h in heard))
    return arrays


def choose(s: dict[str, np.ndarray], margin: float) -> tuple[dict, EnrolledFusion]:
    """The detector alone and the two fused ways on the tuning scores; the best fusion."""
    detector = _detector()
    items, verified = int(s["finish_items"]), int(s["finish_verified"])

    def row(name: str, taken_finish: np.ndarray, taken_other: np.ndarray) -> dict:
        return {"way": name, "one_turn": (verified + int(taken_finish.sum())) / max(1, items),
                "distractors_taken": int(taken_other.sum())}

    rows = [row("detector alone (shipped threshold)", s["finish_det"] >= detector.threshold,
                s["other_det"] >= detector.threshold)]
    det_anew = float(s["other_det"].max()) + 0.01
    rows.append(row(f"detector alone (threshold {det_anew:.3f}, over every distractor)",
                    s["finish_det"] >= det_anew, s["other_det"] >= det_anew))
    base = EnrolledFusion(s["other_det"], s["other_cos"], 0.0)
    fused_finish, fused_other = (base.scores(s["finish_det"], s["finish_cos"]),
                                 base.scores(s["other_det"], s["other_cos"]))
    threshold = float(fused_other.max()) + margin
    best: tuple[float, EnrolledFusion] | None = None
    for alone in (False, True):
        extra_f = s["finish_det"] >= det_anew if alone else np.zeros(len(fused_finish), bool)
        extra_o = s["other_det"] >= det_anew if alone else np.zeros(len(fused_other), bool)
        r = row(f"fused (threshold {threshold:.3f})" + (" or detector alone" if alone else ""),
                (fused_finish >= threshold) | extra_f, (fused_other >= threshold) | extra_o)
        rows.append(r)
        if r["distractors_taken"] == 0 and (best is None or r["one_turn"] > best[0]):
            best = (r["one_turn"], EnrolledFusion(s["other_det"], s["other_cos"], threshold,
                                                  alone, det_anew))
    assert best is not None  # the fused threshold sits over every distractor by design
    top = np.argsort(-fused_other)[:TOP]
    summary = {"tuning_finish": items, "verified_by_decoder": verified,
               "tuning_distractors": int(s["other_items"]),
               "distractors_scored": len(s["other_det"]), "ways": rows,
               "chosen_detector_alone": best[1].detector_alone,
               "highest_distractor_detector": float(s["other_det"].max()),
               "highest_distractor_cosine": float(s["other_cos"].max()),
               "highest_fused_distractors": [
                   {"item": str(s["other_label"][i]), "fused": round(float(fused_other[i]), 4),
                    "detector": round(float(s["other_det"][i]), 4),
                    "cosine": round(float(s["other_cos"][i]), 4)} for i in top]}
    return summary, best[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    # Rank units: 1/N per tuning distractor, so 0.001 is about two of the 2,252. (0.01,
    # the detector's margin in probability, is 22 of them here: over the top of the scale.)
    parser.add_argument("--margin", type=float, default=0.001,
                        help="added to the highest distractor's fused score (rank units)")
    parser.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "shopfloor")
    parser.add_argument("--out", type=Path, default=FUSION)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    audio = args.cache / "finish-detector-audio"
    heard = tuning_pass(audio, args.cache)
    summary, fusion = choose(scores(heard, audio, args.cache), args.margin)
    fusion.save(args.out)
    summary["written"] = str(args.out)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        for r in summary.pop("ways"):
            print(f"  {r['way']:<60} one turn {r['one_turn']:6.1%}  distractors taken "
                  f"{r['distractors_taken']}")
        print("\n".join(f"{k:>28}: {v}" for k, v in summary.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
