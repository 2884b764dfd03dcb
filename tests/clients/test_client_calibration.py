"""Intrinsics from CameraInfo / RealSense / K files, extrinsics from text, JSON and YAML."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from clients import extrinsics, intrinsics

SUCTION_DEMO = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "depth"
                / "arc_robot_vision" / "suction_demo")
K_FLAT = [615.0, 0.5, 320.5, 0.0, 616.0, 240.25, 0.0, 0.0, 1.0]


def _check(k, *, skew=0.5, width=640, height=480):
    assert (k.fx, k.fy, k.cx, k.cy, k.skew) == (615.0, 616.0, 320.5, 240.25, skew)
    assert (k.width, k.height) == (width, height)


def test_camera_info_dict_with_ros1_field_names():
    _check(intrinsics.from_camera_info({"K": K_FLAT, "D": [0, 0, 0, 0, 0], "width": 640,
                                        "height": 480, "distortion_model": "plumb_bob"}))


def test_camera_info_dict_with_ros2_field_names():
    _check(intrinsics.from_camera_info({"k": K_FLAT, "d": [], "width": 640, "height": 480}))


def test_camera_info_message_object_is_read_by_attribute():
    _check(intrinsics.from_camera_info(SimpleNamespace(k=K_FLAT, width=640, height=480)))


def test_camera_info_yaml_text_in_the_message_layout():
    text = yaml.safe_dump({"header": {"frame_id": "cam"}, "height": 480, "width": 640,
                           "K": K_FLAT})
    _check(intrinsics.from_camera_info(text))


def test_calibration_parser_yaml_file(tmp_path):
    path = tmp_path / "camera.yaml"
    path.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: depth\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n"
        f"  data: [{', '.join(str(v) for v in K_FLAT)}]\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, 0, 0, 0, 0]\n")
    _check(intrinsics.from_camera_info(path))
    _check(intrinsics.from_camera_info(str(path)))
    _check(intrinsics.load_intrinsics(path))


def test_camera_info_without_size_is_refused():
    with pytest.raises(ValueError, match="width"):
        intrinsics.from_camera_info({"K": K_FLAT})


def test_realsense_intrinsics_duck_type():
    rs = SimpleNamespace(fx=615.0, fy=616.0, ppx=320.5, ppy=240.25, width=640, height=480,
                         model="brown_conrady", coeffs=[0.0] * 5)
    _check(intrinsics.from_realsense(rs), skew=0.0)


def test_object_without_realsense_attributes_is_refused():
    with pytest.raises(TypeError, match="ppx"):
        intrinsics.from_realsense(SimpleNamespace(fx=1.0, fy=1.0))


def test_matrix_with_wrong_fixed_entries_is_refused():
    bad = np.array(K_FLAT).reshape(3, 3)
    bad[2, 2] = 2.0
    with pytest.raises(ValueError, match="form"):
        intrinsics.from_matrix(bad, 640, 480)
    with pytest.raises(ValueError, match="3x3"):
        intrinsics.from_matrix(np.eye(4), 640, 480)


def test_text_k_file_needs_the_image_size(tmp_path):
    path = tmp_path / "K.txt"
    np.savetxt(path, np.array(K_FLAT).reshape(3, 3), delimiter="\t")
    _check(intrinsics.from_text_file(path, 640, 480))
    _check(intrinsics.load_intrinsics(path, 640, 480))
    with pytest.raises(ValueError, match="width and height"):
        intrinsics.load_intrinsics(path)


def test_wire_layout_json_file_and_size_mismatch(tmp_path):
    path = tmp_path / "intrinsics.json"
    path.write_text(json.dumps({"fx": 615.0, "fy": 616.0, "cx": 320.5, "cy": 240.25,
                                "skew": 0.5, "width": 640, "height": 480}))
    _check(intrinsics.load_intrinsics(path, 640, 480))
    with pytest.raises(ValueError, match="640x480"):
        intrinsics.load_intrinsics(path, 1280, 720)


@pytest.mark.realdata
def test_the_suction_demo_k_file_of_the_shared_data():
    path = SUCTION_DEMO / "test-camera-intrinsics.txt"
    if not path.exists():
        pytest.skip(f"shared data not found at {path}")
    k = intrinsics.load_intrinsics(path, 640, 480)
    assert k.fx == pytest.approx(616.521545) and k.cy == pytest.approx(231.087402)
    assert k.skew == 0.0


# --------------------------------------------------------------------------- extrinsics


def _rigid() -> np.ndarray:
    angle = np.deg2rad(30.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    T[:3, 3] = [0.4, -0.1, 0.8]
    return T


def test_extrinsics_from_a_4x4_text_file(tmp_path):
    path = tmp_path / "T.txt"
    np.savetxt(path, _rigid())
    np.testing.assert_allclose(extrinsics.load_extrinsics(path), _rigid())


def test_extrinsics_from_json_nested_list_and_keyed_mapping(tmp_path):
    plain = tmp_path / "T.json"
    plain.write_text(json.dumps(_rigid().tolist()))
    np.testing.assert_allclose(extrinsics.load_extrinsics(plain), _rigid())
    keyed = tmp_path / "calib.json"
    keyed.write_text(json.dumps({"camera_to_base": _rigid().reshape(-1).tolist()}))
    np.testing.assert_allclose(extrinsics.load_extrinsics(keyed), _rigid())


def test_extrinsics_from_yaml_translation_and_quaternion(tmp_path):
    half = np.deg2rad(30.0) / 2
    path = tmp_path / "handeye.yaml"
    path.write_text(yaml.safe_dump({
        "translation": {"x": 0.4, "y": -0.1, "z": 0.8},
        "rotation": {"x": 0.0, "y": 0.0, "z": float(np.sin(half)), "w": float(np.cos(half))},
    }))
    np.testing.assert_allclose(extrinsics.load_extrinsics(path), _rigid(), atol=1e-12)


def test_extrinsics_of_the_wrong_shape_are_refused(tmp_path):
    path = tmp_path / "T.txt"
    np.savetxt(path, np.eye(3))
    with pytest.raises(ValueError, match="4x4"):
        extrinsics.load_extrinsics(path)
    with pytest.raises(ValueError, match="finite"):
        extrinsics.as_matrix(np.full((4, 4), np.inf))
