"""Latency of the learned policy: per-stage breakdown, points versus time, analytic beside it.

    .venv/bin/python benchmarks/bench_learned.py                      # bundled model
    .venv/bin/python benchmarks/bench_learned.py --model DIR --frames 6 --repeats 5
    .venv/bin/python benchmarks/bench_learned.py --points 512,1024,2048,4096 --json out.json

Frames are 640 x 480 renderings of table-top scenes (``service.geometry.synthetic``)
with sensor noise and dropouts, encoded as 16-bit PNG as a client sends them. Three
measurements on the same frames:

1. Stages: ``Predictor.predict`` of the learned model (and of the analytic policy),
   with the PNG decode timed before it; medians and p99 of every stage.
2. Server: ``POST /v1/predict`` through the real app in-process (``TestClient``: body
   parsing, base64 + PNG decode, predict, response JSON; no socket), p50 and p99; then
   the same requests to a real ``suction-grasp serve`` on 127.0.0.1 (rows "(real)": the
   production uvicorn server in a child process, one keep-alive connection, send to the
   last byte of the answer), which is what a robot controller next to the service sees.
3. Points versus time: the network exported at several input sizes (weights untrained:
   timing only; the graph and its cost do not depend on the weights), whole predict
   and its stages at each size.

Needs torch only for part 3 and when no bundled model exists (it then exports an
untrained network and says so).
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import json
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(REPO_ROOT))

from service.codecs.depth import decode_png_depth  # noqa: E402
from service.geometry.camera import CameraIntrinsics  # noqa: E402
from service.geometry.synthetic import (  # noqa: E402
    Box,
    Cylinder,
    Scene,
    box_and_cylinder_scene,
    look_at,
    render_depth,
)
from service.inference.manifest import load_bundle  # noqa: E402
from service.inference.session import SessionConfig  # noqa: E402
from service.policies.learned import FastPath, LearnedPolicy  # noqa: E402
from service.predictor import Predictor  # noqa: E402
from service.types import PredictParams  # noqa: E402

DEFAULT_MODEL_DIR = REPO_ROOT / "service" / "models" / "default"
WIDTH, HEIGHT = 640, 480


def camera(width: int, height: int) -> CameraIntrinsics:
    """A RealSense-like camera at ``width`` x ``height``: 615 px focal length at 640
    columns, scaled with the width; principal point at the centre."""
    f = 615.0 * width / 640.0
    return CameraIntrinsics(fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2,
                            width=width, height=height)


INTRINSICS = camera(WIDTH, HEIGHT)
#: Camera positions (base frame, metres), all looking at the table centre.
EYES_M = ((0.05, -0.35, 0.60), (0.30, 0.10, 0.70), (-0.20, -0.25, 0.55), (0.0, 0.0, 0.80))
DEPTH_NOISE_M = 0.001
DROPOUT_FRACTION = 0.02
MAX_IMAGE_PIXELS = 4096 * 4096
SEED = 0
STAGES = ("decode", "backproject", "preprocess", "normals", "scene", "sample", "inference",
          "verify", "postprocess", "total", "cpu")
#: Level widths of the points-versus-time networks relative to N (the default config's
#: 2048 -> 512 -> 128 centroids).
LEVEL_FRACTIONS = (0.25, 0.0625)


def scenes() -> list[Scene]:
    """A few table-top scenes: the standard one, and clutter of boxes and cans."""
    clutter = Scene(
        boxes=(Box((-0.12, 0.05, 0.03), (0.10, 0.08, 0.06)), Box((0.08, -0.10, 0.04),
                                                                 (0.06, 0.06, 0.08)),
               Box((0.15, 0.12, 0.025), (0.12, 0.05, 0.05))),
        cylinders=(Cylinder((0.0, 0.08), 0.035, 0.10), Cylinder((-0.05, -0.12), 0.03, 0.07)),
    )
    return [box_and_cylinder_scene(), clutter]


def frames(count: int, rng: np.random.Generator,
           intrinsics: CameraIntrinsics = INTRINSICS) -> list[tuple[bytes, np.ndarray]]:
    """``count`` (PNG bytes of uint16 millimetres, T_base_cam) frames."""
    from PIL import Image

    out = []
    all_scenes = scenes()
    for index in range(count):
        T_base_cam = look_at(np.array(EYES_M[index % len(EYES_M)]), np.zeros(3))
        depth_m = render_depth(all_scenes[index % len(all_scenes)], intrinsics, T_base_cam)
        depth_m = depth_m + rng.normal(0.0, DEPTH_NOISE_M, depth_m.shape)
        depth_m[rng.random(depth_m.shape) < DROPOUT_FRACTION] = 0.0
        depth_mm = np.nan_to_num(depth_m * 1000.0, nan=0.0).clip(0, 65535).astype(np.uint16)
        buffer = io.BytesIO()
        Image.fromarray(depth_mm).save(buffer, format="PNG")
        out.append((buffer.getvalue(), T_base_cam))
    return out


def percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else float("nan")


def time_predictor(predictor: Predictor, policy: str, data: list[tuple[bytes, np.ndarray]],
                   repeats: int, intrinsics: CameraIntrinsics = INTRINSICS
                   ) -> dict[str, list[float]]:
    """Per-stage milliseconds of decode + predict over every frame, ``repeats`` times."""
    stages: dict[str, list[float]] = {}
    params = PredictParams(policy=policy)
    for png, T_base_cam in data:  # warm-up: caches of pixel rays, first-run allocations
        predictor.predict(decode_png_depth(png, max_pixels=MAX_IMAGE_PIXELS) * 1e-3,
                          intrinsics, T_base_cam, params)
    for _ in range(repeats):
        for png, T_base_cam in data:
            cpu_start = time.process_time()
            start = time.perf_counter()
            depth_m = decode_png_depth(png, max_pixels=MAX_IMAGE_PIXELS).astype(np.float32) * 1e-3
            decode_ms = (time.perf_counter() - start) * 1e3
            prediction = predictor.predict(depth_m, intrinsics, T_base_cam, params)
            timings = dict(prediction.timings_ms)
            timings["decode"] = decode_ms
            timings["total"] = timings["total"] + decode_ms
            # CPU seconds of every thread of this process: on a busy machine, closer to
            # what the request costs than the wall clock (which includes waiting).
            timings["cpu"] = (time.process_time() - cpu_start) * 1e3
            timings["num_points"] = prediction.num_points
            for key, value in timings.items():
                stages.setdefault(key, []).append(float(value))
    return stages


def print_stages(title: str, columns: dict[str, dict[str, list[float]]]) -> None:
    print(f"\n{title}")
    names = list(columns)
    print(f"  {'stage (ms)':<14}" + "".join(f"{n + ' p50':>16}{'p99':>8}" for n in names))
    keys = [s for s in STAGES if any(s in c for c in columns.values())]
    keys += sorted({k for c in columns.values() for k in c} - set(keys) - {"num_points"})
    for key in keys:
        row = f"  {key:<14}"
        for name in names:
            values = columns[name].get(key, [])
            row += f"{percentile(values, 50):>16.1f}{percentile(values, 99):>8.1f}" if values \
                else f"{'-':>16}{'-':>8}"
        print(row)


def request_bodies(data: list[tuple[bytes, np.ndarray]], policy: str | None,
                   intrinsics: CameraIntrinsics = INTRINSICS) -> list[bytes]:
    """``POST /v1/predict`` bodies of the frames, as a robot controller sends them."""
    bodies = []
    for png, T_base_cam in data:
        body = {
            "depth": {"encoding": "png", "data": base64.b64encode(png).decode(), "scale": 0.001},
            "intrinsics": {"fx": intrinsics.fx, "fy": intrinsics.fy, "cx": intrinsics.cx,
                           "cy": intrinsics.cy, "width": intrinsics.width,
                           "height": intrinsics.height},
            "camera_to_base": T_base_cam.tolist(),
            "top_k": 10,
        }
        if policy is not None:
            body["policy"] = policy
        bodies.append(json.dumps(body).encode())
    return bodies


def _time_posts(post: Callable[[bytes], tuple[int, str]], bodies: list[bytes], repeats: int
                ) -> tuple[list[float], list[float]]:
    """Wall milliseconds of each ``post(body)`` after one warm-up pass, and the route's own
    ``timings_ms["total"]`` of each answer."""
    for body in bodies:
        post(body)
    walls: list[float] = []
    in_route: list[float] = []
    for _ in range(repeats):
        for body in bodies:
            start = time.perf_counter()
            status, text = post(body)
            walls.append((time.perf_counter() - start) * 1e3)
            if status != 200:
                raise SystemExit(f"server answered {status}: {text}")
            in_route.append(float(json.loads(text)["timings_ms"]["total"]))
    return walls, in_route


def time_server(model_dir: Path, data: list[tuple[bytes, np.ndarray]], repeats: int,
                policy: str | None, intrinsics: CameraIntrinsics = INTRINSICS
                ) -> tuple[list[float], list[float]]:
    """Wall milliseconds of ``POST /v1/predict`` through the app, in-process, and the
    route's own ``timings_ms["total"]`` of each answer (handler entry to response built:
    without the body's JSON parsing and the in-process transport)."""
    from starlette.exceptions import StarletteDeprecationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StarletteDeprecationWarning)
        from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.settings import Settings

    bodies = request_bodies(data, policy, intrinsics)
    with TestClient(create_app(Settings(model_dir=model_dir, log_level="WARNING"))) as client:
        headers = {"content-type": "application/json"}

        def post(body: bytes) -> tuple[int, str]:
            response = client.post("/v1/predict", content=body, headers=headers)
            return response.status_code, response.text

        return _time_posts(post, bodies, repeats)


def time_real_server(model_dir: Path, data: list[tuple[bytes, np.ndarray]], repeats: int,
                     policies: Sequence[str | None], intrinsics: CameraIntrinsics = INTRINSICS
                     ) -> dict[str | None, tuple[list[float], list[float]]]:
    """The same requests to a real ``suction-grasp serve`` of this checkout on 127.0.0.1
    (``benchmarks/load.py``'s ``local_server``: the production uvicorn configuration, in
    a child process), over one keep-alive HTTP connection, one request at a time: send
    to the last byte of the answer, per policy."""
    import httpx

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from load import local_server

    out: dict[str | None, tuple[list[float], list[float]]] = {}
    settings = {"MODEL_DIR": str(model_dir), "LOG_LEVEL": "WARNING"}
    with local_server(settings) as server, httpx.Client(
            base_url=server.url, timeout=60.0, trust_env=False,
            headers={"content-type": "application/json"}) as client:
        for policy in policies:
            def post(body: bytes) -> tuple[int, str]:
                response = client.post("/v1/predict", content=body)
                return response.status_code, response.text

            out[policy] = _time_posts(post, request_bodies(data, policy, intrinsics), repeats)
    return out


def export_network(num_points: int, out_dir: Path, preprocess: dict | None = None) -> Path:
    """An UNTRAINED default-config network at ``num_points`` input points (timing only)."""
    import torch

    from model_export.config import BackboneConfig, SetAbstractionConfig, TrainConfig
    from model_export.export import ExportInputs, export_model
    from model_export.nets.grasp_net import GraspNet
    from service.geometry.preprocess import PreprocessParams

    base = TrainConfig()
    levels = tuple(
        SetAbstractionConfig(num_centroids=max(8, int(num_points * frac)), radii_m=lv.radii_m,
                             num_samples=lv.num_samples, mlp_widths=lv.mlp_widths)
        for lv, frac in zip(base.backbone.levels, LEVEL_FRACTIONS, strict=True)
    )
    backbone = BackboneConfig(**{**base.backbone.model_dump(), "num_points": num_points,
                                 "levels": levels})
    cfg = base.model_copy(update={"backbone": backbone, "name": f"untrained-{num_points}"})
    torch.manual_seed(SEED)
    net = GraspNet.from_config(cfg).eval()
    params = dict(preprocess or PreprocessParams().to_dict())
    params["num_points"] = num_points
    info = ExportInputs(num_points=num_points, preprocess=params, cup_radius_m=0.01,
                        positive_threshold=0.5, training_config=cfg.to_dict(),
                        name=f"untrained-{num_points}", version="timing-only")
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        export_model(net, out_dir, info)
    return out_dir


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=None,
                        help="model bundle (default: the bundled service/models/default)")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--points", default="512,1024,2048,4096",
                        help="input sizes for points-versus-time ('' to skip)")
    parser.add_argument("--threads", type=int, default=2,
                        help="onnxruntime intra-op threads of the stage timings (the "
                        "server run uses the server's own, 2)")
    parser.add_argument("--size", default=f"{WIDTH}x{HEIGHT}",
                        help="image size WxH (the focal length scales with the width)")
    parser.add_argument("--no-server", action="store_true", help="skip both server runs")
    parser.add_argument("--no-real-server", action="store_true",
                        help="skip the real server (suction-grasp serve on 127.0.0.1)")
    parser.add_argument("--plain", action="store_true",
                        help="also time the learned policy without its fast path (Open3D "
                        "normals of every point, plain FPS loop)")
    parser.add_argument("--stride", type=int, default=None,
                        help="also time the learned policy with this pixel stride (a "
                        "departure from the training preprocessing)")
    parser.add_argument("--what-if", default="",
                        help="also time preprocessing parameters the model was not trained "
                        "with, e.g. 'pixel_stride=2,voxel_size_m=0.008,outlier_method=none' "
                        "(for choosing a dataset's parameters; answers are not valid)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(SEED)
    width, height = (int(v) for v in args.size.lower().split("x"))
    intrinsics = camera(width, height)
    data = frames(args.frames, rng, intrinsics)
    report: dict[str, object] = {"frames": args.frames, "repeats": args.repeats,
                                 "image": f"{width}x{height}", "cpus": os.cpu_count(),
                                 "threads": args.threads}
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = args.model or DEFAULT_MODEL_DIR
        if not (model_dir / "manifest.json").is_file():
            print(f"no model bundle at {model_dir}: exporting an UNTRAINED default network "
                  "(timing only)")
            model_dir = export_network(2048, Path(tmp) / "untrained-2048")
        bundle = load_bundle(model_dir, SessionConfig(intra_op_threads=args.threads))
        learned = LearnedPolicy(bundle)
        from service.policies.analytic import AnalyticPolicy

        predictor = Predictor({"learned": learned, "analytic": AnalyticPolicy()}, "learned")
        print(f"model {bundle.manifest.name} {bundle.manifest.version} "
              f"({bundle.manifest.num_points} points), {args.frames} frames x {args.repeats}, "
              f"{width}x{height}, onnxruntime threads {args.threads}")
        columns = {"learned": time_predictor(predictor, "learned", data, args.repeats,
                                             intrinsics),
                   "analytic": time_predictor(predictor, "analytic", data, args.repeats,
                                              intrinsics)}
        if args.stride is not None:
            strided = LearnedPolicy(bundle, FastPath(pixel_stride=args.stride))
            columns[f"stride{args.stride}"] = time_predictor(
                Predictor({"learned": strided}, "learned"), "learned", data, args.repeats,
                intrinsics)
        if args.what_if:
            # Timing of preprocessing a model has NOT been trained with: for choosing the
            # parameters of the next dataset, never for serving.
            changes = dict(item.split("=", 1) for item in args.what_if.split(","))
            typed = {k: type(getattr(learned.preprocess_params, k))(v) for k, v in changes.items()}
            what_if = LearnedPolicy(bundle)
            what_if.preprocess_params = replace(what_if.preprocess_params, **typed)
            columns["what-if"] = time_predictor(Predictor({"learned": what_if}, "learned"),
                                                "learned", data, args.repeats, intrinsics)
            report["what_if"] = typed
        if args.plain:
            plain = LearnedPolicy(bundle, FastPath(lazy_normals=False, bucket_fps=False))
            columns["plain"] = time_predictor(Predictor({"learned": plain}, "learned"),
                                              "learned", data, args.repeats, intrinsics)
        print_stages("stages, decode + Predictor.predict (ms); 'plain' = learned without the "
                     "fast path", columns)
        report["stages"] = {name: {k: {"p50": percentile(v, 50), "p99": percentile(v, 99)}
                                   for k, v in col.items()} for name, col in columns.items()}

        if not args.no_server:
            rows = (("learned", None), ("analytic", "analytic"))
            measured: dict[str, tuple[list[float], list[float]]] = {
                name: time_server(model_dir, data, args.repeats, policy, intrinsics)
                for name, policy in rows}
            if not args.no_real_server:
                real = time_real_server(model_dir, data, args.repeats,
                                        [policy for _, policy in rows], intrinsics)
                measured.update({f"{name} (real)": real[policy] for name, policy in rows})
            server: dict[str, dict[str, float]] = {
                name: {"p50": percentile(walls, 50), "p99": percentile(walls, 99),
                       "route_p50": percentile(in_route, 50),
                       "route_p99": percentile(in_route, 99)}
                for name, (walls, in_route) in measured.items()}
            print("\nserver, POST /v1/predict, decode to response (ms): in-process "
                  "(TestClient, no socket) and '(real)': suction-grasp serve on 127.0.0.1, "
                  "one keep-alive connection, send to last byte; 'route' = the answer's "
                  "timings_ms.total (handler entry to response built)")
            for name, figures in server.items():
                print(f"  {name:<17} p50 {figures['p50']:7.1f}   p99 {figures['p99']:7.1f}"
                      f"   route p50 {figures['route_p50']:7.1f}   p99 {figures['route_p99']:7.1f}")
            report["server"] = server

        sizes = [int(p) for p in args.points.split(",") if p.strip()]
        if sizes:
            print("\npoints versus time (untrained networks, timing only; ms, p50)")
            print(f"  {'N':>6}{'sample':>9}{'normals':>9}{'inference':>11}{'total':>9}"
                  f"{'cpu':>9}{'inference ms/kpt':>18}")
            rows = []
            for num_points in sizes:
                net_dir = export_network(num_points, Path(tmp) / f"n{num_points}",
                                         bundle.manifest.preprocess)
                policy = LearnedPolicy(load_bundle(net_dir, SessionConfig(
                    intra_op_threads=args.threads)))
                stages = time_predictor(Predictor({"learned": policy}, "learned"), "learned",
                                        data, args.repeats, intrinsics)
                row = {k: percentile(stages[k], 50)
                       for k in ("sample", "normals", "inference", "total", "cpu")}
                row["num_points"] = num_points
                rows.append(row)
                print(f"  {num_points:>6}{row['sample']:>9.1f}{row['normals']:>9.1f}"
                      f"{row['inference']:>11.1f}{row['total']:>9.1f}{row['cpu']:>9.1f}"
                      f"{row['inference'] / num_points * 1e3:>18.2f}")
            report["points_vs_time"] = rows
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
