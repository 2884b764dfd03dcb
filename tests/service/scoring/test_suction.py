"""Closed-form cases of the suction model (METHOD.md §7)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import Box, Scene, look_at, render_depth
from service.geometry.transform import invert_rigid, transform_points
from service.scoring.suction import (
    DepthSurface,
    SuctionModelParams,
    SurfaceIndex,
    score_suction,
    seal_scores,
    suction_frames,
    wrench_scores,
)

CUP_R = 0.01
DOWN = np.array([[0.0, 0.0, -1.0]])
GRAVITY = np.array([0.0, 0.0, -1.0])
SPACING = 0.00025


def grid(xmin: float, xmax: float, ymin: float, ymax: float, spacing: float = SPACING):
    xs = np.arange(xmin, xmax + spacing / 2, spacing)
    ys = np.arange(ymin, ymax + spacing / 2, spacing)
    x, y = np.meshgrid(xs, ys)
    return x.ravel(), y.ravel()


def flat_face(half: float = 0.03) -> np.ndarray:
    x, y = grid(-half, half, -half, half)
    return np.stack([x, y, np.zeros_like(x)], axis=1)


def box_surface(half: float = 0.03, height: float = 0.04) -> np.ndarray:
    """Top face z = 0 of a box [-half, half]^2 with its four sides down to -height."""
    top = flat_face(half)
    s, h = grid(-half, half, -height, 0.0, spacing=0.0005)
    sides = [
        np.stack([np.full_like(s, half), s, h], 1),
        np.stack([np.full_like(s, -half), s, h], 1),
        np.stack([s, np.full_like(s, half), h], 1),
        np.stack([s, np.full_like(s, -half), h], 1),
    ]
    return np.concatenate([top, *sides])


FLAT = SurfaceIndex(flat_face())
BOX = SurfaceIndex(box_surface())


def tilted(deg: float) -> np.ndarray:
    th = math.radians(deg)
    return np.array([[math.sin(th), 0.0, -math.cos(th)]])


def closed_form_tilt_seal(deg: float, r: float = CUP_R) -> float:
    """A continuous ring of radius r on a plane tilted by theta to the cup axis has
    heights r tan(theta) cos(phi): Var = r^2 tan^2 / 2, and the steepest ring edge is
    longer than ideal by 1 / cos(theta). So seal = exp(-1e5 r^2 tan^2 / 2) cos(theta)."""
    t = math.tan(math.radians(deg))
    return math.exp(-1e5 * r * r * t * t / 2) * math.cos(math.radians(deg))


def test_flat_face_centre_seals_perfectly() -> None:
    assert seal_scores(FLAT, np.zeros((1, 3)), DOWN)[0] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize(("deg", "method_value"), [(10.0, 0.83), (20.0, 0.46)])
def test_tilted_approach_matches_the_closed_form(deg: float, method_value: float) -> None:
    seal = seal_scores(FLAT, np.zeros((1, 3)), tilted(deg))[0]
    # Binning (5 degree bins, 1 mm band, max per bin) moves the value slightly below
    # the continuous ring's closed form.
    assert seal == pytest.approx(closed_form_tilt_seal(deg), abs=0.01)
    assert seal == pytest.approx(method_value, abs=0.025)


def test_seal_decreases_with_tilt_and_fails_at_45_degrees() -> None:
    seals = [seal_scores(FLAT, np.zeros((1, 3)), tilted(d))[0] for d in (0, 5, 10, 15, 20, 25)]
    assert all(a > b for a, b in zip(seals, seals[1:], strict=False))
    assert seal_scores(FLAT, np.zeros((1, 3)), tilted(45.0))[0] == 0.0


@pytest.mark.parametrize(
    "contact", [[0.03, 0.0, 0.0], [0.027, 0.0, 0.0], [0.03, 0.03, 0.0], [0.025, -0.025, 0.0]]
)
def test_edges_and_corners_fail_to_seal(contact: list[float]) -> None:
    assert seal_scores(BOX, np.array([contact]), DOWN)[0] == 0.0


def test_box_top_centre_seals() -> None:
    assert seal_scores(BOX, np.zeros((1, 3)), DOWN)[0] == pytest.approx(1.0)


def test_ball_top_seals_almost_perfectly() -> None:
    radius, n = 0.033, 60000
    i = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * i / n)
    azim = math.pi * (1 + math.sqrt(5)) * i
    ball = radius * np.stack(
        [np.cos(azim) * np.sin(polar), np.sin(azim) * np.sin(polar), np.cos(polar)], axis=1
    )
    seal = seal_scores(SurfaceIndex(ball), np.array([[0.0, 0.0, radius]]), DOWN)[0]
    assert 0.95 <= seal <= 1.0  # METHOD.md: 0.98


def test_thin_handle_seals_poorly() -> None:
    radius = 0.01
    xs = np.arange(-0.04, 0.04, 0.0003)
    angles = np.arange(0.0, 2 * math.pi, 0.0003 / radius)
    x, a = np.meshgrid(xs, angles)
    handle = np.stack([x.ravel(), radius * np.sin(a).ravel(), radius * np.cos(a).ravel()], 1)
    seal = seal_scores(SurfaceIndex(handle), np.array([[0.0, 0.0, radius]]), DOWN)[0]
    assert 0.35 <= seal <= 0.6  # METHOD.md: 0.42-0.50


def test_intrusion_fails_at_once() -> None:
    bump = np.array([[0.004, 0.0, 0.006]])  # 6 mm high, inside the cup
    surface = SurfaceIndex(np.concatenate([flat_face(), bump]))
    assert seal_scores(surface, np.zeros((1, 3)), DOWN)[0] == 0.0
    low_bump = SurfaceIndex(np.concatenate([flat_face(), [[0.004, 0.0, 0.004]]]))
    assert seal_scores(low_bump, np.zeros((1, 3)), DOWN)[0] > 0.0


def test_far_end_of_a_long_bar_has_a_lower_wrench_than_its_middle() -> None:
    com = np.array([0.0, 0.0, -0.01])
    contacts = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.04, 0.0, 0.0]])
    approaches = np.repeat(DOWN, 3, axis=0)
    wrench = wrench_scores(contacts, approaches, np.tile(com, (3, 1)), GRAVITY, CUP_R)
    assert wrench[0] == pytest.approx(1.0)
    assert wrench[0] > wrench[1] > wrench[2]
    limit = 15.6 * CUP_R * math.pi
    expected = [1 - min(9.8 * d / limit, 1) for d in (0.0, 0.02, 0.04)]
    np.testing.assert_allclose(wrench, expected, atol=1e-12)


def test_wrench_counts_bending_but_not_torsion_about_the_cup_axis() -> None:
    contact = np.zeros((1, 3))
    side = np.array([[1.0, 0.0, 0.0]])  # a horizontal cup, travelling along +x
    # Centre of mass 3 cm into the object along the cup axis: gravity bends the cup.
    assert wrench_scores(contact, side, np.array([[0.03, 0.0, 0.0]]), GRAVITY)[0] < 1.0
    # Centre of mass straight above the contact: no lever arm, no torque.
    assert wrench_scores(contact, side, np.array([[0.0, 0.0, 0.03]]), GRAVITY)[0] == 1.0
    # Centre of mass off to the side: the torque is about the cup axis (torsion).
    assert wrench_scores(contact, side, np.array([[0.0, 0.03, 0.0]]), GRAVITY)[0] == 1.0


def test_a_colliding_cup_scores_zero() -> None:
    post = np.stack([np.full(40, 0.003), np.zeros(40), np.linspace(0.02, 0.08, 40)], axis=1)
    scene = SurfaceIndex(np.concatenate([flat_face(), post]))
    contacts = np.array([[0.0, 0.0, 0.0], [-0.02, 0.0, 0.0]])
    approaches = np.repeat(DOWN, 2, axis=0)
    scores = score_suction(scene, contacts, approaches, contacts, GRAVITY, CUP_R)
    assert scores.seal[0] == pytest.approx(1.0) and scores.collision[0] == 1.0
    assert scores.quality[0] == 0.0
    assert scores.collision[1] == 0.0 and scores.quality[1] == pytest.approx(1.0)
    np.testing.assert_allclose(
        scores.quality, scores.seal * scores.wrench * (1 - scores.collision)
    )


def test_batched_scores_equal_one_at_a_time_scores() -> None:
    rng = np.random.default_rng(0)
    contacts = np.c_[rng.uniform(-0.03, 0.03, (40, 2)), np.zeros(40)]
    approaches = -np.c_[rng.normal(0, 0.15, (40, 2)), np.ones(40)]
    approaches /= np.linalg.norm(approaches, axis=1, keepdims=True)
    com = contacts + rng.normal(0, 0.02, (40, 3))
    batch = score_suction(BOX, contacts, approaches, com, GRAVITY, chunk=7)
    for i in range(0, 40, 9):
        part = slice(i, i + 1)
        one = score_suction(BOX, contacts[part], approaches[part], com[part], GRAVITY)
        assert one.quality[0] == pytest.approx(batch.quality[i])
        assert one.seal[0] == pytest.approx(batch.seal[i])


def test_a_depth_surfaces_seal_does_not_depend_on_the_other_contacts() -> None:
    # A wall 0.6 m in front of the camera, read densely on the left and at every third
    # pixel row and column on the right. The sparse contact's wider ring band must not
    # widen (and so stride) the dense contacts' gathers: each contact scores as alone.
    intr = CameraIntrinsics(fx=600.0, fy=600.0, cx=159.5, cy=119.5, width=320, height=240)
    depth = np.full((240, 320), 0.6, dtype=np.float32)
    v, u = np.mgrid[0:240, 0:320]
    depth[(u >= 200) & ((u % 3 != 0) | (v % 3 != 0))] = np.nan
    surface = DepthSurface(depth, intr)
    pixels = np.array([[60.0, 120.0], [100.0, 80.0], [140.0, 160.0], [260.0, 120.0]])
    contacts = np.c_[(pixels - [159.5, 119.5]) / 600.0 * 0.6, np.full(4, 0.6)]
    approaches = np.tile([0.0, 0.0, 1.0], (4, 1))
    params = SuctionModelParams()
    batch = seal_scores(surface, contacts, approaches, CUP_R, params)
    alone = [seal_scores(surface, contacts[i:i + 1], approaches[i:i + 1], CUP_R, params)[0]
             for i in range(4)]
    np.testing.assert_array_equal(batch, alone)
    assert np.all(batch[:3] > 0.99)


def test_suction_frames_are_right_handed_with_z_against_the_approach() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(50, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    f = suction_frames(a)
    np.testing.assert_allclose(f[:, 2], -a, atol=1e-12)
    np.testing.assert_allclose(np.einsum("mij,mkj->mik", f, f), np.tile(np.eye(3), (50, 1, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-12)


def test_depth_surface_seals_like_the_dense_model_on_a_rendered_box() -> None:
    """On an observed depth image (about 1 mm per pixel), a face centre still seals,
    the tilt still costs what the closed form says, and the edge still fails."""
    intr = CameraIntrinsics(fx=600.0, fy=600.0, cx=159.5, cy=119.5, width=320, height=240)
    T = look_at([0.0, 0.0, 0.6], [0.0, 0.0, 0.0])
    scene = Scene(boxes=(Box(center_m=(0.0, 0.0, 0.05), size_m=(0.2, 0.15, 0.1)),))
    depth = render_depth(scene, intr, T)
    surface = DepthSurface(depth, intr)
    T_cam_base = invert_rigid(T)
    contacts_base = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.1], [0.1, 0.0, 0.1]])
    contacts = transform_points(T_cam_base, contacts_base)
    down_cam = transform_points(T_cam_base, np.array([[0, 0, -1.0]])) - T_cam_base[:3, 3]
    th = math.radians(10)
    tilt_cam = (
        transform_points(T_cam_base, np.array([[math.sin(th), 0, -math.cos(th)]]))
        - T_cam_base[:3, 3]
    )
    approaches = np.concatenate([down_cam, tilt_cam, down_cam])
    seal = seal_scores(surface, contacts, approaches, CUP_R, SuctionModelParams())
    assert seal[0] == pytest.approx(1.0, abs=1e-6)
    assert seal[1] == pytest.approx(closed_form_tilt_seal(10.0), abs=0.04)
    assert seal[2] == 0.0


def _plane_depth(intr: CameraIntrinsics, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Depth image of the plane through ``point`` with unit ``normal`` (camera frame)."""
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)],
                    axis=-1)
    return ((normal @ point) / (rays @ normal)).astype(np.float32)


@pytest.mark.parametrize("view_deg", [0.0, 40.0, 55.0])
def test_a_flat_surface_seen_obliquely_seals_on_a_depth_image(view_deg: float) -> None:
    # A plane 0.45 m in front of the camera, its normal view_deg from the viewing ray.
    # Near enough that the seal's window is strided (every other pixel), and seen
    # obliquely, its readings lie 1 / cos(view) further apart down its slope than across
    # it: the ring band must widen with that, or whole arcs of the ring read no sample
    # (at 55 degrees the seal was 0 on a perfect plane).
    intr = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
    th = math.radians(view_deg)
    normal = np.array([0.0, math.sin(th), -math.cos(th)])  # toward the camera
    centre = np.array([0.0, 0.0, 0.45])
    surface = DepthSurface(_plane_depth(intr, normal, centre), intr)
    assert surface.sample_spacing_m(centre[None], 0.0145)[0] > 1.3e-3  # strided
    seal = seal_scores(surface, centre[None], -normal[None], CUP_R, SuctionModelParams())
    assert seal[0] > 0.9


def test_view_stretch_is_one_over_the_view_cosine_on_a_slope_and_one_elsewhere() -> None:
    intr = CameraIntrinsics(fx=600.0, fy=600.0, cx=159.5, cy=119.5, width=320, height=240)
    centre = np.array([[0.0, 0.0, 0.5]])
    for deg, expected in ((0.0, 1.0), (45.0, 1 / math.cos(math.radians(45))),
                          (58.0, 1 / math.cos(math.radians(58))), (70.0, 1.0)):
        th = math.radians(deg)
        surface = DepthSurface(_plane_depth(intr, np.array([0.0, math.sin(th), -math.cos(th)]),
                                            centre[0]), intr)
        assert surface.view_stretch(centre, 0.015)[0] == pytest.approx(expected, rel=0.02), deg
    # A step (an edge), not a slope: the readings around do not lie on one plane.
    step = np.full((240, 320), 0.5, dtype=np.float32)
    step[:, 162:] = 0.45
    assert DepthSurface(step, intr).view_stretch(centre, 0.015)[0] == 1.0
    # A missing reading among them: nothing to measure.
    hole = np.full((240, 320), 0.5, dtype=np.float32)
    hole[110:114, :] = np.nan
    assert DepthSurface(hole, intr).view_stretch(centre, 0.015)[0] == 1.0
    assert SurfaceIndex(flat_face(), spacing_m=0.001).view_stretch(centre, 0.015)[0] == 1.0
