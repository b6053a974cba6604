"""Project-written English sentences for the synthetic corpus.

A small template grammar over the project's own word lists (nothing is taken from published sentence
lists such as Harvard or TIMIT).  Sentences are 9-14 words (about 3-5 s at a synthesiser's normal rate),
mix statements, questions, requests and subordinate clauses, and the word lists are deliberately rich in
m/b/p (lip closures) while still covering the other English phones (th, sh, ch, j, zh, ng, r/l, w/y,
vowels and diphthongs).  ``generate_sentences(n, seed)`` is deterministic for a seed and has no
duplicates within one call.
"""

from __future__ import annotations

import random
import re

NAMES = [
    "Bob",
    "Pam",
    "Mabel",
    "Ben",
    "Maria",
    "Pablo",
    "Amber",
    "Tom",
    "Priya",
    "Jamal",
    "Emma",
    "Boris",
    "Penny",
    "Omar",
    "Bella",
    "Kemal",
    "Mia",
    "Hugo",
    "Zoe",
    "Felix",
    "Rupert",
    "Nadia",
    "Quentin",
    "Ruby",
    "Abel",
    "Imogen",
    "Theo",
    "Sophie",
    "Malik",
    "Jasper",
    "Beth",
    "Pedro",
    "Yusuf",
    "Carmen",
    "Wendy",
    "Gustav",
    "Lamar",
    "Philippa",
    "Bram",
    "Chloe",
]

ADJECTIVES = [
    "big",
    "brown",
    "bumpy",
    "bright",
    "empty",
    "purple",
    "simple",
    "humble",
    "plump",
    "pale",
    "broken",
    "polished",
    "smooth",
    "warm",
    "damp",
    "brave",
    "sharp",
    "cheap",
    "ample",
    "happy",
    "modern",
    "murky",
    "pink",
    "tiny",
    "gloomy",
    "shiny",
    "quiet",
    "jagged",
    "yellow",
    "thick",
    "massive",
    "bitter",
    "frozen",
    "vivid",
    "wooden",
    "golden",
    "muddy",
    "gentle",
    "proper",
    "famous",
    "curious",
    "enormous",
    "pleasant",
    "shabby",
    "comfy",
    "crisp",
    "rough",
    "lumpy",
]

# (singular, plural) -- regular nouns only, none starting with a silent letter
NOUNS = [
    ("map", "maps"),
    ("basket", "baskets"),
    ("lamp", "lamps"),
    ("pumpkin", "pumpkins"),
    ("bottle", "bottles"),
    ("mirror", "mirrors"),
    ("blanket", "blankets"),
    ("pebble", "pebbles"),
    ("puppy", "puppies"),
    ("pepper", "peppers"),
    ("banjo", "banjos"),
    ("tomato", "tomatoes"),
    ("bucket", "buckets"),
    ("ribbon", "ribbons"),
    ("hammer", "hammers"),
    ("umbrella", "umbrellas"),
    ("drum", "drums"),
    ("pillow", "pillows"),
    ("bench", "benches"),
    ("magnet", "magnets"),
    ("parcel", "parcels"),
    ("helmet", "helmets"),
    ("cabin", "cabins"),
    ("kettle", "kettles"),
    ("violin", "violins"),
    ("treasure", "treasures"),
    ("garden", "gardens"),
    ("shovel", "shovels"),
    ("jacket", "jackets"),
    ("feather", "feathers"),
    ("window", "windows"),
    ("cherry", "cherries"),
    ("orange", "oranges"),
    ("engine", "engines"),
    ("ladder", "ladders"),
    ("sandwich", "sandwiches"),
    ("thimble", "thimbles"),
    ("monkey", "monkeys"),
    ("camel", "camels"),
    ("postcard", "postcards"),
    ("puzzle", "puzzles"),
    ("button", "buttons"),
    ("biscuit", "biscuits"),
    ("candle", "candles"),
    ("wagon", "wagons"),
    ("napkin", "napkins"),
    ("rabbit", "rabbits"),
    ("compass", "compasses"),
    ("pencil", "pencils"),
    ("whistle", "whistles"),
    ("measure", "measures"),
    ("pudding", "puddings"),
    ("bubble", "bubbles"),
    ("lemon", "lemons"),
    ("mitten", "mittens"),
    ("trumpet", "trumpets"),
]

# (base, past) transitive verbs
VERBS = [
    ("buy", "bought"),
    ("paint", "painted"),
    ("move", "moved"),
    ("grab", "grabbed"),
    ("pack", "packed"),
    ("push", "pushed"),
    ("open", "opened"),
    ("clean", "cleaned"),
    ("pick", "picked"),
    ("bring", "brought"),
    ("borrow", "borrowed"),
    ("mend", "mended"),
    ("drop", "dropped"),
    ("build", "built"),
    ("wrap", "wrapped"),
    ("keep", "kept"),
    ("bump", "bumped"),
    ("sample", "sampled"),
    ("polish", "polished"),
    ("carry", "carried"),
    ("fix", "fixed"),
    ("find", "found"),
    ("drag", "dragged"),
    ("wash", "washed"),
    ("place", "placed"),
    ("print", "printed"),
    ("measure", "measured"),
    ("examine", "examined"),
    ("hide", "hid"),
    ("throw", "threw"),
    ("choose", "chose"),
    ("sell", "sold"),
    ("share", "shared"),
    ("watch", "watched"),
    ("judge", "judged"),
    ("stamp", "stamped"),
]

INTRANSITIVE = [
    "paused",
    "vanished",
    "bloomed",
    "broke",
    "jumped",
    "stopped",
    "mumbled",
    "tumbled",
    "shimmered",
    "collapsed",
    "bounced",
    "faded",
    "rumbled",
    "hummed",
    "wobbled",
    "sparkled",
    "slipped",
    "popped",
    "melted",
    "buzzed",
    "splashed",
    "crumbled",
    "flickered",
    "swayed",
]

ADVERBS = [
    "quickly",
    "barely",
    "happily",
    "promptly",
    "simply",
    "probably",
    "calmly",
    "gently",
    "boldly",
    "nearly",
    "completely",
    "politely",
    "smoothly",
    "bravely",
    "rarely",
    "patiently",
    "proudly",
]

TIMES = [
    "this morning",
    "by midnight",
    "last Monday",
    "before lunch",
    "every summer",
    "in the evening",
    "at dawn",
    "on Tuesday",
    "after the storm",
    "next spring",
    "during the bumpy trip",
    "at the moment",
    "by the time we woke",
    "every Thursday",
    "in September",
    "before the match",
]

PLACES = [
    "the market",
    "the bakery",
    "the museum",
    "the harbour",
    "the pub",
    "the beach",
    "the temple",
    "the library",
    "the campus",
    "the bridge",
    "the playground",
    "the hospital",
    "the studio",
    "the pharmacy",
    "the barber shop",
    "the farmhouse",
    "the post office",
    "the zoo",
    "the shipyard",
    "the mountain path",
    "the old bank",
    "the bus stop",
]

PREPS = ["near", "behind", "beside", "under", "above", "beneath", "past", "by", "opposite"]
DETS = ["the", "a", "my", "our", "every", "that", "her", "his", "their", "one"]
NUMBERS = ["two", "three", "four", "five", "seven", "nine", "twelve", "several", "many", "some"]
MODALS = ["might", "must", "could", "should", "may", "will"]

_TEMPLATES = [
    "{Det} {adj} {noun} {vpast} {det} {adj} {noun} {prep} {det} {noun}.",
    "{Name} {vpast} {det} {adj} {noun} {prep} {place} {time}.",
    "Did {name} {vbase} the {adj} {noun} {prep} {place} {time}?",
    "Please {vbase} {det} {adj} {noun} before {det} {noun} {vintr}.",
    "When {det} {adj} {noun} {vintr}, {name} {vpast} {det} {noun}.",
    "{Name} and {name} {vpast} {num} {adj} {nouns} at {place}.",
    "{Det} {noun} was {adv} {adj}, so {name} {vpast} {det} {adj} {noun}.",
    "{Name} said that {det} {adj} {noun} {vintr} {prep} {place}.",
    "I think {det} {noun} {modal} {vbase} {det} {adj} {noun} {time}.",
    "Why would {name} {vbase} {num} {adj} {nouns} {prep} {place}?",
    "{Name} {adv} {vpast} the {adj} {noun} and then {vpast} {det} {noun}.",
    "{Time}, {name} {vpast} {det} {adj} {noun} {prep} {place}.",
    "{Num} {adj} {nouns} {vintr} {prep} {place} while {name} {vpast} {det} {noun}.",
    "Maybe {name} {modal} {adv} {vbase} {det} {adj} {noun} at {place}.",
    "Nobody expected {det} {adj} {noun} to be {prep} {place} {time}.",
    "How many {adj} {nouns} did {name} {vbase} at {place}?",
]

_VOWEL_START = re.compile(r"^[aeiouAEIOU]")


def _a_an(sentence: str) -> str:
    def fix(m: re.Match) -> str:
        art, word = m.group(1), m.group(2)
        want = "an" if _VOWEL_START.match(word) else "a"
        if art[0].isupper():
            want = want.capitalize()
        return f"{want} {word}"

    return re.sub(r"\b([Aa]n?) (\w+)", fix, sentence)


def _fill(template: str, rng: random.Random) -> str:
    def pick(key: str) -> str:
        low = key[0].lower() + key[1:]
        if low == "det":
            w = rng.choice(DETS)
        elif low == "adj":
            w = rng.choice(ADJECTIVES)
        elif low == "noun":
            w = rng.choice(NOUNS)[0]
        elif low == "nouns":
            w = rng.choice(NOUNS)[1]
        elif low == "vpast":
            w = rng.choice(VERBS)[1]
        elif low == "vbase":
            w = rng.choice(VERBS)[0]
        elif low == "vintr":
            w = rng.choice(INTRANSITIVE)
        elif low == "adv":
            w = rng.choice(ADVERBS)
        elif low == "time":
            w = rng.choice(TIMES)
        elif low == "place":
            w = rng.choice(PLACES)
        elif low == "prep":
            w = rng.choice(PREPS)
        elif low == "name":
            w = rng.choice(NAMES)
        elif low == "num":
            w = rng.choice(NUMBERS)
        elif low == "modal":
            w = rng.choice(MODALS)
        else:
            raise KeyError(key)
        return w[0].upper() + w[1:] if key[0].isupper() else w

    out = re.sub(r"\{(\w+)\}", lambda m: pick(m.group(1)), template)
    return _a_an(out)


def word_count(sentence: str) -> int:
    return len(re.findall(r"[A-Za-z']+", sentence))


def bilabial_letters(sentence: str) -> int:
    """Number of m/b/p letters (a proxy for lip closures; doubled letters count once)."""
    s = re.sub(r"(mm|bb|pp)", lambda m: m.group(0)[0], sentence.lower())
    s = s.replace("mb ", "m ").replace("ph", "f")  # 'lamb' has one closure; 'ph' is /f/
    return sum(s.count(c) for c in "mbp")


def generate_sentences(n: int, seed: int, min_words: int = 9, max_words: int = 14) -> list[str]:
    """``n`` distinct sentences of ``min_words``-``max_words`` words, deterministic for ``seed``."""
    if n < 0:
        raise ValueError("n must be >= 0")
    rng = random.Random(f"imitator-sentences-{seed}")
    out: list[str] = []
    seen: set[str] = set()
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 200 * n + 1000:
            raise RuntimeError(f"could not generate {n} distinct sentences")
        s = _fill(rng.choice(_TEMPLATES), rng)
        s = s[0].upper() + s[1:]
        if not (min_words <= word_count(s) <= max_words) or s in seen:
            continue
        seen.add(s)
        out.append(s)
    return out
