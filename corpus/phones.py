"""ARPAbet phone normalisation for every synthesiser the corpus uses.

The canonical inventory is the 39 CMU dictionary phones (no stress digits, upper case) plus ``sil``.
Each synthesiser has its own phone set; :func:`to_arpabet` maps one symbol of a named phone set to a
canonical phone.  Symbols that are not in a table raise :class:`UnknownPhoneError`: nothing is ever
guessed silently.  Phone sets:

* ``espeak``: espeak-ng phoneme mnemonics as reported by PHONEME events for the English voices
  (en, en-us, en-gb-scotland, en-gb-x-rp, en-gb-x-gbclan, en-gb-x-gbcwmd, en-029, en-us-nyc).
* ``radio``: festival's American phone set (kal_diphone, cmu_us_slt_arctic_hts) -- also flite's ``cmu``
  set, which is the same inventory.
* ``mrpa``: festival's British phone set (for completeness; no installed festival voice selects it).

Reductions chosen (one synthesiser phone -> one canonical phone, never split):
syllabic em/en/el/@L/n- -> M/N/L, schwa ax -> AH, r-coloured schwa axr -> ER, flaps dx/t# -> T or D
(alveolar either way), glottal stop ? -> T (it replaces a /t/), centring diphthongs (i@, e@, U@) -> their
first vowel, Scottish velar fricative x -> HH,
espeak's hiatus glide ";" (between an i-vowel and a following vowel) -> Y, dental t[ -> T.
"""

from __future__ import annotations

import re

import numpy as np

# The one phone inventory, in a pinned order: it is also the class order of the model's phone head, so a
# trained checkpoint depends on it (tests/test_tts.py pins it). Never reorder; append only with a new model.
PHONES: tuple[str, ...] = (
    "sil",
    "AA",
    "AE",
    "AH",
    "AO",
    "AW",
    "AY",
    "B",
    "CH",
    "D",
    "DH",
    "EH",
    "ER",
    "EY",
    "F",
    "G",
    "HH",
    "IH",
    "IY",
    "JH",
    "K",
    "L",
    "M",
    "N",
    "NG",
    "OW",
    "OY",
    "P",
    "R",
    "S",
    "SH",
    "T",
    "TH",
    "UH",
    "UW",
    "V",
    "W",
    "Y",
    "Z",
    "ZH",
)
PHONE_SET = frozenset(PHONES)
PHONE_INDEX = {p: i for i, p in enumerate(PHONES)}
IGNORE = -100  # torch cross-entropy ignore_index: a frame no phone covers
VOWELS = frozenset({"AA", "AE", "AH", "AO", "AW", "AY", "EH", "ER", "EY", "IH", "IY", "OW", "OY", "UH", "UW"})
BILABIALS = frozenset({"M", "B", "P"})
LABIODENTALS = frozenset({"F", "V"})
OPEN_VOWELS = frozenset({"AA", "AE", "AH", "AO", "AW", "AY"})
ROUNDED = frozenset({"UW", "UH", "OW", "OY", "W"})
STOPS = frozenset({"P", "B", "T", "D", "K", "G"})
SILENCE = "sil"


class UnknownPhoneError(KeyError):
    """A synthesiser emitted a symbol that has no explicit ARPAbet mapping."""


_CMU_PLAIN = {p.lower(): p for p in PHONES if p != "sil"}

# festival "radio" phone set == flite "cmu" phone set (lower-case ARPAbet plus a few extras)
RADIO: dict[str, str] = {
    **_CMU_PLAIN,
    "ax": "AH",
    "axr": "ER",
    "dx": "D",
    "el": "L",
    "em": "M",
    "en": "N",
    "hv": "HH",
    "nx": "N",
    "pau": "sil",
    "h#": "sil",
    "brth": "sil",
    "ssil": "sil",
    "sil": "sil",
}

# festival "mrpa" (British) phone set; several symbols clash with radio, so tables are per phone set.
MRPA: dict[str, str] = {
    "uh": "AH",
    "e": "EH",
    "a": "AE",
    "o": "AA",
    "i": "IH",
    "u": "UH",
    "ii": "IY",
    "uu": "UW",
    "oo": "AO",
    "aa": "AA",
    "@@": "ER",
    "ai": "AY",
    "ei": "EY",
    "oi": "OY",
    "au": "AW",
    "ou": "OW",
    "e@": "EH",
    "i@": "IH",
    "u@": "UH",
    "@": "AH",
    "p": "P",
    "t": "T",
    "k": "K",
    "b": "B",
    "d": "D",
    "g": "G",
    "s": "S",
    "z": "Z",
    "sh": "SH",
    "zh": "ZH",
    "f": "F",
    "v": "V",
    "th": "TH",
    "dh": "DH",
    "ch": "CH",
    "jh": "JH",
    "h": "HH",
    "m": "M",
    "n": "N",
    "ng": "NG",
    "l": "L",
    "y": "Y",
    "r": "R",
    "w": "W",
    "#": "sil",
}

# espeak-ng English phoneme mnemonics (ph_english and its accent variants)
ESPEAK: dict[str, str] = {
    # pauses
    "_": "sil",
    "_:": "sil",
    "_!": "sil",
    "_|": "sil",
    "||": "sil",
    "_^_": "sil",
    "_#": "sil",
    # consonants
    "p": "P",
    "b": "B",
    "t": "T",
    "d": "D",
    "k": "K",
    "g": "G",
    "f": "F",
    "v": "V",
    "T": "TH",
    "D": "DH",
    "s": "S",
    "z": "Z",
    "S": "SH",
    "Z": "ZH",
    "h": "HH",
    "tS": "CH",
    "dZ": "JH",
    "m": "M",
    "n": "N",
    "N": "NG",
    "l": "L",
    "r": "R",
    "j": "Y",
    "w": "W",
    "x": "HH",
    "C": "HH",
    "W": "W",
    "hw": "W",
    "n-": "N",
    "m-": "M",
    "l-": "L",
    "@L": "L",
    "l/": "L",
    "l#": "L",
    "r-": "R",
    "r/": "R",
    "*": "R",
    "t#": "T",
    "d#": "D",
    "t2": "T",
    "d2": "D",
    "k2": "K",
    "?": "T",
    "z/": "Z",
    "s2": "S",
    "z2": "Z",
    ";": "Y",
    "t[": "T",
    "d[": "D",
    "w#": "W",
    "tS2": "CH",
    "dZ2": "JH",
    "t/": "T",
    "j2": "Y",
    "N2": "NG",
    # vowels
    "@": "AH",
    "@2": "AH",
    "@5": "AH",
    "@-": "AH",
    "@/": "AH",
    "a#": "AH",
    "V": "AH",
    "a2": "AH",
    "3": "ER",
    "3:": "ER",
    "@r": "ER",
    "VR": "ER",
    "3r": "ER",
    "a": "AE",
    "aa": "AE",
    "&": "AE",
    "a:": "AA",
    "A:": "AA",
    "A": "AA",
    "A@": "AA",
    "A#": "AA",
    "0": "AA",
    "02": "AA",
    "0#": "AA",
    "0:": "AO",
    "aI": "AY",
    "aI@": "AY",
    "aI3": "AY",
    "aI2": "AY",
    "aI@3": "AY",
    "Ae": "AY",
    "aU": "AW",
    "aU@": "AW",
    "E": "EH",
    "E2": "EH",
    "E3": "EH",
    "E@": "EH",
    "e@": "EH",
    "e": "EH",
    "e:": "EY",
    "eI": "EY",
    "eI@": "EY",
    "i": "IY",
    "i:": "IY",
    "i@": "IH",
    "i@3": "IH",
    "I": "IH",
    "I2": "IH",
    "I#": "IH",
    "I2#": "IH",
    "I@": "IH",
    "I3": "IH",
    "IR": "IH",
    "i:@": "IY",
    "o@": "AO",
    "O": "AO",
    "O:": "AO",
    "O@": "AO",
    "O2": "AO",
    "o:": "OW",
    "o": "OW",
    "oU": "OW",
    "oU#": "OW",
    "O#": "AO",
    "OU": "OW",
    "OI": "OY",
    "0I": "OY",
    "u:": "UW",
    "u": "UW",
    "U": "UH",
    "U@": "UH",
    "U#": "UH",
    "Uu": "UW",
    "u:@": "UW",
    "jU": "UW",
}

PHONE_SETS: dict[str, dict[str, str]] = {
    "espeak": ESPEAK,
    "radio": RADIO,
    "cmu": RADIO,
    "mrpa": MRPA,
    "arpabet": {**{p: p for p in PHONES}},
}

_STRESS = re.compile(r"(?<=[A-Za-z])[0-2]$")


def to_arpabet(symbol: str, phoneset: str) -> str:
    """Map one synthesiser phone symbol of ``phoneset`` to a canonical ARPAbet phone (or ``sil``)."""
    try:
        table = PHONE_SETS[phoneset]
    except KeyError:
        raise ValueError(f"unknown phone set {phoneset!r}; known: {sorted(PHONE_SETS)}") from None
    s = symbol.strip()
    if s in table:
        return table[s]
    if phoneset in ("radio", "cmu", "arpabet"):
        # CMU dictionary style stress digits (AH0, ey1) only exist on vowels of ARPAbet-like sets
        t = _STRESS.sub("", s)
        for cand in (t, t.lower(), t.upper()):
            if cand in table:
                return table[cand]
    raise UnknownPhoneError(f"{phoneset} phone symbol {symbol!r} has no ARPAbet mapping (add it to corpus/phones.py)")


def normalise(symbols, phoneset: str) -> list[str]:
    return [to_arpabet(s, phoneset) for s in symbols]


def is_canonical(phone: str) -> bool:
    return phone in PHONE_SET


def phone_id(p: str) -> int:
    """Class index of a phone label (stress digits and aligner silence names accepted); IGNORE if unknown.
    (Models trained before 2026-12-16 saw the corpus's own "sil" as IGNORE: that lookup upper-cased it.)"""
    p = str(p).strip().rstrip("012")
    if p in ("", "sil", "sp", "spn", "pau", "SIL", "h#"):
        return PHONE_INDEX["sil"]
    return PHONE_INDEX.get(p.upper(), IGNORE)


def frame_phones(phones, phone_times, num_frames: int, fps: int = 30) -> np.ndarray:
    """Phone id per motion frame (frame t at t/fps seconds); IGNORE where no phone covers the frame."""
    out = np.full(num_frames, IGNORE, np.int64)
    phone_times = np.asarray(phone_times, dtype=np.float64).reshape(-1, 2)
    if len(phones) == 0:
        return out
    t = np.arange(num_frames) / fps
    for p, (a, b) in zip(phones, phone_times, strict=True):
        out[(t >= a) & (t < b)] = phone_id(p)
    return out
