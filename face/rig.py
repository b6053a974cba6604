"""An articulatory rig on the MediaPipe face mesh: the motion source of the synthetic corpus.

Each control is a smooth displacement field over the mesh:

| control        | what it does                                                           |
|----------------|------------------------------------------------------------------------|
| jaw            | rotates the lower face about a jaw (TMJ) axis; 1.0 = 0.22 rad          |
| close          | brings the inner lips together (bilabial closure / press), see below   |
| round          | lips pucker towards the mouth centre and protrude (OW, UW, W)          |
| spread         | mouth corners move outwards and back (IY, EH)                          |
| funnel         | lips flare forwards and part slightly (SH, CH, R)                      |
| upper_raise    | upper lip lifts                                                        |
| lower_depress  | lower lip drops and everts                                             |
| lower_tuck     | lower lip rolls up and back under the upper teeth (F, V)               |
| smile          | corners up and out, cheeks lift                                        |
| corner_pull_l  | left corner pull (idiosyncrasies: coupled to the jaw per speaker)      |
| corner_pull_r  | right corner pull                                                      |

Lateral fields (spread, smile, round) are split into left and right halves so a speaking
style can be asymmetric. `close` is the one control whose size depends on the current
state: a linear field cannot close a gap whose size the jaw decides, so `close = c` moves
the inner lips by the fraction c of their current gap (minus a small residual gap, the
speaker's "press"), and an exact Gaussian-RBF interpolation spreads those node moves over
the lips. With c = 1 the inner-lip midpoints end at the residual gap (<= 0.5 mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imitator.face import mediapipe_mesh as mm

CONTROLS = (
    "jaw",
    "close",
    "round_l",
    "round_r",
    "spread_l",
    "spread_r",
    "funnel",
    "upper_raise",
    "lower_depress",
    "lower_tuck",
    "smile_l",
    "smile_r",
    "corner_pull_l",
    "corner_pull_r",
)
CONTROL_INDEX = {c: i for i, c in enumerate(CONTROLS)}
JAW_RADIANS_PER_UNIT = 0.22
MM = 1e-3


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


@dataclass
class RigGeometry:
    """Per-vertex weights derived once from a template."""

    lower: np.ndarray  # (V,) 0 = upper face, 1 = moves with the jaw
    lip: np.ndarray  # (V,) proximity to the lip contours (1 on them)
    mouth_u: np.ndarray  # (V,) x relative to the mouth half-width (corners at +-1)
    left: np.ndarray  # (V,) 0..1 share on the subject's left side
    cheek: np.ndarray  # (V,) cheek region above/beside the corners
    centre: np.ndarray  # (3,) mouth centre
    jaw_pivot: np.ndarray  # (3,) a point on the jaw axis (axis is +x)


class Rig:
    def __init__(self, template: np.ndarray):
        self.template = np.asarray(template, dtype=np.float64)
        self.geo = self._geometry(self.template)
        self.fields = self._fields(self.template, self.geo)  # control -> (V,3) per unit
        self._close_setup()

    # ---------- geometry ----------
    @staticmethod
    def _geometry(T: np.ndarray) -> RigGeometry:
        up, lo = T[mm.INNER_LIP_PAIR[0]], T[mm.INNER_LIP_PAIR[1]]
        centre = 0.5 * (up + lo)
        rc, lc = T[mm.MOUTH_CORNERS[0]], T[mm.MOUTH_CORNERS[1]]
        half_width = 0.5 * abs(lc[0] - rc[0])
        x, y = T[:, 0] - centre[0], T[:, 1]
        mouth_u = x / half_width
        # The mouth line: the inner contours' midline, interpolated in x; flat beyond the corners.
        xs = (
            np.array([0.5 * (T[a, 0] + T[b, 0]) for a, b in zip(mm.INNER_UPPER, mm.INNER_LOWER, strict=True)])
            - centre[0]
        )
        ys = np.array([0.5 * (T[a, 1] + T[b, 1]) for a, b in zip(mm.INNER_UPPER, mm.INNER_LOWER, strict=True)])
        y_line = np.interp(x, xs, ys)
        # Below-the-mouth share: sharp inside the mouth width, softer over the cheeks.
        beyond = np.clip(np.abs(mouth_u) - 1.0, 0.0, None)
        sigma = (1.5 + 10.0 * beyond) * MM
        lower = 1.0 / (1.0 + np.exp(-(y_line - y) / sigma))
        # The jaw does not drag the face sides above the jaw line: fade with height at the sides.
        lower *= 1.0 - _smoothstep(beyond / 1.2) * _smoothstep((y - (y_line - 25 * MM)) / (30 * MM))
        upper_set = set(mm.OUTER_UPPER + mm.INNER_UPPER) - set(mm.MOUTH_CORNERS + mm.INNER_CORNERS)
        lower_set = set(mm.OUTER_LOWER + mm.INNER_LOWER) - set(mm.MOUTH_CORNERS + mm.INNER_CORNERS)
        lower[list(upper_set)] = 0.0
        lower[list(lower_set)] = 1.0
        lower[list(mm.MOUTH_CORNERS + mm.INNER_CORNERS)] = 0.5
        contour = mm.lip_contour_vertices()
        d_lip = np.min(np.linalg.norm(T[:, None, :] - T[None, contour, :], axis=-1), axis=1)
        lip = np.exp(-((d_lip / (9 * MM)) ** 2))
        left = 1.0 / (1.0 + np.exp(-x / (4 * MM)))
        cheek = np.exp(
            -(((np.abs(x) - half_width * 1.15) / (14 * MM)) ** 2 + ((y - (centre[1] + 12 * MM)) / (16 * MM)) ** 2)
        )
        # TMJ: about level with the nose base, ~8 cm behind the lips.
        jaw_pivot = np.array([centre[0], centre[1] + 28 * MM, centre[2] - 80 * MM])
        return RigGeometry(
            lower=lower, lip=lip, mouth_u=mouth_u, left=left, cheek=cheek, centre=centre, jaw_pivot=jaw_pivot
        )

    @staticmethod
    def _fields(T: np.ndarray, g: RigGeometry) -> dict[str, np.ndarray]:
        V = T.shape[0]
        x = T[:, 0] - g.centre[0]
        r = np.sqrt((x / 1.4) ** 2 + (T[:, 1] - g.centre[1]) ** 2)
        near_mouth = np.exp(-((r / (26 * MM)) ** 2))
        u = np.clip(g.mouth_u, -1.6, 1.6)
        side = np.sign(x)
        f = {}
        # round: pucker in x towards the centre, protrude in z; strongest on the lips.
        rnd = np.zeros((V, 3))
        rnd[:, 0] = -0.32 * x * np.maximum(g.lip, 0.6 * near_mouth)
        rnd[:, 2] = 6.0 * MM * np.maximum(g.lip, 0.5 * near_mouth)
        rnd[:, 1] = 1.0 * MM * g.lip * (1 - 2 * g.lower) * 0.5  # lips purse slightly towards each other's centre
        # spread: corners out and back, lips thin a little.
        spr = np.zeros((V, 3))
        w = np.abs(u) ** 1.5 * np.maximum(near_mouth, g.cheek * 0.6)
        spr[:, 0] = side * 5.5 * MM * w
        spr[:, 1] = 0.6 * MM * w
        spr[:, 2] = -2.0 * MM * w
        # smile: corners up and out, cheeks lift.
        sm = np.zeros((V, 3))
        ws = np.clip(np.abs(u), 0, 1.3) ** 2 * near_mouth
        sm[:, 0] = side * 3.5 * MM * ws
        sm[:, 1] = 4.5 * MM * ws + 2.5 * MM * g.cheek
        sm[:, 2] = -1.0 * MM * ws + 1.0 * MM * g.cheek
        for name, fld in (("round", rnd), ("spread", spr), ("smile", sm)):
            f[name + "_l"] = fld * g.left[:, None]
            f[name + "_r"] = fld * (1 - g.left[:, None])
        # funnel: lips forward and part a little at the middle.
        fun = np.zeros((V, 3))
        mid = np.exp(-((x / (14 * MM)) ** 2)) * g.lip
        fun[:, 2] = 4.0 * MM * g.lip
        fun[:, 1] = 1.6 * MM * mid * (1 - 2 * g.lower)
        fun[:, 0] = -0.12 * x * g.lip
        f["funnel"] = fun
        upr = np.zeros((V, 3))
        upr[:, 1] = 3.0 * MM * g.lip * (1 - g.lower) * np.exp(-((x / (20 * MM)) ** 2))
        upr[:, 2] = 0.8 * MM * g.lip * (1 - g.lower)
        f["upper_raise"] = upr
        dep = np.zeros((V, 3))
        dep[:, 1] = -3.0 * MM * g.lip * g.lower * np.exp(-((x / (20 * MM)) ** 2))
        dep[:, 2] = 1.2 * MM * g.lip * g.lower
        f["lower_depress"] = dep
        tuck = np.zeros((V, 3))
        tuck[:, 1] = 4.0 * MM * g.lip * g.lower * np.exp(-((x / (22 * MM)) ** 2))
        tuck[:, 2] = -4.5 * MM * g.lip * g.lower
        f["lower_tuck"] = tuck
        for name, s in (("corner_pull_l", 1.0), ("corner_pull_r", -1.0)):
            cp = np.zeros((V, 3))
            wc = np.exp(
                -(
                    ((x - s * 0.5 * abs(T[mm.MOUTH_CORNERS[1], 0] - T[mm.MOUTH_CORNERS[0], 0])) / (12 * MM)) ** 2
                    + ((T[:, 1] - g.centre[1]) / (14 * MM)) ** 2
                )
            )
            cp[:, 0] = s * 3.0 * MM * wc
            cp[:, 1] = 2.5 * MM * wc
            cp[:, 2] = -1.0 * MM * wc
            f[name] = cp
        return f

    def _close_setup(self) -> None:
        T = self.template
        self._up_nodes = np.array(mm.INNER_UPPER[1:-1])
        self._lo_nodes = np.array(mm.INNER_LOWER[1:-1])
        xs = T[self._up_nodes, 0]
        sig = 6.0 * MM
        K = np.exp(-((xs[:, None] - xs[None, :]) ** 2) / (2 * sig**2))
        self._K_inv = np.linalg.inv(K + 1e-9 * np.eye(len(xs)))
        Kv = np.exp(-((T[:, 0][:, None] - xs[None, :]) ** 2) / (2 * sig**2))  # (V,N)
        # Vertical falloff from each lip: full on the lip body, fading over the chin / philtrum.
        d_up = np.min(np.linalg.norm(T[:, None] - T[None, self._up_nodes], axis=-1), axis=1)
        d_lo = np.min(np.linalg.norm(T[:, None] - T[None, self._lo_nodes], axis=-1), axis=1)
        fall_up = np.exp(-((d_up / (14 * MM)) ** 2)) * (1 - self.geo.lower)
        fall_lo = np.exp(-((d_lo / (18 * MM)) ** 2)) * self.geo.lower
        self._W_up = (Kv @ self._K_inv) * fall_up[:, None]
        self._W_lo = (Kv @ self._K_inv) * fall_lo[:, None]
        # Make the nodes themselves exact (their falloff is 1 by construction, but be explicit).
        self._W_up[self._up_nodes] = np.eye(len(xs))
        self._W_lo[self._lo_nodes] = np.eye(len(xs))
        self._W_up[self._lo_nodes] = 0.0
        self._W_lo[self._up_nodes] = 0.0

    # ---------- deformation ----------
    def deform(
        self,
        controls: np.ndarray,
        template: np.ndarray | None = None,
        residual_gap: float = 0.3 * MM,
        upper_share: float = 0.3,
    ) -> np.ndarray:
        """controls (T,C) in CONTROLS order -> vertices (T,V,3).

        `template` lets a speaker's identity shape be animated with fields built on the
        base template (the identity variation is small and smooth)."""
        controls = np.atleast_2d(np.asarray(controls, dtype=np.float64))
        base = self.template if template is None else np.asarray(template, dtype=np.float64)
        Tn = controls.shape[0]
        out = np.repeat(base[None], Tn, axis=0)
        # Jaw: rotation about the x axis through the pivot, weighted per vertex.
        theta = controls[:, CONTROL_INDEX["jaw"]][:, None] * JAW_RADIANS_PER_UNIT * self.geo.lower[None, :]
        rel = base - self.geo.jaw_pivot
        c, s = np.cos(theta), np.sin(theta)
        # Opening swings the chin (in front of and below the pivot) down and back.
        out[:, :, 1] = self.geo.jaw_pivot[1] + rel[None, :, 1] * c - rel[None, :, 2] * s
        out[:, :, 2] = self.geo.jaw_pivot[2] + rel[None, :, 1] * s + rel[None, :, 2] * c
        for name, fld in self.fields.items():
            a = controls[:, CONTROL_INDEX[name]]
            if np.any(a):
                out += a[:, None, None] * fld[None]
        close = controls[:, CONTROL_INDEX["close"]]
        if np.any(close > 0):
            gap = out[:, self._up_nodes] - out[:, self._lo_nodes]  # (T,N,3)
            norm = np.linalg.norm(gap, axis=-1, keepdims=True)
            target = gap / np.maximum(norm, 1e-9) * np.minimum(norm, residual_gap)
            delta = np.clip(close, 0, 1)[:, None, None] * (gap - target)  # (T,N,3)
            out -= upper_share * np.einsum("vn,tnk->tvk", self._W_up, delta)
            out += (1 - upper_share) * np.einsum("vn,tnk->tvk", self._W_lo, delta)
        return out.astype(np.float32)

    def inner_gap(self, vertices: np.ndarray) -> np.ndarray:
        up, lo = mm.INNER_LIP_PAIR
        return np.linalg.norm(vertices[..., up, :] - vertices[..., lo, :], axis=-1)
