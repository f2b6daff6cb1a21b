"""Chrome balls without markers: finding the circle among distractors, the camera-frame geometry, and
the map it gives against the environment that was rendered into the photo."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gleam_node.photo import ballphoto
from gleam_node.photo.ballmode import BallMode
from gleam_node.capture.frame import Frame
from gleam_node.capture.intrinsics import intrinsics_from_fov
from gleam_node.mapping.compose import compose_cubemap
from gleam_node.mapping.envmaps import load_environment
from gleam_node.policy import get_policy
from gleam_node.pose import ballfinder, ballpose
from gleam_node.pose.target import MarkerSpec, SphereObject, Target
from gleam_node.pose.tracking import Pose
from gleam_node.sampling.explain import no_samples_reason
from gleam_node.sampling.samples import empty_samples

W, H = 800, 500
PROBES = {
    "grace": "probes/grace_cross.hdr",
    "stpeters": "probes/stpeters_cross.hdr",
    "pisa": "cubes/pisaHDR",
    "esplanade": "equirect/royal_esplanade_1k.hdr",
}


@pytest.fixture(scope="module")
def environments(shared_data):
    return {name: ballphoto.camera_faces(load_environment(shared_data / rel, 128)) for name, rel in PROBES.items()}


def _circle_errors(found, truth):
    return math.hypot(found.x - truth[0], found.y - truth[1]), abs(found.r - truth[2]) / truth[2]


@pytest.mark.parametrize(
    "probe, circle, seed",
    [
        # Grace's dark nave leaves the ball's rim faint against it, a blocky random-texture disc nearby.
        ("grace", (260, 190, 40), 1),
        ("stpeters", (560, 310, 64), 2),
        ("pisa", (400, 250, 105), 3),
        ("esplanade", (140, 380, 58), 5),
    ],
)
def test_auto_finds_the_ball_among_distractors_and_the_map_matches(environments, probe, circle, seed):
    faces = environments[probe]
    intr = intrinsics_from_fov(60.0, W, H)
    image, centre, truth = ballphoto.ball_photo(faces, intr, circle, clutter_seed=seed)
    found = ballfinder.find_ball(image, intrinsics=intr)
    centre_err, radius_err = _circle_errors(found, truth)
    assert centre_err <= 1.0 and radius_err <= 0.01, (found.describe(), truth)
    mode = BallMode("auto", node_id="t", still=True)
    pose, samples, _ = mode.sample(Frame(image, 0.0, 0, True), intr, get_policy("coverage-4"))
    assert pose.ok and mode.still_policy.skip_pixels == 0
    # Every ball pixel inside the grazing limit is a sample.
    assert samples.count > 0.9 * math.pi * truth[2] ** 2 * math.sin(math.radians(80)) ** 2
    policy = mode.still_policy
    res = compose_cubemap(
        samples.directions, samples.radiance, face_size=policy.face_size, radius_texels=policy.radius_texels
    )
    corr, n = ballphoto.map_agreement(res.faces, res.idw_mask, faces, -centre)
    assert corr >= 0.95 and n > 500, corr


# Cluttered rooms without a ball (textured and flat discs, rings, matte balls, bricks): the first
# pass picked a textured disc or a ring confidently in stpeters 3 and 4 and esplanade 2 and 4.
@pytest.mark.parametrize(
    "probe, seed", [("grace", 4), ("stpeters", 3), ("stpeters", 4), ("esplanade", 2), ("esplanade", 4), ("pisa", 5)]
)
def test_cluttered_scene_without_a_ball_is_a_clear_error(environments, probe, seed):
    intr = intrinsics_from_fov(60.0, W, H)
    image = ballphoto.add_clutter(ballphoto.background(environments[probe], intr), (400, 250, 45), seed=seed)
    with pytest.raises(ballfinder.BallNotFound, match=r"^no convincing chrome ball in the image .*--ball \d") as info:
        ballfinder.find_ball(image, intrinsics=intr)
    assert 1 <= len(info.value.choices) <= ballfinder.CHOICES


def test_tracker_follows_a_moving_ball(environments):
    intr = intrinsics_from_fov(60.0, W, H)
    tracker = ballfinder.BallTracker()
    for k, x in enumerate((250.0, 256.0, 263.0)):
        image, _, truth = ballphoto.ball_photo(environments["stpeters"], intr, (x, 300.0, 50.0), clutter_seed=None)
        found = tracker.locate(image, intr)
        assert found.how == ("auto" if k == 0 else "tracked")
        centre_err, radius_err = _circle_errors(found, truth)
        assert centre_err <= 1.0 and radius_err <= 0.01
    assert tracker.searches == 1


def test_crop_without_intrinsics_is_near_orthographic(environments):
    # A long lens seen ball filling a 300x300 crop: no intrinsics known, taken as orthographic.
    faces = environments["pisa"]
    intr = intrinsics_from_fov(4.0, 300, 300)
    image, centre, truth = ballphoto.ball_photo(faces, intr, (149.5, 149.5, 135.0), clutter_seed=None)
    mode = BallMode("auto", node_id="t", still=True)
    pose, samples, _ = mode.sample(Frame(image, 0.0, 0, True), None, get_policy("coverage-4"))
    assert pose.ok and mode.orthographic
    res = compose_cubemap(samples.directions, samples.radiance, face_size=mode.still_policy.face_size, radius_texels=1)
    assert ballphoto.map_agreement(res.faces, res.idw_mask, faces, -centre)[0] >= 0.95


def test_ball_that_does_not_fill_the_frame_needs_intrinsics(environments):
    intr = intrinsics_from_fov(60.0, 640, 400)
    image, _, _ = ballphoto.ball_photo(environments["grace"], intr, (300.0, 200.0, 50.0), clutter_seed=None)
    mode = BallMode("auto", node_id="t", still=True)
    pose, samples, _ = mode.sample(Frame(image, 0.0, 0, True), None, get_policy("coverage-4"))
    assert not pose.ok and samples is None and "--fov-deg" in mode.failure


def test_cone_fit_recovers_spheres_anywhere_in_view():
    intr = intrinsics_from_fov(70.0, 1280, 720)
    rng = np.random.default_rng(3)
    for _ in range(20):
        centre = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 1.0]) * rng.uniform(2, 20)
        radius = rng.uniform(0.2, 1.0)
        axis = centre / np.linalg.norm(centre)
        half = math.asin(radius / np.linalg.norm(centre))
        pts = ballfinder.cone_outline(axis, half, intr, n=60)
        got_axis, got_half = ballpose.fit_cone(pts, intr)
        assert np.degrees(np.arccos(min(1.0, got_axis @ axis))) < 1e-5
        assert got_half == pytest.approx(half, rel=1e-9)
        # The unit sphere on that cone has the same reflection directions as the real one.
        unit = ballpose.ball_centre_camera(ballfinder.BallCircle(0, 0, 1, 1, "auto", pts), intr)
        assert np.allclose(unit * radius, centre, rtol=1e-7)


def test_ball_spec_parsing():
    assert ballfinder.parse_ball_spec("auto") is None
    assert ballfinder.parse_ball_spec(" 640, 360.5,80 ") == (640.0, 360.5, 80.0)
    for bad in ("", "1,2", "1,2,0", "a,b,c", "1,2,-3", "nan,1,2"):
        with pytest.raises(ValueError, match="--ball"):
            ballfinder.parse_ball_spec(bad)


def test_still_face_size_follows_the_ball():
    assert [ballpose.still_face_size(r) for r in (5, 73, 300, 5000)] == [16, 56, 232, 512]


def test_target_outline_check_scores_placed_and_misplaced_spheres(environments):
    intr = intrinsics_from_fov(60.0, 640, 400)
    image, centre, _ = ballphoto.ball_photo(environments["stpeters"], intr, (320.0, 200.0, 60.0), clutter_seed=None)
    frame = Frame(image, 0.0, 0, True)

    def target(c):
        return Target(
            "t", None, None, (np.zeros(3), np.zeros(3)), SphereObject(1.0, np.asarray(c)), np.ones(3, np.float32)
        )

    pose = Pose(np.zeros(3), np.zeros(3), True)
    assert ballfinder.check_target_outline(frame, pose, target(centre), intr) > 0.8
    assert ballfinder.check_target_outline(frame, pose, target(centre + np.array([2.5, 0.0, 0.0])), intr) < 0.3


def test_no_samples_reasons_name_the_cause():
    marker_target = Target(
        "t", MarkerSpec("DICT_4X4_50", 3, 0.1), None, None, SphereObject(0.04, np.zeros(3)), np.ones(3, np.float32)
    )
    assert (
        no_samples_reason(Pose.failed("no_marker"), None, marker_target)
        == "no marker DICT_4X4_50 id 3 found in the frame"
    )
    ok = Pose(np.zeros(3), np.zeros(3), True)
    assert "off the frame" in no_samples_reason(
        ok, empty_samples(0.0, np.zeros(3), np.zeros(3), {"object_off_screen": 1})
    )
    why = no_samples_reason(ok, empty_samples(0.0, np.zeros(3), np.zeros(3), {"saturated": 950, "grazing": 50}))
    assert "saturated" in why and "lower the exposure" in why and "1000" in why
    assert "no convincing" in no_samples_reason(Pose.failed("no_ball"), None, None, "no convincing chrome ball")


BALL_PHOTOS = "ball_photos"


@pytest.mark.realdata
@pytest.mark.parametrize(
    "name",
    [
        "arh_library_1-30s_crop.jpg",
        "arh_library_1-8s_full.jpg",
        "bgl_backyard_1-4s_full.jpg",
        "bgl_backyard_1-800s_full.jpg",
        "boey_lab_1-25s_crop.jpg",
        "boey_lab_1-800s_crop.jpg",
        "isaac_patio_crop.jpg",
        "owl_livingroom_1-125s_crop.jpg",
        "zhiyu_conference_room_full.png",
    ],
)
def test_the_real_ball_photos(shared_data, name):
    """Centre and radius within 4 % of the hand-measured circle (circles.json), as the one-shot finds it.

    Among them the dark tripod frame: the top of the rim is as dark as the post behind it and the
    sky's reflection just inside makes the strongest edge there (the hand measurement took the
    1/4 s frame's circle); the rim consensus (ballrim) takes the outline the other rays lie on."""
    import cv2

    from gleam_node.capture.intrinsics import intrinsics_from_exif

    folder = shared_data / BALL_PHOTOS
    if not (folder / "circles.json").is_file():
        pytest.skip(f"no ball photos in {folder}")
    truth = json.loads((folder / "circles.json").read_text())[name]
    grey = cv2.cvtColor(cv2.imread(str(folder / name)), cv2.COLOR_BGR2GRAY)
    got = intrinsics_from_exif(folder / name, grey.shape[1], grey.shape[0])

    def right(c, tol=0.04):
        return math.hypot(c.x - truth["cx"], c.y - truth["cy"]) <= tol * truth["r"] and abs(c.r / truth["r"] - 1) <= tol

    try:
        found = ballfinder.find_ball(gray8=grey, intrinsics=got[0] if got else None)
    except ballfinder.BallNotFound as refused:
        # Never silently wrong: where the evidence sits at the decision's margin (docs/results.md), a
        # refusal offers the ball first.
        found = refused.choices[0]
    assert right(found), (found.describe(), truth)


def test_the_procedural_room_is_never_a_confident_wrong_pick():
    # The synthetic scene's own room (no shared data) reflected in a ball among clutter: its smooth sky
    # leaves the ball little fine detail, and the first pass picked a textured disc for it, confidently.
    from gleam_node.capture.exif import FULL_FRAME_DIAGONAL_MM
    from gleam_node.capture.intrinsics import Intrinsics
    from gleam_node.synthetic import SyntheticCamera, SyntheticConfig

    w, h = 1224, 816  # bench/bench_memory.py's 1 MP photo: a 28 mm equivalent lens
    f = 28.0 * math.hypot(w, h) / FULL_FRAME_DIAGONAL_MM
    intr = Intrinsics(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]), np.zeros(5), w, h)
    env = SyntheticCamera(SyntheticConfig(fps=0)).scene.ground_truth_cubemap(128)
    s = w / 1200.0
    image, _, truth = ballphoto.ball_photo(
        ballphoto.camera_faces(env), intr, (840.0 * s, 300.0 * s, 62.0 * s), reflectance=0.8, clutter_seed=7
    )
    try:
        found = ballfinder.find_ball(image, intrinsics=intr)
    except ballfinder.BallNotFound:
        return
    centre_err, radius_err = _circle_errors(found, truth)
    assert centre_err <= 0.04 * truth[2] and radius_err <= 0.04, (found.describe(), truth)


@pytest.mark.realdata
def test_two_balls_in_one_photo_are_ambiguous(shared_data):
    """The conference room with its ball copied beside it: two balls that score alike, so no single
    one is clearly the ball (BallAmbiguous, both among the choices; subsampled votes, tried for speed,
    left one out of the proposals and picked the other confidently)."""
    import cv2

    path = shared_data / BALL_PHOTOS / "zhiyu_conference_room_full.png"
    if not path.is_file():
        pytest.skip(f"no {path}")
    bgr = cv2.imread(str(path))
    bgr[600:900, 200:500] = bgr[600:900, 580:880].copy()  # the ball at (727.5, 747.5) again at x - 380
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    intr = intrinsics_from_fov(60.0, grey.shape[1], grey.shape[0])
    with pytest.raises(ballfinder.BallAmbiguous) as info:
        ballfinder.find_ball(gray8=grey, intrinsics=intr)
    centres = [(c.x, c.y) for c in info.value.choices[:2]]
    for x in (727.5, 347.5):
        assert any(math.hypot(cx - x, cy - 747.5) < 5.0 for cx, cy in centres), centres
