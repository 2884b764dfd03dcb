"""Load benchmark of ``POST /v1/predict``: throughput and latency at several concurrencies.

Closed-loop clients (each sends its next request when the previous answer is in) at
each concurrency level for a fixed time, against a running server or a local one it
starts on 127.0.0.1:

    .venv/bin/python benchmarks/load.py --url http://127.0.0.1:8000 --concurrency 1,2,4,8
    .venv/bin/python benchmarks/load.py --local --concurrency 1,2,4,8,16 --duration 20
    .venv/bin/python benchmarks/load.py --local --setting MAX_INFLIGHT=1 --burst 32

Throughput counts successful (200) answers per second; p50 / p90 / p99 are latencies
of those answers. 503s (the server shedding load, with ``Retry-After``) are counted
apart: they are the designed answer to saturation, not failures, and a client that
gets one waits its ``Retry-After`` as the SDK does (``--no-backoff``: resend at once).
Any other 5xx or a transport error is a failure and makes the exit status 1.
``--local`` starts ``python -m service.cli serve`` of this checkout and also reports
the server's peak resident memory.

The request is a rendered scene (a box and a can on a table, 640 x 480 uint16 PNG with
1.5 mm of sensor noise by default) built with the client SDK, serialised once and sent
as-is.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO

import httpx
import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(REPO_ROOT))

from clients._core import build_headers, build_predict_request, serialize_request  # noqa: E402

PREDICT_PATH = "/v1/predict"
READY_PATH = "/readyz"
LOOPBACK = "127.0.0.1"
ENV_PREFIX = "SUCTION_GRASP_"
#: Default image size: a RealSense D4xx depth stream.
DEFAULT_WIDTH, DEFAULT_HEIGHT = 640, 480
#: Horizontal field of view of the rendered camera, degrees (RealSense D435 depth).
CAMERA_HFOV_DEG = 87.0
#: Camera pose of the rendered scene: 60 cm above the table, looking down at it.
CAMERA_EYE_M = (0.0, -0.25, 0.60)
#: Depth noise of the rendered image, standard deviation in millimetres (a D435 at 60 cm).
DEFAULT_NOISE_MM = 1.5
MM_PER_M = 1000.0
DEFAULT_CONCURRENCY = (1, 2, 4, 8)
DEFAULT_DURATION_S = 15.0
DEFAULT_WARMUP_REQUESTS = 3
#: Client-side timeout of one request, seconds: well past the server's own deadline.
DEFAULT_REQUEST_TIMEOUT_S = 60.0
SERVER_READY_TIMEOUT_S = 120.0
SERVER_STOP_TIMEOUT_S = 45.0
READY_POLL_S = 0.2
LOG_TAIL_CHARS = 4000
MS_PER_S = 1000.0
HTTP_OK = 200
HTTP_UNAVAILABLE = 503
HTTP_SERVER_ERROR = 500
HTTP_CLIENT_ERROR = 400

# --------------------------------------------------------------------------- request


def make_payload(
    width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, *, policy: str | None = None,
    top_k: int = 10, noise_mm: float = DEFAULT_NOISE_MM, seed: int = 0,
) -> bytes:
    """JSON body of a predict request for a rendered table scene, ``width`` x ``height``.

    The depth is uint16 millimetres (what RGB-D cameras deliver), PNG-encoded; the
    camera looks down at the table from ``CAMERA_EYE_M`` (base frame, metres).
    ``noise_mm`` is the standard deviation of Gaussian depth noise, drawn from a
    generator seeded with ``seed``: without it the PNG of a rendered scene compresses
    far better than a sensor's, and the benchmark would under-state the decode cost.
    """
    from service.geometry.camera import CameraIntrinsics
    from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth

    focal_px = (width / 2) / math.tan(math.radians(CAMERA_HFOV_DEG) / 2)
    intrinsics = CameraIntrinsics(
        fx=focal_px, fy=focal_px, cx=(width - 1) / 2, cy=(height - 1) / 2,
        width=width, height=height,
    )
    T_base_cam = look_at(np.array(CAMERA_EYE_M), np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), intrinsics, T_base_cam)
    rng = np.random.default_rng(seed)
    noisy_mm = depth_m * MM_PER_M + rng.normal(0.0, noise_mm, size=depth_m.shape)
    depth_mm = np.where(np.isfinite(depth_m), np.round(noisy_mm), 0).astype(np.uint16)
    request = build_predict_request(
        depth_mm,
        {"fx": intrinsics.fx, "fy": intrinsics.fy, "cx": intrinsics.cx, "cy": intrinsics.cy,
         "width": width, "height": height},
        T_base_cam,
        top_k=top_k,
        policy=policy,  # type: ignore[arg-type]
    )
    return serialize_request(request)


# --------------------------------------------------------------------------- results


def percentile(sorted_values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile ``q`` in [0, 100] of ascending values (NaN when empty)."""
    if not sorted_values:
        return math.nan
    rank = max(1, math.ceil(q / 100 * len(sorted_values)))
    return float(sorted_values[min(rank, len(sorted_values)) - 1])


@dataclass
class LevelResult:
    """What one concurrency level (or one burst) produced."""

    concurrency: int
    duration_s: float
    latencies_ok_ms: list[float] = field(default_factory=list)
    unavailable: int = 0  # 503 answers
    unavailable_without_retry_after: int = 0  # 503s missing a valid Retry-After
    unavailable_codes: dict[str, int] = field(default_factory=dict)  # error.code of the 503s
    client_errors: dict[int, int] = field(default_factory=dict)  # other 4xx by status
    server_errors: dict[int, int] = field(default_factory=dict)  # 5xx other than 503
    transport_errors: dict[str, int] = field(default_factory=dict)  # by exception type
    server_rss_mib: float | None = None
    server_peak_rss_mib: float | None = None

    @property
    def ok(self) -> int:
        return len(self.latencies_ok_ms)

    @property
    def requests(self) -> int:
        return (self.ok + self.unavailable + sum(self.client_errors.values())
                + sum(self.server_errors.values()) + sum(self.transport_errors.values()))

    @property
    def throughput_rps(self) -> float:
        return self.ok / self.duration_s if self.duration_s > 0 else 0.0

    @property
    def unavailable_share(self) -> float:
        return self.unavailable / self.requests if self.requests else 0.0

    def latency_ms(self, q: float) -> float:
        return percentile(sorted(self.latencies_ok_ms), q)

    @property
    def failures(self) -> int:
        """Answers that must never happen: 5xx other than 503, transport errors."""
        return sum(self.server_errors.values()) + sum(self.transport_errors.values())

    def summary(self) -> dict[str, object]:
        record = asdict(self)
        del record["latencies_ok_ms"]
        record.update(
            requests=self.requests, ok=self.ok, throughput_rps=round(self.throughput_rps, 3),
            p50_ms=round(self.latency_ms(50), 1), p90_ms=round(self.latency_ms(90), 1),
            p99_ms=round(self.latency_ms(99), 1),
            unavailable_share=round(self.unavailable_share, 4),
        )
        return record


def _valid_retry_after(value: str | None) -> bool:
    if value is None:
        return False
    try:
        return float(value) >= 0
    except ValueError:
        return False  # an HTTP date is legal but this service sends seconds


def _record(result: LevelResult, response: httpx.Response, elapsed_s: float) -> None:
    status = response.status_code
    if status == HTTP_OK:
        result.latencies_ok_ms.append(elapsed_s * MS_PER_S)
    elif status == HTTP_UNAVAILABLE:
        result.unavailable += 1
        if not _valid_retry_after(response.headers.get("retry-after")):
            result.unavailable_without_retry_after += 1
        try:
            code = str(response.json()["error"]["code"])
        except (ValueError, KeyError, TypeError):
            code = "<no error body>"
        result.unavailable_codes[code] = result.unavailable_codes.get(code, 0) + 1
    elif status >= HTTP_SERVER_ERROR:
        result.server_errors[status] = result.server_errors.get(status, 0) + 1
    elif status >= HTTP_CLIENT_ERROR:
        result.client_errors[status] = result.client_errors.get(status, 0) + 1


# --------------------------------------------------------------------------- load


async def _send(
    client: httpx.AsyncClient, body: bytes, headers: Mapping[str, str], result: LevelResult
) -> float | None:
    """POST once and record the answer; returns the Retry-After of a 503, seconds."""
    start = time.perf_counter()
    try:
        response = await client.post(PREDICT_PATH, content=body, headers=headers)
    except httpx.HTTPError as exc:
        name = type(exc).__name__
        result.transport_errors[name] = result.transport_errors.get(name, 0) + 1
        return None
    _record(result, response, time.perf_counter() - start)
    retry_after = response.headers.get("retry-after")
    if response.status_code == HTTP_UNAVAILABLE and _valid_retry_after(retry_after):
        return float(retry_after)
    return None


def _client(url: str, concurrency: int, timeout_s: float) -> httpx.AsyncClient:
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    return httpx.AsyncClient(base_url=url, limits=limits, timeout=timeout_s, trust_env=False)


async def _run_level(
    url: str, body: bytes, concurrency: int, duration_s: float, headers: Mapping[str, str],
    timeout_s: float, max_requests: int | None, honour_retry_after: bool,
) -> LevelResult:
    result = LevelResult(concurrency=concurrency, duration_s=0.0)
    budget = [max_requests if max_requests is not None else math.inf]

    async def worker(client: httpx.AsyncClient, deadline: float) -> None:
        while time.perf_counter() < deadline and budget[0] > 0:
            budget[0] -= 1
            retry_after_s = await _send(client, body, headers, result)
            if honour_retry_after and retry_after_s:
                # As the SDK does: back off, but never past the level's end.
                await asyncio.sleep(max(0.0, min(retry_after_s, deadline - time.perf_counter())))

    async with _client(url, concurrency, timeout_s) as client:
        start = time.perf_counter()
        deadline = start + duration_s
        await asyncio.gather(*(worker(client, deadline) for _ in range(concurrency)))
        result.duration_s = time.perf_counter() - start
    return result


def run_level(
    url: str, body: bytes, concurrency: int, duration_s: float, *,
    headers: Mapping[str, str] | None = None, timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S,
    max_requests: int | None = None, honour_retry_after: bool = True,
) -> LevelResult:
    """``concurrency`` closed-loop clients POSTing ``body`` for ``duration_s`` seconds.

    No request starts after the deadline or once ``max_requests`` were sent; requests in
    flight at the deadline are waited for and counted. With ``honour_retry_after`` a
    client that got a 503 waits its ``Retry-After`` first, as the SDK's retry policy
    does; without, it hammers (the worst case the server must survive).
    """
    headers = {"Content-Type": "application/json", **(headers or {})}
    return asyncio.run(
        _run_level(url, body, concurrency, duration_s, headers, timeout_s, max_requests,
                   honour_retry_after)
    )


async def _run_burst(
    url: str, body: bytes, size: int, headers: Mapping[str, str], timeout_s: float
) -> LevelResult:
    result = LevelResult(concurrency=size, duration_s=0.0)
    async with _client(url, size, timeout_s) as client:
        start = time.perf_counter()
        await asyncio.gather(*(_send(client, body, headers, result) for _ in range(size)))
        result.duration_s = time.perf_counter() - start
    return result


def run_burst(
    url: str, body: bytes, size: int, *, headers: Mapping[str, str] | None = None,
    timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S,
) -> LevelResult:
    """``size`` requests sent at the same moment, one per connection."""
    headers = {"Content-Type": "application/json", **(headers or {})}
    return asyncio.run(_run_burst(url, body, size, headers, timeout_s))


# --------------------------------------------------------------------------- local server


def rss_mib(pid: int) -> tuple[float | None, float | None]:
    """(current, peak) resident set size of process ``pid`` in MiB, Linux only."""
    try:
        text = Path(f"/proc/{pid}/status").read_text(encoding="ascii")
    except OSError:
        return None, None
    values = {}
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            values[key] = int(rest.split()[0]) / 1024  # kB -> MiB
    return values.get("VmRSS"), values.get("VmHWM")


@dataclass
class LocalServer:
    url: str
    process: subprocess.Popen[bytes]
    log: IO[bytes]  # the server's stdout and stderr

    @property
    def pid(self) -> int:
        return self.process.pid

    def log_tail(self, limit: int = LOG_TAIL_CHARS) -> str:
        """The last ``limit`` characters the server wrote."""
        self.log.flush()
        self.log.seek(0)
        return self.log.read().decode(errors="replace")[-limit:]


def wait_ready(url: str, process: subprocess.Popen[bytes] | None = None,
               timeout_s: float = SERVER_READY_TIMEOUT_S, log: IO[bytes] | None = None) -> None:
    """Poll ``/readyz`` until it answers 200; raise if ``process`` exits or time runs out."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    with httpx.Client(base_url=url, timeout=2.0, trust_env=False) as client:
        while time.monotonic() < deadline:
            if process is not None and process.poll() is not None:
                tail = ""
                if log is not None:
                    log.seek(0)
                    tail = log.read().decode(errors="replace")[-LOG_TAIL_CHARS:]
                raise RuntimeError(f"server exited with {process.returncode}:\n{tail}")
            try:
                response = client.get(READY_PATH)
                if response.status_code == HTTP_OK:
                    return
                last = f"{response.status_code} {response.text[:200]}"
            except httpx.HTTPError as exc:
                last = repr(exc)
            time.sleep(READY_POLL_S)
    raise TimeoutError(f"{url}{READY_PATH} not ready after {timeout_s:.0f} s: {last}")


def _free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((LOOPBACK, 0))
        return int(probe.getsockname()[1])


@contextlib.contextmanager
def local_server(
    settings: Mapping[str, str] | None = None, *,
    ready_timeout_s: float = SERVER_READY_TIMEOUT_S,
) -> Iterator[LocalServer]:
    """This checkout's server, ``python -m service.cli serve``, on 127.0.0.1.

    The production entry point (its uvicorn configuration, JSON logs, graceful
    shutdown), in a child process. ``settings`` are SUCTION_GRASP_* variables (with or
    without the prefix) on top of the environment's; host and port are chosen here.
    On exit the server gets SIGTERM (uvicorn drains in-flight requests) and is killed
    only if it hangs.
    """
    env = dict(os.environ)
    for name, value in (settings or {}).items():
        key = name if name.startswith(ENV_PREFIX) else ENV_PREFIX + name.upper()
        env[key] = str(value)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    # A file, not a pipe, for the server's output: nobody reads it while the load runs,
    # and a full pipe would block the server's logging, and so the server.
    with tempfile.TemporaryFile() as log:
        # The port is free now; should another process take it before the server binds,
        # the server exits and wait_ready says so.
        port = _free_loopback_port()
        process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--host", LOOPBACK,
             "--port", str(port)],
            env=env, cwd=REPO_ROOT, stdout=log, stderr=subprocess.STDOUT,
        )
        server = LocalServer(url=f"http://{LOOPBACK}:{port}", process=process, log=log)
        try:
            wait_ready(server.url, process, ready_timeout_s, log)
            yield server
        finally:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=SERVER_STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


# --------------------------------------------------------------------------- CLI


def _format_table(results: Sequence[LevelResult]) -> str:
    header = (f"{'clients':>7} {'requests':>8} {'ok/s':>7} {'p50 ms':>8} {'p90 ms':>8} "
              f"{'p99 ms':>8} {'503 %':>6} {'5xx':>4} {'errors':>6} {'RSS MiB':>8}")
    lines = [header, "-" * len(header)]
    for r in results:
        rss = f"{r.server_peak_rss_mib:8.0f}" if r.server_peak_rss_mib is not None else f"{'-':>8}"
        lines.append(
            f"{r.concurrency:>7} {r.requests:>8} {r.throughput_rps:>7.2f} {r.latency_ms(50):>8.1f} "
            f"{r.latency_ms(90):>8.1f} {r.latency_ms(99):>8.1f} {100 * r.unavailable_share:>6.1f} "
            f"{sum(r.server_errors.values()):>4} {sum(r.transport_errors.values()):>6} {rss}"
        )
    return "\n".join(lines)


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Throughput and latency of POST /v1/predict at several concurrencies."
    )
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--url", help="base URL of a running server")
    target.add_argument("--local", action="store_true",
                        help="start this checkout's server on 127.0.0.1 for the run")
    parser.add_argument("--concurrency", default=",".join(map(str, DEFAULT_CONCURRENCY)),
                        help="comma-separated client counts (default %(default)s)")
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                        help="seconds per level (default %(default)s)")
    parser.add_argument("--max-requests", type=int, default=None,
                        help="stop a level after this many requests")
    parser.add_argument("--no-backoff", action="store_true",
                        help="resend at once after a 503 instead of waiting its Retry-After")
    parser.add_argument("--burst", type=int, default=0,
                        help="after the levels, send this many requests at once")
    parser.add_argument("--warmup", type=int, default=DEFAULT_WARMUP_REQUESTS,
                        help="sequential requests before measuring (default %(default)s)")
    parser.add_argument("--width", type=int, default=DEFAULT_WIDTH)
    parser.add_argument("--height", type=int, default=DEFAULT_HEIGHT)
    parser.add_argument("--noise-mm", type=float, default=DEFAULT_NOISE_MM,
                        help="depth noise, standard deviation in mm (default %(default)s)")
    parser.add_argument("--policy", choices=("learned", "analytic"), default=None,
                        help="policy to request (default: the server's)")
    parser.add_argument("--api-key", default=os.environ.get("SUCTION_GRASP_BENCH_API_KEY"),
                        help="API key (default: $SUCTION_GRASP_BENCH_API_KEY)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_REQUEST_TIMEOUT_S,
                        help="client timeout per request, seconds")
    parser.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                        help="with --local: a server setting, e.g. MAX_INFLIGHT=2 (repeatable)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    args.levels = [int(c) for c in args.concurrency.split(",") if c.strip()]
    if not args.levels or min(args.levels) < 1:
        parser.error("--concurrency needs positive integers")
    if args.url and args.setting:
        parser.error("--setting only applies with --local")
    return args


def _benchmark(
    url: str, body: bytes, args: argparse.Namespace, pid: int | None
) -> list[LevelResult]:
    headers = build_headers(api_key=args.api_key)
    warmup = run_level(url, body, 1, math.inf, headers=headers, timeout_s=args.timeout,
                       max_requests=args.warmup) if args.warmup else None
    if warmup is not None and warmup.ok < warmup.requests:
        print(f"warning: warm-up answers were not all 200: {warmup.summary()}", file=sys.stderr)
    results = []
    runs = [("level", c) for c in args.levels] + ([("burst", args.burst)] if args.burst else [])
    for kind, n in runs:
        if kind == "level":
            result = run_level(url, body, n, args.duration, headers=headers,
                               timeout_s=args.timeout, max_requests=args.max_requests,
                               honour_retry_after=not args.no_backoff)
        else:
            result = run_burst(url, body, n, headers=headers, timeout_s=args.timeout)
        if pid is not None:
            result.server_rss_mib, result.server_peak_rss_mib = rss_mib(pid)
        results.append(result)
        print(f"  {kind} {n}: {result.ok} ok, {result.unavailable} x 503, "
              f"{result.failures} failures", file=sys.stderr)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    body = make_payload(args.width, args.height, policy=args.policy, noise_mm=args.noise_mm)
    print(f"request: {args.width}x{args.height} uint16 PNG depth, {len(body) / 1024:.0f} KiB "
          f"JSON; {args.duration:g} s per level", file=sys.stderr)
    if args.local:
        settings = dict(item.split("=", 1) for item in args.setting)
        with local_server(settings) as server:
            print(f"local server {server.url} (pid {server.pid})", file=sys.stderr)
            results = _benchmark(server.url, body, args, server.pid)
    else:
        results = _benchmark(args.url.rstrip("/"), body, args, None)
    print(_format_table(results))
    if args.json is not None:
        args.json.write_text(json.dumps([r.summary() for r in results], indent=2) + "\n")
    return 1 if any(r.failures for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
