"""The emotion layer: FACS prototypes from the ARKit targets, keyframe blending, validation, and speech first:
an emotion never opens a closure nor closes an open vowel."""

import numpy as np
import pytest

from imitator.face import mediapipe_mesh as mm
from imitator.face.arkit import ARKIT_NAMES
from imitator.face.emotion import (
    EMOTIONS,
    EmotionError,
    apply_layer,
    emotion_weights,
    parse_emotion,
    protected_targets,
    valence_arousal_mix,
)
from imitator.face.rig import CONTROLS, Rig
from imitator.face.topology import default_topology
from imitator.runtime.animation import Animation

IDX = ARKIT_NAMES.index


def speech_animation(n=30):
    """Rig motion: open vowels (jaw 0.8) on frames 0-9 and 20-29, a bilabial closure on 10-19."""
    tpl = default_topology()
    rig = Rig(tpl.template)
    c = np.zeros((n, len(CONTROLS)))
    c[:, CONTROLS.index("jaw")] = 0.8
    c[10:20, CONTROLS.index("jaw")] = 0.3
    c[10:20, CONTROLS.index("close")] = 1.0
    v = rig.deform(c)
    basis = (v - tpl.template[None]).astype(np.float32)  # one morph target per frame: exact
    return Animation(
        vertices=v,
        weights=np.eye(n, dtype=np.float32),
        basis=basis,
        base=tpl.template,
        template=tpl.template,
        faces=tpl.faces,
        inner_lip_pair=tpl.inner_lip_pair,
    )


def inner_gaps_mm(v):
    return np.linalg.norm(v[:, mm.INNER_UPPER[1:-1]] - v[:, mm.INNER_LOWER[1:-1]], axis=-1) * 1000


@pytest.mark.parametrize("emotion", [e for e in EMOTIONS if e != "neutral"])
def test_each_emotion_at_full_intensity_keeps_closures_and_openings(emotion):
    anim = speech_animation()
    layer = emotion_weights({"emotion": emotion, "intensity": 1.0}, anim.num_frames, anim.fps)
    assert layer.max() > 0.5
    out = apply_layer(anim, layer)
    moved = np.linalg.norm(out.vertices - anim.vertices, axis=-1).max() * 1000
    assert moved > 1.5, moved  # the face does change
    before, after = inner_gaps_mm(anim.vertices), inner_gaps_mm(out.vertices)
    assert before[10:20].max() < 1.0  # the closure is closed...
    assert after[10:20].max() < 1.0 and np.abs(after - before).max() < 1e-3  # ...and stays so; vowels stay open
    assert np.abs(out.reconstruct() - out.vertices).max() < 1e-5  # morph players show the same motion


def test_without_protection_disgust_would_part_the_closure():
    """The protection is what keeps the closure: disgust's raw targets (upper lip up) part the lips."""
    from imitator.face.arkit import build_arkit_basis

    anim = speech_animation()
    layer = emotion_weights("disgust", anim.num_frames, anim.fps)
    raw = apply_layer(anim, layer, targets=build_arkit_basis(anim.template, gestures=True))
    prot = apply_layer(anim, layer, targets=protected_targets(anim.template))
    assert inner_gaps_mm(raw.vertices)[10:20].max() > 1.0
    assert np.abs(inner_gaps_mm(prot.vertices) - inner_gaps_mm(anim.vertices)).max() < 1e-3


def test_joy_still_smiles():
    anim = speech_animation()
    prot = apply_layer(anim, emotion_weights("joy", anim.num_frames, anim.fps))
    corner = mm.MOUTH_CORNERS[1]
    assert (prot.vertices[:, corner, 1] - anim.vertices[:, corner, 1]).min() > 2e-3  # the smile still lifts the corner


def test_keyframes_blend_smoothly_and_neutral_is_zero():
    keys = [{"t": 0.0, "emotion": "joy", "intensity": 0.6}, {"t": 2.0, "emotion": "sadness", "intensity": 1.0}]
    w = emotion_weights(keys, 90, 30)
    smile, inner = w[:, IDX("mouthSmileLeft")], w[:, IDX("browInnerUp")]
    assert abs(smile[0] - 0.42) < 1e-6 and inner[0] == 0
    assert smile[-1] == 0 and abs(inner[-1] - 0.8) < 1e-6
    assert np.abs(np.diff(inner)).max() < 0.1  # no jump
    assert np.all(emotion_weights("neutral", 30, 30) == 0) and np.all(emotion_weights(None, 30, 30) == 0)
    assert w.shape == (90, 52) and w.min() >= 0 and w.max() <= 1


def test_valence_arousal_maps_to_a_mix():
    assert (
        dict(valence_arousal_mix(0.8, 0.4)) == pytest.approx({"joy": 1.0}, abs=1e-6)
        or max(valence_arousal_mix(0.8, 0.4), key=lambda x: x[1])[0] == "joy"
    )
    mix = dict(valence_arousal_mix(-0.6, -0.4))
    assert max(mix, key=mix.get) == "sadness" and sum(mix.values()) <= 1.0 + 1e-9
    assert valence_arousal_mix(0.0, 0.0) == ()
    w = emotion_weights({"valence": 0.7, "arousal": 0.3}, 10, 30)
    assert w[:, IDX("mouthSmileLeft")].min() > 0.3


@pytest.mark.parametrize(
    "bad, field",
    [
        ("rage", "emotion.emotion"),
        ({"emotion": "joy", "intensity": 1.5}, "emotion.intensity"),
        ({"emotion": "joy", "intensity": "high"}, "emotion.intensity"),
        ([{"t": 1.0, "emotion": "joy"}, {"t": 0.5, "emotion": "anger"}], "emotion[1].t"),
        ([{"emotion": "joy"}], "emotion[0]"),
        ([{"t": 0.0, "emotion": "fear", "intensity": -0.1}], "emotion[0].intensity"),
        ({"valence": 2.0, "arousal": 0.0}, "emotion.valence"),
        ({"valence": 0.5}, "emotion"),
        ({"emotion": "joy", "colour": "red"}, "emotion"),
        (3, "emotion"),
    ],
)
def test_bad_emotions_raise_naming_the_field(bad, field):
    with pytest.raises(EmotionError) as e:
        parse_emotion(bad)
    assert e.value.field == field and isinstance(e.value, ValueError)
