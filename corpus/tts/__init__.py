"""Speech synthesisers with exact phone timings (espeak-ng, festival, flite).

    from corpus.tts import Voice, Utterance, synthesize, base_voices
"""
from corpus.tts.voice import Utterance, Voice
from corpus.tts.synthesize import TTSError, base_voices, synthesize

__all__ = ["Voice", "Utterance", "synthesize", "base_voices", "TTSError"]
