"""The onnxruntime session that runs a grasp network.

One session per loaded model, created once at start-up and shared by every request.
onnxruntime's ``run`` is thread-safe, so concurrent requests may call it; intra-op
threads are bounded by the server's settings so that a single inference does not
oversubscribe the CPU that preprocessing and other requests share.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import onnxruntime as ort
from threadpoolctl import threadpool_limits

logger = logging.getLogger(__name__)

#: Default intra-op threads: the two cores this service is sized for.
DEFAULT_INTRA_OP_THREADS = 2
#: Warm-up inferences run at load, so the first request does not pay allocation costs.
DEFAULT_WARMUP_RUNS = 2
#: Extent of the warm-up cloud, metres: a plausible table-top scene size.
_WARMUP_EXTENT_M = 0.3
_WARMUP_SEED = 0

#: onnxruntime's element type names → numpy dtype names.
_ORT_TO_NUMPY = {
    "tensor(float)": "float32",
    "tensor(double)": "float64",
    "tensor(float16)": "float16",
    "tensor(int64)": "int64",
    "tensor(int32)": "int32",
    "tensor(bool)": "bool",
    "tensor(uint8)": "uint8",
}


_blas_limited = False


def limit_blas_threads() -> None:
    """Run numpy's BLAS on one thread in this process (once; later calls are no-ops).

    The products a request makes are small (a few thousand rows by a few columns):
    BLAS worker threads save nothing on them, and they spin after each product on the
    cores onnxruntime's intra-op threads and the other requests need (on 2 cores this
    doubled the CPU time of a request).
    """
    global _blas_limited
    if not _blas_limited:
        threadpool_limits(limits=1, user_api="blas")
        _blas_limited = True


class TensorSignature(NamedTuple):
    """Name, numpy dtype name and shape of a graph input or output."""

    name: str
    dtype: str
    shape: tuple[int | str, ...]


class NetOutput(NamedTuple):
    """The network's answer for one cloud of N points (batch dimension removed)."""

    point_scores: np.ndarray  # (N,) float32 in [0, 1]
    sample_indices: np.ndarray  # (M,) int64 into the N input points
    sample_scores: np.ndarray  # (M,) float32 in [0, 1]


@dataclass(frozen=True)
class SessionConfig:
    """How onnxruntime runs: thread counts and warm-up.

    ``allow_spinning`` keeps idle intra-op threads busy-waiting for a short while after
    each run; it trims latency when inferences come back to back but burns CPU that
    the request's own preprocessing could use, so it is off by default.
    """

    intra_op_threads: int = DEFAULT_INTRA_OP_THREADS
    inter_op_threads: int = 1
    warmup_runs: int = DEFAULT_WARMUP_RUNS
    allow_spinning: bool = False

    def session_options(self) -> ort.SessionOptions:
        options = ort.SessionOptions()
        options.intra_op_num_threads = self.intra_op_threads
        options.inter_op_num_threads = self.inter_op_threads
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        spin = "1" if self.allow_spinning else "0"
        options.add_session_config_entry("session.intra_op.allow_spinning", spin)
        options.add_session_config_entry("session.inter_op.allow_spinning", spin)
        options.log_severity_level = 3  # warnings about unused initialisers are noise
        return options


def _signature(node: ort.NodeArg) -> TensorSignature:
    dtype = _ORT_TO_NUMPY.get(node.type, node.type)
    shape = tuple(dim if isinstance(dim, int) else str(dim) for dim in node.shape)
    return TensorSignature(node.name, dtype, shape)


class GraspSession:
    """A CPU onnxruntime session for a network ``(points, normals) -> NetOutput``.

    ``model`` is the serialised ONNX model (bytes) or a path to it. The graph must take
    two float32 inputs of shape (1, N, 3), points then normals (a network trained with
    object context takes a third, ``context`` (1, N, C)), and return point scores
    (1, N), sample indices (1, M) int64 and sample scores (1, M); ``load_bundle`` checks
    that against the manifest before a session is used.
    """

    def __init__(self, model: bytes | str, config: SessionConfig | None = None) -> None:
        self.config = config or SessionConfig()
        self._session = ort.InferenceSession(
            model, sess_options=self.config.session_options(),
            providers=["CPUExecutionProvider"],
        )
        self.inputs = tuple(_signature(n) for n in self._session.get_inputs())
        self.outputs = tuple(_signature(n) for n in self._session.get_outputs())
        self._input_names = [s.name for s in self.inputs]
        self._output_names = [s.name for s in self.outputs]

    @property
    def context_channels(self) -> int | None:
        """Channels of the graph's third input (object context), or None without one."""
        if len(self.inputs) < 3:
            return None
        last = self.inputs[2].shape[-1]
        return int(last) if isinstance(last, int) else None

    def run(self, points_m: np.ndarray, normals: np.ndarray,
            context: np.ndarray | None = None) -> NetOutput:
        """Score one cloud.

        ``points_m`` (N, 3) float32 metres in the frame the model was trained in (the
        base frame), in farthest-point order; ``normals`` (N, 3) float32 unit vectors,
        same frame; ``context`` (N, C) float32, required by (and only given to) a graph
        with a third input. Returns the network's outputs without the batch dimension.
        """
        feeds = {
            self._input_names[0]: np.ascontiguousarray(points_m, dtype=np.float32)[None],
            self._input_names[1]: np.ascontiguousarray(normals, dtype=np.float32)[None],
        }
        if len(self._input_names) > 2:
            if context is None:
                raise ValueError(f"this graph takes a {self._input_names[2]!r} input")
            feeds[self._input_names[2]] = np.ascontiguousarray(context, np.float32)[None]
        elif context is not None:
            raise ValueError("this graph takes no context input")
        point_scores, sample_indices, sample_scores = self._session.run(self._output_names, feeds)
        return NetOutput(point_scores[0], sample_indices[0].astype(np.int64, copy=False),
                         sample_scores[0])

    def warm_up(self, num_points: int) -> float:
        """Run ``config.warmup_runs`` inferences on a synthetic cloud; returns the last one's ms."""
        rng = np.random.default_rng(_WARMUP_SEED)
        points_m = rng.uniform(-_WARMUP_EXTENT_M, _WARMUP_EXTENT_M, (num_points, 3))
        normals = rng.normal(size=(num_points, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        elapsed_ms = 0.0
        for _ in range(self.config.warmup_runs):
            start = time.perf_counter()
            context = (None if self.context_channels is None
                       else np.zeros((num_points, self.context_channels), np.float32))
            self.run(points_m.astype(np.float32), normals.astype(np.float32), context)
            elapsed_ms = (time.perf_counter() - start) * 1e3
        return elapsed_ms
