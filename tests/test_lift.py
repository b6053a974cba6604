"""tracking/lift.py: expression basis, 2-D pose, optical flow and the model-based lift, on data with
known answers (rig motion projected into an image with a known pose)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from imitator.face import mediapipe_mesh as mm
from imitator.face.topology import default_topology
from imitator.tracking.lift import (
    INNER_LIP,
    NO_FLOW,
    ExpressionBasis,
    FlowTracker,
    LiftConfig,
    back_project,
    depth_from_image_motion,
    fit_expression_basis,
    fit_poses_2d,
    lift,
    upper_face_vertices,
)

TOPO = default_topology()
TPL = TOPO.template.astype(np.float64)
LIPS = TOPO.lip_vertices


def _rotation(yaw, pitch, roll):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("yxz", [yaw, pitch, roll], degrees=True).as_matrix()


def _image_pose(R, scale, shift):
    """(3,4) image->template similarity for template->image p = scale R X + [shift, 0]."""
    M = scale * R
    Minv = np.linalg.inv(M)
    t = np.array([shift[0], shift[1], 0.0])
    return np.concatenate([Minv, (-Minv @ t)[:, None]], 1)


def _project(X, pose):
    Ai = np.linalg.inv(pose[:, :3])
    return (X @ Ai.T - Ai @ pose[:, 3])[..., :2]


@pytest.fixture(scope="module")
def rig_motion():
    """Random articulations of the rig: a training set for the basis and a separate test sequence."""
    from imitator.face.rig import CONTROLS, Rig

    rng = np.random.default_rng(0)
    rig = Rig(TOPO.template)

    def sample(n):
        c = np.zeros((n, len(CONTROLS)))
        c[:, :] = rng.uniform(-0.4, 0.8, c.shape) * (rng.random(c.shape) < 0.5)
        return rig.deform(c).astype(np.float64) - TPL

    return sample(400), sample(60)


def test_expression_basis_is_the_pca_and_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    dirs = np.linalg.qr(rng.normal(size=(30, 3)))[0].T  # 3 orthonormal directions in R^30
    coef = rng.normal(size=(500, 3)) * np.array([3.0, 2.0, 0.5])
    coef -= coef.mean(0)
    d = (coef @ dirs).reshape(500, 10, 3) + 0.1
    b = fit_expression_basis(d, components=5, source="unit")
    assert b.components.shape == (5, 10, 3) and b.mean.shape == (10, 3)
    np.testing.assert_allclose(b.mean, 0.1, atol=1e-9)
    flat = b.components.reshape(5, -1)
    np.testing.assert_allclose(flat @ flat.T, np.eye(5), atol=1e-9)
    # the first three span the data; the last two carry (numerically) nothing
    resid = (d.reshape(500, -1) - 0.1) - (d.reshape(500, -1) - 0.1) @ flat[:3].T @ flat[:3]
    assert np.abs(resid).max() < 1e-9
    assert b.std[0] > b.std[1] > b.std[2] > 100 * b.std[3]
    b.save(tmp_path / "b.npz")
    c = ExpressionBasis.load(tmp_path / "b.npz")
    np.testing.assert_allclose(c.components, b.components, atol=1e-6)
    assert c.source == "unit"


def test_pose_from_2d_points_alone():
    R = _rotation(8.0, -5.0, 3.0)
    truth = _image_pose(R, 1800.0, (250.0, -260.0))
    up = upper_face_vertices(TPL)
    assert 150 < len(up) < 400 and TPL[up, 1].min() > TPL[2, 1]
    rng = np.random.default_rng(2)
    pts = _project(TPL, truth) + rng.normal(0, 0.3, (len(TPL), 2))
    init = _image_pose(_rotation(0, 0, 0), 1700.0, (240.0, -250.0))  # a rough start
    fitted = fit_poses_2d(pts[up][None], TPL[up], init[None])[0]
    reproj = np.linalg.norm(_project(TPL, fitted) - _project(TPL, truth), axis=-1)
    assert reproj.max() < 0.5, reproj.max()  # pixels
    # many frames at once (chunked) give the same poses as one at a time
    import imitator.tracking.lift as lift_module

    many = np.repeat(pts[up][None], 5, axis=0)
    old_chunk = lift_module.POSE_CHUNK
    try:
        lift_module.POSE_CHUNK = 2
        chunked = lift_module.fit_poses_2d(many, TPL[up], np.repeat(init[None], 5, axis=0))
    finally:
        lift_module.POSE_CHUNK = old_chunk
    np.testing.assert_allclose(chunked, np.repeat(fitted[None], 5, axis=0), atol=1e-9)
    # back-projection with the right depth returns the template's x/y
    xy = back_project(_project(TPL, truth), truth, TPL[:, 2])
    np.testing.assert_allclose(xy, TPL[:, :2], atol=1e-9)


def _frames(motion, seed=0):
    """Template + motion seen through slowly changing poses; landmarks = exact 2-D projections."""
    rng = np.random.default_rng(seed)
    poses, pts = [], []
    for k, d in enumerate(motion):
        R = _rotation(3 * np.sin(k / 9), 2 * np.sin(k / 13), np.sin(k / 7))
        pose = _image_pose(R, 1800.0, (250 + 4 * np.sin(k / 5), -260.0))
        poses.append(pose)
        pts.append(_project(TPL + d, pose))
    init = [p.copy() for p in poses]
    for p in init:  # the 3-D similarity fit the lift starts from is only roughly right
        p[:, 3] += rng.normal(0, 2e-4, 3)
    return np.stack(pts), np.stack(init), np.stack(poses)


def _closed_first(motion):
    """Put a closed-mouth rest frame first, as the neutral-frame selection expects some."""
    return np.concatenate([np.zeros((12,) + motion.shape[1:]), motion])


def test_lift_recovers_depth_from_exact_landmarks(rig_motion):
    train, test = rig_motion
    basis = fit_expression_basis(train, components=20)
    motion = _closed_first(test)
    pts, init, _ = _frames(motion)
    # the motion starts from a closed rest frame, so the most closed frames' face is the neutral here
    res = lift(pts, init, TPL, basis, config=replace(LiftConfig(), landmark_sigma_mm=0.2, neutral_level="closed"))
    got = res.vertices - res.template
    err = np.linalg.norm(got[:, LIPS] - motion[:, LIPS], axis=-1).mean()
    assert err < 0.3e-3, err  # < 0.3 mm, depth included
    z_true, z_got = motion[:, LIPS, 2].ravel(), got[:, LIPS, 2].ravel()
    assert np.corrcoef(z_true, z_got)[0, 1] > 0.95  # depth motion came from 2-D evidence
    # the neutral face: x/y observed, depth from the prior template
    np.testing.assert_allclose(res.template[:, 2], TPL[:, 2], atol=1e-7)
    assert np.linalg.norm(res.template - TPL, axis=-1).mean() < 0.3e-3


def test_depth_from_image_motion_recovers_depth_that_tracking_noise_spoilt(rig_motion):
    """A frontal camera does not see depth: the lift's depth follows its expression coefficients, and noise in
    them shows most in depth. Predicted again from the x/y motion against a known neutral face, depth comes back
    close to the truth, and x/y stay as they were."""
    train, test = rig_motion
    basis = fit_expression_basis(train, components=20)
    rng = np.random.default_rng(3)
    neutral = TPL + rng.normal(0, 0.5e-3, TPL.shape)  # a neutral face other than the basis's own
    truth = neutral[None] + test
    tracked = truth.copy()
    tracked[..., :2] += rng.normal(0, 0.2e-3, tracked[..., :2].shape)  # x/y tracked well
    # depth spoilt along the expression directions, as noisy coefficients do
    tracked += np.einsum("kn,nvj->kvj", rng.normal(0, 1, (len(test), 20)) * basis.std[:20], basis.components[:20]) * [
        0,
        0,
        1,
    ]
    got = depth_from_image_motion(tracked, neutral, basis, components=20, sigma_mm=0.5)

    def lip_depth_error(x):
        return np.abs(x[:, LIPS, 2] - truth[:, LIPS, 2]).mean()

    assert lip_depth_error(got) < 0.3 * lip_depth_error(tracked), (lip_depth_error(got), lip_depth_error(tracked))
    np.testing.assert_array_equal(got[..., :2], tracked[..., :2].astype(np.float32))
    # a looser x/y noise trusts the x/y less: depth moves toward the prior mean's
    loose = depth_from_image_motion(tracked, neutral, basis, components=20, sigma_mm=50.0)
    mean_depth = neutral[None, :, 2] + basis.mean[None, :, 2]
    assert np.abs(loose[..., 2] - mean_depth).mean() < np.abs(got[..., 2] - mean_depth).mean()
    with pytest.raises(ValueError, match="depth_from_xy_sigma_mm"):
        LiftConfig(depth_from_xy_sigma_mm=-1.0)


def test_flow_points_correct_under_read_landmarks(rig_motion):
    """Landmarks that follow only 40 % of the motion (as mediapipe does at the mouth corners) plus exact
    flow tracks for part of the vertices: the fit follows the flow, and the reference frame does not matter."""
    train, test = rig_motion
    basis = fit_expression_basis(train, components=20)
    motion = _closed_first(test)
    pts_true, init, poses = _frames(motion)
    rest = np.stack([_project(TPL, p) for p in poses])
    under = rest + 0.4 * (pts_true - rest)
    rng = np.random.default_rng(3)
    ok = rng.random(pts_true.shape[:2]) < 0.6
    ok[:, INNER_LIP] = False
    cfg = LiftConfig(neutral_level="closed")  # the motion starts from a closed rest frame

    def lip_error(res):
        return float(np.linalg.norm((res.vertices - res.template)[:, LIPS] - motion[:, LIPS], axis=-1).mean())

    without = lip_error(lift(under, init, TPL, basis, config=cfg))
    errors = []
    for ref in (0, 30):  # a rest frame and an articulated one
        flow = pts_true + (under[ref] - pts_true[ref])  # flow starts at the reference's (biased) landmarks
        errors.append(lip_error(lift(under, init, TPL, basis, flow, ok, ref, cfg)))
    assert max(errors) < 0.35 * without, (errors, without)
    assert abs(errors[0] - errors[1]) < 0.3 * without, errors


def test_robust_flow_weights_discount_slipped_tracks(rig_motion):
    """Exact flow for most accepted points, but a fifth of them slipped (a window straddling the opening mouth
    follows the wrong texture: its track lags the motion and wanders by a few pixels). Counted fully, those
    points drag every frame's expression; reweighted robustly (the default), the fit follows the points that agree."""
    train, test = rig_motion
    basis = fit_expression_basis(train, components=20)
    motion = _closed_first(test)
    pts_true, init, poses = _frames(motion)
    rest = np.stack([_project(TPL, p) for p in poses])
    rng = np.random.default_rng(5)
    ok = rng.random(pts_true.shape[:2]) < 0.6
    ok[:, INNER_LIP] = False
    flow = pts_true.copy()
    slipped = ok & (rng.random(ok.shape) < 0.2)
    lagging = rest + 0.3 * (pts_true - rest) + rng.normal(0, 3.0, pts_true.shape)
    flow[slipped] = lagging[slipped]

    def lip_error(cfg, flow_points):
        res = lift(pts_true, init, TPL, basis, flow_points, ok, 0, cfg)
        return float(np.linalg.norm((res.vertices - res.template)[:, LIPS] - motion[:, LIPS], axis=-1).mean())

    cfg = LiftConfig(neutral_level="closed")
    plain = lip_error(replace(cfg, flow_robust_iterations=0), flow)
    robust = lip_error(cfg, flow)
    clean = lip_error(cfg, pts_true)
    assert plain - clean > 2e-4, (plain, clean)  # the slipped tracks do harm when counted fully
    assert robust - clean < 0.25 * (plain - clean), (robust, clean, plain)  # measured: 0.02 of it is left
    # with nothing slipped the reweighting changes little
    assert lip_error(cfg, pts_true) < 1.2 * lip_error(replace(cfg, flow_robust_iterations=0), pts_true) + 1e-5
    with pytest.raises(ValueError, match="flow_robust"):
        LiftConfig(flow_robust_scale=0.0)
    with pytest.raises(ValueError, match="lip_flow_finest_scale"):
        LiftConfig(lip_flow_finest_scale=-1)


def test_neutral_level_from_the_expression_prior():
    """Speakers who never show their neutral face: they hold a rest posture (jaw a little open, lips rounded) while
    they talk, as the rig's speakers do. Taking the most closed frames as the neutral puts their posture into the
    neutral and leaves it out of every frame's motion; the prior's level (the clip's mean expression = the basis
    mean, the corpus's mean posture) keeps it. The vertices are the same either way: only their split into neutral
    face and motion differs."""
    from imitator.face.rig import CONTROL_INDEX, CONTROLS, Rig

    rng = np.random.default_rng(7)
    rig = Rig(TOPO.template)
    rest = np.zeros(len(CONTROLS))
    rest[CONTROL_INDEX["jaw"]], rest[CONTROL_INDEX["round_l"]], rest[CONTROL_INDEX["round_r"]] = 0.15, 0.3, 0.3

    def sample(n):
        c = rng.uniform(-0.4, 0.8, (n, len(CONTROLS))) * (rng.random((n, len(CONTROLS))) < 0.5)
        return rig.deform(c + rest).astype(np.float64) - TPL

    basis = fit_expression_basis(sample(400), components=20)
    motion = sample(150)  # a fresh clip of the same speakers' motion
    pts, init, _ = _frames(motion)
    results = {
        level: lift(pts, init, TPL, basis, config=replace(LiftConfig(), landmark_sigma_mm=0.2, neutral_level=level))
        for level in ("closed", "prior")
    }
    np.testing.assert_allclose(results["closed"].vertices, results["prior"].vertices, atol=1e-9)

    def lip_error(res):
        return float(np.linalg.norm((res.vertices - res.template)[:, LIPS] - motion[:, LIPS], axis=-1).mean())

    closed, prior = lip_error(results["closed"]), lip_error(results["prior"])
    assert prior < 0.5 * closed, (prior, closed)
    mean_motion = (results["prior"].vertices - results["prior"].template).mean(0)
    np.testing.assert_allclose(mean_motion, basis.mean, atol=1e-6)
    assert results["prior"].info["neutral_level"] == "prior"
    with pytest.raises(ValueError, match="neutral_level"):
        LiftConfig(neutral_level="median")
    with pytest.raises(ValueError, match="generic_level_share"):
        LiftConfig(generic_level_share=1.5)


def test_flow_tracker_follows_texture_and_skips_inner_lip_and_outline():
    import cv2

    rng = np.random.default_rng(4)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (256, 256)).astype(np.float32), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    base = rng.uniform(60, 196, (mm.NUM_VERTICES, 2)).astype(np.float32)
    cfg = LiftConfig(reference_window=3)
    tr = FlowTracker(cfg)
    shifts = [(0.0, 0.0), (1.3, -0.7), (2.6, 1.9), (-3.2, 0.4)]
    for k, (dx, dy) in enumerate(shifts):
        M = np.float32([[1, 0, dx], [0, 1, dy]])
        img = cv2.warpAffine(tex, M, (256, 256), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        lm = base + np.float32([dx, dy]) + rng.normal(0, 1.0, base.shape).astype(np.float32)  # noisy landmarks
        if k == 0:  # the most closed frame becomes the reference
            lm[mm.INNER_LIP_PAIR[1]] = lm[mm.INNER_LIP_PAIR[0]]
        tr.push(k, img, lm)
    tr.finish()
    assert tr.reference[0] == 0 and set(tr.points) == {0, 1, 2, 3}
    ref_lm = tr.reference[2]
    for k, (dx, dy) in enumerate(shifts):
        ok = tr.ok[k]
        assert not ok[NO_FLOW].any() and set(INNER_LIP) <= set(NO_FLOW) and 10 in NO_FLOW and 152 in NO_FLOW
        assert ok.mean() > 0.8
        err = np.linalg.norm(tr.points[k][ok] - (ref_lm[ok] + np.float32([dx, dy])), axis=-1)
        # sub-pixel, while the landmarks handed in are 1 px noisy
        assert np.median(err) < 0.1 and err.max() < 0.5, (k, np.median(err), err.max())


def test_flow_in_its_own_thread_gives_the_same_tracks_and_raises_its_errors():
    """track_video runs the flow beside mediapipe (background=True): same points and acceptances as inline, with a
    backlog smaller than the clip; an error in the thread reaches finish() and leaves no thread running."""
    import cv2

    rng = np.random.default_rng(5)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (256, 256)).astype(np.float32), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    base = rng.uniform(60, 196, (mm.NUM_VERTICES, 2)).astype(np.float32)
    frames = []
    for k in range(12):
        d = rng.uniform(-3, 3, 2).astype(np.float32)
        img = cv2.warpAffine(
            tex,
            np.float32([[1, 0, d[0]], [0, 1, d[1]]]),
            (256, 256),
            flags=cv2.INTER_CUBIC,
            borderMode=cv2.BORDER_REFLECT,
        )
        frames.append((k, img, base + d + rng.normal(0, 1.0, base.shape).astype(np.float32)))
    inline, threaded = (
        FlowTracker(LiftConfig(reference_window=3)),
        FlowTracker(LiftConfig(reference_window=3), background=True, max_pending=2),
    )
    for tr in (inline, threaded):
        for k, img, lm in frames:
            tr.push(k, img, lm)
        tr.finish()
    assert set(threaded.points) == set(inline.points) == set(range(12))
    for k in range(12):
        assert np.array_equal(threaded.points[k], inline.points[k]) and np.array_equal(threaded.ok[k], inline.ok[k])
    broken = FlowTracker(LiftConfig(reference_window=1), background=True)
    broken.push(0, frames[0][1], frames[0][2])
    broken.push(1, frames[1][1][:10, :10], frames[1][2])  # a frame of another size is refused
    with pytest.raises(ValueError, match="one size"):
        broken.finish()
    assert broken._pool is None


def test_ship_step_adds_the_corpus_basis_to_a_model_dir(tmp_path):
    """`imitator ship` / `imitator expression-basis`: the train split's motion PCA lands beside the ONNX
    files with its sha256 in metadata.json, and the worker's loader finds it."""
    import hashlib
    import json

    from harness.fake_corpus import make_fake_corpus
    from imitator.corpus import format as cf
    from imitator.shipping.ship import add_expression_basis
    from imitator.tracking.lift import BASIS_FILE, load_basis

    corpus = make_fake_corpus(tmp_path / "corpus", n_train=2, n_val=1, n_test=1, seqs_per_speaker=2)
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    (model_dir / "metadata.json").write_text(json.dumps({"files": {}}))
    path = add_expression_basis(model_dir, corpus, components=6, log=lambda *a: None)
    meta = json.loads((model_dir / "metadata.json").read_text())
    assert meta["files"][BASIS_FILE] == hashlib.sha256(path.read_bytes()).hexdigest()
    basis = load_basis(model_dir)
    train = [s for s in cf.iter_sequences(corpus, split="train", load_audio=False)]
    assert basis.components.shape == (6,) + train[0].template.shape
    # it spans the training motion (every 3rd frame was used; all frames are reconstructed closely)
    d = np.concatenate([s.vertices - s.template for s in train]).reshape(-1, basis.components[0].size)
    flat = basis.components.reshape(6, -1)
    resid = (d - basis.mean.ravel()) - (d - basis.mean.ravel()) @ flat.T @ flat
    assert np.abs(resid).mean() < 0.25 * np.abs(d - basis.mean.ravel()).mean()
    assert load_basis(tmp_path) is None


def _warped_lip_frames(seed: int = 6):
    """A random texture warped piecewise-affinely by rig motion (jaw, smiles): (reference landmarks, true landmark
    positions per frame, frames). Frame 0 is the unmoved, closed reference; the lips move up to ~20 px."""
    import cv2

    from harness.video_fixture import Warper
    from imitator.face.rig import CONTROL_INDEX, CONTROLS, Rig

    rng = np.random.default_rng(seed)
    size = 256
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 1.5)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    scale = 1400.0  # pixels per metre: a ~70 px mouth
    ref_lm = (TPL[:, :2] * np.array([1, -1]) * scale + np.array([size / 2, size / 2 + 20])).astype(np.float32)
    c = np.zeros((6, len(CONTROLS)))
    for k, (jaw, smile) in enumerate([(0, 0), (0.3, 0.0), (0.6, 0.2), (0.2, 0.6), (0.5, 0.0), (0.8, 0.3)]):
        c[k, CONTROL_INDEX["jaw"]] = jaw
        c[k, CONTROL_INDEX["smile_l"]] = c[k, CONTROL_INDEX["smile_r"]] = smile
    motion = Rig(TOPO.template).deform(c).astype(np.float64) - TPL
    true = ref_lm[None] + (motion[:, :, :2] * np.array([1, -1]) * scale).astype(np.float32)
    warper = Warper(tex, ref_lm, mm.tessellation_triangles())
    frames = [warper.warp(t, np.float64([[1, 0, 0], [0, 1, 0]])) for t in true]
    return ref_lm, true, frames, rng


def test_lip_flow_refined_against_the_fitted_motion_reads_what_the_first_pass_smoothed_away():
    """FlowTracker.refine_lips: each frame warped back by a fitted motion, DIS on the rest. Given a fit that
    under-reads the motion by 30 % (as a lift on smoothed flow does), the lip points' tracks land 2-3x closer to where
    their texture went than the first pass's (median 0.41 / 0.91 / 0.29 / 0.65 / 1.15 px -> 0.14 / 0.33 / 0.14 /
    0.26 / 0.38 here); given the true motion, on it."""
    from imitator.tracking.lift import _LipWarp

    ref_lm, true, frames, rng = _warped_lip_frames()
    tracker = FlowTracker(LiftConfig(reference_window=1))
    for k, img in enumerate(frames):  # the reference's landmarks exact, the others' 1 px noisy
        tracker.push(k, img, true[k] + (rng.normal(0, 1.0, true[k].shape).astype(np.float32) if k else 0))
    tracker.finish()
    lips = _LipWarp(tracker.reference[1], tracker.reference[2], tracker.cfg).points
    assert len(lips) > 50 and set(lips) <= set(np.setdiff1d(np.arange(mm.NUM_VERTICES), NO_FLOW))
    first = {k: (tracker.points[k][lips].copy(), tracker.ok[k][lips].copy()) for k in range(len(frames))}

    def median_error(points, ok, k):
        return float(np.median(np.linalg.norm(points - true[k][lips], axis=1)[ok]))

    info = tracker.refine_lips({k: ref_lm + 0.7 * (true[k] - ref_lm) for k in range(len(frames))})
    assert info["frames"] == len(frames) and info["points"] == len(lips) and info["accepted_share"] > 0.9
    assert np.array_equal(tracker.points[0][lips], ref_lm[lips])  # the reference stays where it is
    for k in range(1, len(frames)):
        before, after = median_error(*first[k], k), median_error(tracker.points[k][lips], tracker.ok[k][lips], k)
        assert after < 0.5 * before and after < 0.5, (k, before, after)
        assert tracker.ok[k][lips].mean() > 0.9
    exact = FlowTracker(LiftConfig(reference_window=1))
    for k, img in enumerate(frames):
        exact.push(k, img, true[k])
    exact.finish()
    exact.refine_lips({k: true[k] for k in range(len(frames))})
    for k in range(1, len(frames)):
        assert median_error(exact.points[k][lips], exact.ok[k][lips], k) < 0.25  # measured 0.04-0.19 px


def test_lip_warp_field_stays_between_its_corners_even_in_a_closed_mouths_thin_triangles():
    """The warp-back's displacement field over the reference's lip box: each pixel's displacement is a convex mix of
    its triangle's corners' (a closed mouth's triangles between the lips have no area, and raw barycentric weights
    there had sent a few tracks hundreds of pixels away)."""
    from imitator.tracking.lift import _LipWarp

    ref_lm, true, frames, rng = _warped_lip_frames()
    warp = _LipWarp(frames[0], ref_lm, LiftConfig())
    assert warp.points.size > 50 and np.allclose(warp.weights.sum(-1), 1.0) and (warp.weights >= 0).all()
    for _ in range(5):
        d = rng.normal(0, 5.0, (mm.NUM_VERTICES, 2))
        field = warp.field(d)
        corners = d[warp.corner_ids]  # (h,w,3,2)
        inside = warp.inside
        assert (field[inside] >= corners[inside].min(1) - 1e-4).all()
        assert (field[inside] <= corners[inside].max(1) + 1e-4).all()
        assert np.allclose(field[~inside], d[warp.points].mean(0), atol=1e-4)
    assert np.abs(warp.field(true[5] - ref_lm)).max() <= np.abs(true[5] - ref_lm).max() + 1e-4


def test_lip_flow_refinement_off_keeps_no_frames():
    ref_lm, true, frames, _ = _warped_lip_frames()
    tracker = FlowTracker(LiftConfig(reference_window=1, lip_refine_passes=0))
    for k, img in enumerate(frames[:3]):
        tracker.push(k, img, true[k])
    tracker.finish()
    assert tracker.crops == {} and tracker.refine_lips({k: true[k] for k in range(3)}) == {"frames": 0}
    with pytest.raises(ValueError, match="lip_refine_passes"):
        LiftConfig(lip_refine_passes=-1)
