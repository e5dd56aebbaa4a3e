"""Hand-written captions of the DeepMimic clips, left/right mirroring, and a tiny tokenizer.

Captions are written for what each clip shows (checked by looking at the converted
motion: e.g. ``walker/turn_left*`` curve to the performer's left).  Tokens follow
HumanML3D's ``word/POS`` format; the tagger is a small lexicon (unknown words -> NOUN),
enough for the T2M evaluator's word+POS input on these captions.
"""
from __future__ import annotations

import re

CAPTIONS: dict[str, list[str]] = {
    "humanoid3d_walk": [
        "a person walks forward.",
        "someone walks straight ahead at a steady pace.",
        "a man is walking forward in a straight line.",
    ],
    "humanoid3d_run": [
        "a person runs forward.",
        "someone jogs straight ahead quickly.",
        "a man is running forward at a fast pace.",
    ],
    "humanoid3d_jump": [
        "a person jumps forward with both feet.",
        "someone swings the arms and leaps forward.",
        "a man does a standing long jump.",
    ],
    "humanoid3d_backflip": [
        "a person does a backflip.",
        "someone jumps up and flips backwards, landing on the feet.",
        "a man performs a back somersault.",
    ],
    "humanoid3d_cartwheel": [
        "a person does a cartwheel.",
        "someone puts the hands on the ground and turns sideways over them.",
        "a man performs a cartwheel and lands on the feet.",
    ],
    "humanoid3d_crawl": [
        "a person crawls forward on hands and knees.",
        "someone is crawling on all fours.",
        "a man crawls along the floor.",
    ],
    "humanoid3d_dance_a": [
        "a person dances and turns around.",
        "someone dances, swinging the arms and spinning in a circle.",
        "a man is dancing and twirling.",
    ],
    "humanoid3d_dance_b": [
        "a person dances energetically.",
        "someone dances, moving the arms and hips to a rhythm.",
        "a man is dancing with lively steps.",
    ],
    "humanoid3d_getup_facedown": [
        "a person lying face down gets up.",
        "someone pushes up from the floor and stands up.",
        "a man lying on the stomach stands up.",
    ],
    "humanoid3d_getup_faceup": [
        "a person lying on the back gets up.",
        "someone sits up from the floor and rises to standing.",
        "a man lying face up stands up.",
    ],
    "humanoid3d_kick": [
        "a person kicks with the right leg.",
        "someone does a high kick with the right foot.",
        "a man kicks up high with the right leg.",
    ],
    "humanoid3d_punch": [
        "a person steps forward and punches.",
        "someone throws punches while stepping forward.",
        "a man punches forward with the right hand.",
    ],
    "humanoid3d_roll": [
        "a person does a forward roll.",
        "someone rolls forward over the shoulders.",
        "a man tucks and rolls on the ground.",
    ],
    "humanoid3d_spin": [
        "a person spins around several times.",
        "someone turns around and around while moving.",
        "a man spins in circles.",
    ],
    "humanoid3d_spinkick": [
        "a person does a spinning kick.",
        "someone spins around and kicks with the right leg.",
        "a man does a spin kick in the air.",
    ],
    "walker_0walk_forward": [
        "a person walks forward.",
        "someone walks ahead in a straight line.",
        "a man is walking forward at a normal pace.",
    ],
    "walker_turn_left0": [
        "a person walks forward and turns left.",
        "someone walks in a curve to the left.",
        "a man is walking and turning to the left.",
    ],
    "walker_turn_left1": [
        "a person walks and turns left.",
        "someone walks while curving to the left.",
        "a man walks in a circle to the left.",
    ],
    "walker_turn_right0": [
        "a person walks forward and turns right.",
        "someone walks in a curve to the right.",
        "a man is walking and turning to the right.",
    ],
    "walker_turn_right1": [
        "a person walks and turns right.",
        "someone walks while curving to the right.",
        "a man walks in a circle to the right.",
    ],
}

_SWAP = {"left": "right", "right": "left", "clockwise": "counterclockwise",
         "counterclockwise": "clockwise"}


def mirror_caption(text: str) -> str:
    """Swap left/right words (case kept) for the mirrored motion."""
    def repl(m: re.Match) -> str:
        w = m.group(0)
        s = _SWAP[w.lower()]
        if w.isupper() and len(w) > 1:
            return s.upper()
        return s.capitalize() if w[0].isupper() else s
    return re.sub(r"\b(left|right|clockwise|counterclockwise)\b", repl, text, flags=re.IGNORECASE)


_POS = {
    "DET": "a an the this that some".split(),
    "PRON": "someone he she it they him her them something".split(),
    "ADP": "in on of to with over along from up down around at by while".split(),
    "CCONJ": "and or but".split(),
    "AUX": "is are was be".split(),
    "ADJ": "steady fast normal straight both full lively front forward_ back right left".split(),
    "ADV": "forward ahead quickly backwards sideways energetically back place".split(),
    "NUM": "one two three".split(),
}
_VERBS = ("walk run jump leap flip land turn perform put crawl dance swing step move get push "
          "stand sit rise kick punch throw roll tuck spin do curve").split()
_TAG = {w: tag for tag, words in _POS.items() for w in words}


def _lemma_verb(word: str) -> "str | None":
    for cand in (word, word[:-1], word[:-2], word[:-3], word[:-3] + "e", word[:-4]):
        if cand in _VERBS:
            return cand
    if word in ("does", "did", "doing"):
        return "do"
    if word in ("gets", "getting"):
        return "get"
    return None


def tokenize(text: str) -> list[str]:
    """``"a person walks."`` -> ``["a/DET", "person/NOUN", "walk/VERB"]`` (HumanML3D format:
    lower-case, punctuation dropped, verbs lemmatised)."""
    out = []
    for w in re.findall(r"[a-z]+", text.lower()):
        if w in _TAG:
            out.append(f"{w}/{_TAG[w]}")
            continue
        v = _lemma_verb(w)
        out.append(f"{v}/VERB" if v else f"{w}/NOUN")
    return out
