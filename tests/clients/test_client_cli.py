"""The ``suction-grasp`` command line, table output, overlay drawing and plugins."""

from __future__ import annotations

import json
import textwrap

import httpx
import numpy as np
import pytest
from _client_fakes import FakeGraspServer, error_json, grasp_json, predict_json
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from clients import _core, cli, overlay
from clients.depth_io import read_depth
from clients.table import format_grasp_table
from clients.types import PredictResult
from service.schemas import Intrinsics, PredictResponse

HEIGHT, WIDTH = 24, 32
K_TEXT = "50 0 15.5\n0 50 11.5\n0 0 1\n"


@pytest.fixture
def scene(tmp_path):
    """A 16-bit depth PNG of a tilted plane and its 3x3 K text file."""
    rows = np.arange(HEIGHT, dtype=np.float64)[:, None]
    depth_mm = np.broadcast_to(600 + 5 * rows, (HEIGHT, WIDTH)).astype(np.uint16).copy()
    depth_mm[:2, :3] = 0  # some pixels without a reading
    depth_path = tmp_path / "depth.png"
    Image.fromarray(depth_mm).save(depth_path)
    k_path = tmp_path / "K.txt"
    k_path.write_text(K_TEXT)
    return depth_path, k_path, depth_mm


def _run(argv, handler, capsys):
    code = cli.main([str(a) for a in argv], transport=httpx.MockTransport(handler))
    out, err = capsys.readouterr()
    return code, out, err


def test_predict_prints_an_aligned_table_of_ranked_grasps(scene, capsys):
    depth_path, k_path, _ = scene
    server = FakeGraspServer()
    code, out, err = _run(["predict", depth_path, "--intrinsics", k_path, "--top-k", "3",
                           "--policy", "analytic", "--url", "http://svc"], server, capsys)
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].split()[:2] == ["rank", "score"] and "position [m, camera]" in lines[0]
    assert set(lines[1].replace(" ", "")) == {"-"}
    rows = lines[2:5]
    assert [r.split()[0] for r in rows] == ["0", "1", "2"]
    # Columns line up: every row has the same length up to its last column start.
    assert len({r.index(r.split()[2]) for r in rows}) == 1
    assert "3 grasps in the camera frame" in lines[5]
    body = server.bodies[0]
    assert body.top_k == 3 and body.policy == "analytic" and body.depth.encoding == "png"
    assert body.intrinsics.width == WIDTH and body.intrinsics.fx == 50.0


def test_predict_json_prints_the_response(scene, capsys):
    depth_path, k_path, _ = scene
    code, out, _ = _run(["predict", depth_path, "--intrinsics", k_path, "--json"],
                        FakeGraspServer(), capsys)
    assert code == 0
    parsed = json.loads(out)
    assert parsed["frame"] == "camera" and len(parsed["grasps"]) == 10


def test_extrinsics_file_is_sent_and_the_answer_is_in_the_base_frame(scene, tmp_path, capsys):
    depth_path, k_path, _ = scene
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 1.0]
    t_path = tmp_path / "T.txt"
    np.savetxt(t_path, T)
    server = FakeGraspServer()
    code, out, _ = _run(["predict", depth_path, "--intrinsics", k_path, "--extrinsics", t_path],
                        server, capsys)
    assert code == 0 and "position [m, base]" in out
    assert server.bodies[0].camera_to_base == T.tolist()


def test_overlay_png_is_written_with_markers_at_the_grasp_pixels(scene, tmp_path, capsys):
    depth_path, k_path, depth_mm = scene
    out_path = tmp_path / "overlay.png"
    server = FakeGraspServer()
    code, out, err = _run(["predict", depth_path, "--intrinsics", k_path, "--top-k", "2",
                           "--overlay", out_path, "--json"], server, capsys)
    assert code == 0 and "overlay written" in err
    drawn = np.asarray(Image.open(out_path).convert("RGB")).astype(int)
    plain = overlay.colorize_depth(overlay.depth_to_metres(depth_mm)).astype(int)
    assert drawn.shape == (HEIGHT, WIDTH, 3)
    # The best grasp's marker is at its pixel, in the score colour (green for ~1).
    u, v = json.loads(out)["grasps"][0]["pixel"]
    assert np.abs(drawn[int(v), int(u)] - plain[int(v), int(u)]).sum() > 60
    assert drawn[int(v), int(u)][1] > drawn[int(v), int(u)][0]
    # Far from every marker the depth image is untouched.
    assert np.array_equal(drawn[-1, -1], plain[-1, -1])


def test_api_error_exits_1_with_the_message_on_stderr(scene, capsys):
    depth_path, k_path, _ = scene

    def handler(request):
        return httpx.Response(422, json=error_json("invalid_field", "intrinsics.fx: must be > 0",
                                                   "rid-7"))

    code, out, err = _run(["predict", depth_path, "--intrinsics", k_path], handler, capsys)
    assert code == 1 and out == ""
    assert "422" in err and "intrinsics.fx" in err and "rid-7" in err


def test_unreachable_service_exits_1(scene, capsys):
    depth_path, k_path, _ = scene

    def handler(request):
        raise httpx.ConnectError("connection refused")

    code, _, err = _run(["predict", depth_path, "--intrinsics", k_path, "--retries", "0"],
                        handler, capsys)
    assert code == 1 and "cannot reach" in err


def test_usage_errors_exit_2(scene, capsys):
    depth_path, _, _ = scene
    code, _, err = _run(["predict", depth_path], FakeGraspServer(), capsys)
    assert code == 2 and "--intrinsics" in err
    code, _, _ = _run(["no-such-command"], FakeGraspServer(), capsys)
    assert code == 2


def test_unreadable_inputs_exit_2(scene, tmp_path, capsys):
    depth_path, k_path, _ = scene
    rgb = tmp_path / "colour.png"
    Image.new("RGB", (WIDTH, HEIGHT)).save(rgb)
    code, _, err = _run(["predict", rgb, "--intrinsics", k_path], FakeGraspServer(), capsys)
    assert code == 2 and "not 16-bit" in err
    code, _, err = _run(["predict", tmp_path / "missing.png", "--intrinsics", k_path],
                        FakeGraspServer(), capsys)
    assert code == 2 and "missing.png" in err


def test_health_command_reports_liveness_and_readiness(capsys):
    code, out, _ = _run(["health", "--url", "http://svc"], FakeGraspServer(), capsys)
    assert code == 0 and "ok" in out and "ready" in out


def test_plugins_register_subcommands_through_the_entry_point_group(tmp_path, monkeypatch,
                                                                     capsys):
    (tmp_path / "grasp_plugin_demo.py").write_text(textwrap.dedent("""
        def register(subparsers):
            parser = subparsers.add_parser("hello", help="say hello")
            parser.add_argument("--name", default="world")
            parser.set_defaults(func=lambda args: print(f"hello {args.name}") or 0)

        def broken(subparsers):
            raise RuntimeError("needs the service extra")
    """))
    dist = tmp_path / "grasp_plugin_demo-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: grasp-plugin-demo\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        f"[{cli.COMMAND_GROUP}]\nhello = grasp_plugin_demo:register\n"
        "broken = grasp_plugin_demo:broken\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    code, out, err = _run(["hello", "--name", "robot"], FakeGraspServer(), capsys)
    assert code == 0 and out.strip() == "hello robot"
    assert "broken" in err and "not loaded" in err


# --------------------------------------------------------------------------- table and overlay


def _result(grasps, frame="camera") -> PredictResult:
    return PredictResult(PredictResponse.model_validate(predict_json(grasps, frame=frame,
                                                                     warnings=["few points"])))


def test_table_says_no_grasps_and_shows_warnings():
    text = format_grasp_table(_result([]))
    assert text.splitlines()[0] == "no grasps" and "warning: few points" in text


def _changed_columns(approach, score=0.1):
    k = Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=31.5, width=64, height=64)
    depth = np.full((64, 64), 500, np.uint16)
    result = _result([grasp_json(0, score, [0.0, 0.0, 0.5], [31.5, 31.5], approach)])
    drawn = np.asarray(overlay.render_overlay(depth, result, k)).astype(int)
    plain = overlay.colorize_depth(overlay.depth_to_metres(depth)).astype(int)
    changed = np.abs(drawn - plain).sum(axis=2) > 0
    return np.nonzero(changed[31:33].any(axis=0))[0], drawn


def test_overlay_arrow_points_along_the_projected_approach():
    # Contact at the image centre; the cup arrives travelling +x, so it comes from the left:
    # the tail 5 cm back along the approach projects about 7.6 px left of the contact.
    sideways, drawn = _changed_columns(np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0))
    head_on, _ = _changed_columns(np.array([0.0, 0.0, 1.0]))
    assert head_on.min() >= 31 - overlay.MIN_MARKER_RADIUS_PX - 1  # marker only
    assert sideways.min() <= 25 and sideways.min() < head_on.min() - 2
    r, g, _ = drawn[32, 32]
    assert r > 150 and g < 120  # a low score is drawn red


def test_overlay_brings_base_frame_grasps_back_into_the_camera():
    k = Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=31.5, width=64, height=64)
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # base = camera rotated 90 deg about z
    T[:3, 3] = [1.0, 2.0, 0.0]
    approach_cam = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    p_base = T[:3, :3] @ [0.0, 0.0, 0.5] + T[:3, 3]
    result = _result([grasp_json(0, 0.9, p_base, [31.5, 31.5], T[:3, :3] @ approach_cam)],
                     frame="base")
    depth = np.full((64, 64), 500, np.uint16)
    in_base = np.asarray(overlay.render_overlay(depth, result, k, T))
    in_camera = np.asarray(overlay.render_overlay(
        depth, _result([grasp_json(0, 0.9, [0, 0, 0.5], [31.5, 31.5], approach_cam)]), k))
    np.testing.assert_array_equal(in_base, in_camera)


def test_colorize_depth_marks_missing_readings_black():
    depth_m = np.linspace(0.4, 1.0, 100, dtype=np.float32).reshape(10, 10)
    depth_m[0, 0] = np.nan
    rgb = overlay.colorize_depth(depth_m)
    assert rgb[0, 0].tolist() == [0, 0, 0]
    assert rgb[1, 0].sum() > rgb[9, 9].sum()  # near is lighter than far


def test_read_depth_reads_16_bit_png_and_npy_and_float_tiff(tmp_path, scene):
    depth_path, _, depth_mm = scene
    np.testing.assert_array_equal(read_depth(depth_path), depth_mm)
    npy = tmp_path / "d.npy"
    np.save(npy, depth_mm.astype(np.float32) / 1000)
    assert read_depth(npy).dtype == np.float32
    tiff = tmp_path / "d.tiff"
    Image.fromarray(depth_mm.astype(np.float32) / 1000).save(tiff)
    np.testing.assert_allclose(read_depth(tiff), depth_mm / 1000, rtol=1e-6)


def test_table_prints_tiny_negative_components_without_a_minus_sign():
    text = format_grasp_table(_result([grasp_json(0, 0.5, [-1e-9, 0.25, 1.0], (1, 2),
                                                  (-0.0, 0.0, -1.0))]))
    row = text.splitlines()[2]
    assert "+0.000 +0.250 +1.000" in row and "+0.000 +0.000 -1.000" in row


@settings(max_examples=50, deadline=None)
@given(u=st.floats(0, 639), v=st.floats(0, 479), z=st.floats(0.1, 5.0),
       skew=st.floats(-2.0, 2.0))
def test_overlay_projection_inverts_the_api_back_projection(u, v, z, skew):
    k = Intrinsics(fx=610.0, fy=605.0, cx=320.0, cy=240.0, skew=skew, width=640, height=480)
    y = (v - k.cy) / k.fy * z
    x = (u - k.cx - k.skew * (v - k.cy) / k.fy) / k.fx * z
    np.testing.assert_allclose(overlay.project_points(np.array([[x, y, z]]), k)[0], [u, v],
                               atol=1e-6)


def test_float_depth_files_are_sent_as_metres_unless_scaled(scene, tmp_path, capsys):
    _, k_path, depth_mm = scene
    npy = tmp_path / "depth_m.npy"
    np.save(npy, depth_mm.astype(np.float32) / 1000)
    server = FakeGraspServer()
    assert _run(["predict", npy, "--intrinsics", k_path], server, capsys)[0] == 0
    assert _run(["predict", npy, "--intrinsics", k_path, "--scale", "10"], server, capsys)[0] == 0
    sent = [_core.decode_depth(body.depth) for body in server.bodies]
    assert server.bodies[0].depth.encoding == "npy" and sent[0].dtype == np.float32
    np.testing.assert_allclose(sent[0], depth_mm / 1000, rtol=1e-6)
    np.testing.assert_allclose(sent[1], depth_mm / 100, rtol=1e-6)
