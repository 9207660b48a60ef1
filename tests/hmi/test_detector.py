"""The learned "finish" check: its features, its shipped weights on real synthesized audio
cut by the real recognizer, and the training tool's promise to leave the held-out set
alone."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from hmi.asr.detector import FinishDetector, features, load_detector
from hmi.asr.recognizer import Recognizer, first_utterance, make_recognizer
from hmi.audio import PcmSource, read_wav
from lab import speechgen
from runtime.errors import ShopfloorError
from tools import train_finish_detector as training

NOISY = speechgen.Condition(16.0, 50.0, "none", 2)


@pytest.fixture(scope="module")
def detector() -> FinishDetector:
    return load_detector()


@pytest.fixture(scope="module")
def sphinx() -> Recognizer:
    return make_recognizer()


def cut(recognizer: Recognizer, item: speechgen.Item, tmp_path: Path) -> bytes:
    """The utterance as the decoder got it: the recognizer's front end and endpointer."""
    pcm = first_utterance(read_wav(item.render(tmp_path)), recognizer)
    assert pcm is not None, f"no utterance in {item.label}"
    return pcm


def test_features_do_not_depend_on_the_level(sphinx, tmp_path) -> None:
    slt = speechgen.Voice("flite", "slt", 1.0)
    for condition in (speechgen.Condition(), NOISY):
        pcm = cut(sphinx, speechgen.Item("finish", slt, condition), tmp_path)
        base = features(pcm)
        quieter = (np.frombuffer(pcm, dtype=np.int16) * 0.3).astype(np.int16).tobytes()
        assert np.abs(features(quieter) - base).mean() < 0.01
        assert base.shape == (40, 160) and 0.0 <= base.min() and base.max() <= 1.0


@pytest.mark.slow
def test_no_tuning_distractor_reaches_the_threshold(detector, sphinx, tmp_path) -> None:
    """The threshold was set above every negative of the tuning corpus: the shipped weights
    and this numpy network must still agree with that calibration, and "finish" must
    still score above what sounds like it."""
    words = ("finished", "finishing", "punish", "finish it")
    voices = speechgen.TUNING_VOICES[::3]
    for voice in voices:
        for condition in speechgen.TUNING_CONDITIONS[:3]:
            finish = detector.score(cut(sphinx, speechgen.Item("finish", voice, condition),
                                        tmp_path))
            others = [detector.score(cut(sphinx, speechgen.Item(w, voice, condition), tmp_path))
                      for w in words]
            assert max(others) < detector.threshold, (voice.label, condition.label, others)
            if condition.snr_db is None:  # in the quiet room "finish" stands out
                assert finish > max(others), (voice.label, finish, others)


@pytest.mark.slow
def test_no_tuning_no_reaches_the_yes_threshold(detector, sphinx, tmp_path) -> None:
    """The yes threshold sits over every tuning "no" as the decoder heard it, not only
    over those it doubted in one noise draw: in another draw or a later turn it may doubt
    one (set v1, fourth turn: a "no" with a hiss of noise after it, 0.32 against the
    old 0.27)."""
    for voice in speechgen.TUNING_VOICES[::2]:
        for condition in speechgen.TUNING_CONDITIONS:
            fresh = speechgen.Condition(condition.snr_db, condition.hum_hz, condition.tail,
                                        condition.seed + 77)  # a noise draw of its own
            item = speechgen.Item("no", voice, fresh)
            score = detector.yes_score(cut(sphinx, item, tmp_path))
            assert score < detector.yes_threshold, (voice.label, condition.label, score)


def test_damaged_weights_name_the_file(tmp_path) -> None:
    bad = tmp_path / "weights.npz"
    bad.write_bytes(b"not a numpy archive")
    with pytest.raises(ShopfloorError, match=str(bad)):
        load_detector(bad)


def test_training_leaves_the_held_out_set_alone() -> None:
    """No voice of the frozen held-out set and none of its distractors but the two the
    issue names is among what the training tool may draw."""
    held = speechgen.held_out_set()
    held_voices = {i.voice for i in held.finish + held.distractors}
    variants = {v.name.split("+")[1] for v in held_voices if "+" in v.name}
    languages = {v.name.split("+")[0] for v in held_voices if v.engine == "espeak"}
    drawn = training.voices(random.Random(1), 5000)
    engines = {v.engine for v in drawn}
    shift = max(abs(v.pitch) for v in drawn)
    espeak = [v.name.split("+") for v in drawn if v.engine == "espeak"]
    assert not {parts[-1] for parts in espeak if len(parts) > 1} & variants
    assert not {parts[0] for parts in espeak} & languages
    # Another engine's held-out voice is of an engine the tool never draws from (the
    # neural voices of sets v10 and v11), or shifted further in pitch (sox moves the
    # formants with it: another vocal tract) than the tool ever shifts one.
    for voice in held_voices:
        if voice.engine != "espeak":
            assert voice.engine not in engines or abs(voice.pitch) > shift, voice
    words = {*training.FINISH, *training.HARD, *training.PHRASES_WITH, *training.OTHER,
             *training.YES_LIKE, *training.YES, *training.NO}
    assert words & {i.text for i in held.distractors} == {"finished", "finishing"}


@pytest.mark.slow
def test_the_decoder_takes_a_noisy_finish_the_detector_vouches_for(tmp_path) -> None:
    """In machine noise the decoder alone asks back about every "finish"; with the
    detector a clear one is taken in one turn, and "finished" in the same noise is not."""
    assert make_recognizer(finish_detector=False).decoder._detector is None
    recognizer = make_recognizer()  # on, as in the phrasebook
    voice = speechgen.Voice("espeak", "en-us", 150)
    heard = recognizer.recognize(PcmSource.from_wav(
        speechgen.Item("finish", voice, NOISY).render(tmp_path)))
    assert heard.command == "finish" and "taken by the detector" in heard.doubt, heard
    finished = recognizer.recognize(PcmSource.from_wav(
        speechgen.Item("finished", voice, NOISY).render(tmp_path)))
    assert finished.command != "finish", finished


@pytest.mark.slow
def test_the_detector_hears_a_yes_the_decoder_doubts(tmp_path) -> None:
    """flite kal's "yes" ends without the /s/ the decoder's own check wants, so alone it
    asks again; the detector takes it. A "no" in the same voice is never a yes."""
    kal = speechgen.Voice("flite", "kal", 1.0)
    asked = frozenset({"yes", "no", "finish"})
    alone, detecting = make_recognizer(finish_detector=False), make_recognizer()

    def heard(recognizer: Recognizer, text: str, condition: speechgen.Condition):
        wav = speechgen.Item(text, kal, condition).render(tmp_path)
        recognizer.new_stream()
        return recognizer.recognize(PcmSource.from_wav(wav), expect=asked)

    for condition in (speechgen.Condition(), speechgen.TUNING_CONDITIONS[3]):
        doubted = heard(alone, "yes", condition)
        assert doubted.command is None and "no /s/" in doubted.doubt, doubted
        taken = heard(detecting, "yes", condition)
        assert taken.command == "yes" and "yes by the detector" in taken.doubt, taken
        assert heard(detecting, "no", condition).command != "yes"


@pytest.mark.slow
def test_an_enrolled_workers_noisy_finish_is_taken_by_the_fusion(tmp_path) -> None:
    """With a worker enrolled, the detector's score is fused with the word embedding's
    cosine to the worker's own "finish" samples: a "finish" at 11 dB with a click after it
    is taken so, the same voice's "finished" there is not, and a profile without
    embeddings (written before they were kept) leaves the detector alone to decide."""
    from hmi.asr.enrolment import VoiceProfile, enrol
    from lab.speechgen import enrolment_samples

    voice = speechgen.Voice("espeak", "en-us", 150)
    condition = speechgen.Condition(11, 50, "click", 3)
    recognizer = make_recognizer()
    profile = enrol("anna", enrolment_samples(voice, tmp_path, ("finish", "yes", "no")))
    recognizer.profile = profile

    def hear(text: str):
        return recognizer.recognize(PcmSource.from_wav(
            speechgen.Item(text, voice, condition).render(tmp_path)))

    finish = hear("finish")
    assert finish.command == "finish" and "anna's enrolled voice" in finish.doubt, finish
    assert hear("finished").command is None
    recognizer.profile = VoiceProfile(profile.worker, profile.templates, profile.limits)
    assert "enrolled voice" not in hear("finish").doubt
