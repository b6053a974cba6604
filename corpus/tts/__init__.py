"""Speech synthesisers with exact phone timings (espeak-ng, festival, flite).

from imitator.corpus.tts import Voice, Utterance, synthesize, base_voices
"""

from imitator.corpus.tts.synthesize import TTSError, base_voices, synthesize
from imitator.corpus.tts.voice import Utterance, Voice

__all__ = ["Voice", "Utterance", "synthesize", "base_voices", "TTSError"]
