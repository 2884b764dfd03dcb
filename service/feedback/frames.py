"""Recorded depth frames: compressed files in the data directory, never database rows.

``FrameStore`` writes one ``.npz`` (deflated NumPy arrays, no pickles) per frame under
``<data_dir>/frames/<YYYY-MM-DD>/<request id>.npz`` holding ``depth_m`` (H, W)
float32 metres with NaN for no reading, the (H, W) bool ``mask`` when the request had
one, ``K`` (3, 3) and ``T_base_cam`` (4, 4) float64. The files together stay under a
byte cap: after each write the oldest files are deleted until they fit.

``FrameHold`` is the short memory of ``record_frames = failures``: each answered frame
is held for ``hold_s`` seconds (and within a byte budget, oldest dropped first) so that
a failure reported in that time can still save it.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import threading
import time
import zipfile
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

FRAMES_SUBDIR = "frames"
FRAME_SUFFIX = ".npz"
#: zlib level of frame files: level 1 is several times faster than 6 on float depth
#: for a few per cent more bytes, and it runs beside inference on the same cores.
FRAME_COMPRESS_LEVEL = 1


@dataclass(frozen=True)
class Frame:
    """One depth frame as the predictor saw it."""

    depth_m: np.ndarray  # (H, W) float32 metres, NaN = no reading
    mask: np.ndarray | None  # (H, W) bool, True = may be grasped
    K: np.ndarray  # (3, 3) float64
    T_base_cam: np.ndarray  # (4, 4) float64

    @property
    def nbytes(self) -> int:
        return int(self.depth_m.nbytes + (0 if self.mask is None else self.mask.nbytes))


def encode_frame(frame: Frame) -> bytes:
    """The ``.npz`` bytes of a frame."""
    arrays = {"depth_m": np.asarray(frame.depth_m, np.float32), "K": frame.K,
              "T_base_cam": frame.T_base_cam}
    if frame.mask is not None:
        arrays["mask"] = np.asarray(frame.mask, bool)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=FRAME_COMPRESS_LEVEL) as archive:
        for name, array in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(array), allow_pickle=False)
            archive.writestr(f"{name}.npy", member.getvalue())
    return buffer.getvalue()


def read_frame(path: Path) -> Frame:
    """A frame file back into arrays."""
    with np.load(path, allow_pickle=False) as npz:
        return Frame(
            depth_m=npz["depth_m"], mask=npz["mask"] if "mask" in npz.files else None,
            K=npz["K"], T_base_cam=npz["T_base_cam"],
        )


class FrameStore:
    """Frame files under ``root`` with at most ``max_bytes`` in all, oldest evicted first."""

    def __init__(self, root: Path, max_bytes: int) -> None:
        self.root = Path(root)
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._files: deque[tuple[Path, int]] = deque()  # oldest first
        self.total_bytes = 0
        self.evicted = 0
        self.root.mkdir(parents=True, exist_ok=True)
        self._scan()
        with self._lock:
            self._evict()  # a lowered cap applies from the start

    def _scan(self) -> None:
        found = []
        for path in self.root.rglob(f"*{FRAME_SUFFIX}"):
            try:
                stat = path.stat()
            except OSError:
                continue
            found.append((stat.st_mtime, path, stat.st_size))
        for tmp in self.root.rglob("*.tmp"):  # a write interrupted by a crash
            tmp.unlink(missing_ok=True)
        found.sort()
        self._files = deque((path, size) for _, path, size in found)
        self.total_bytes = sum(size for _, _, size in found)

    def relative_name(self, request_id: str, when: datetime) -> str:
        """Where the frame of ``request_id`` answered at ``when`` goes, below ``root``."""
        return f"{when.astimezone(UTC):%Y-%m-%d}/{request_id}{FRAME_SUFFIX}"

    def path_of(self, relative: str) -> Path:
        return self.root / relative

    def write(self, relative: str, frame: Frame) -> bool:
        """Write a frame (atomically) and evict old ones; False when it cannot fit."""
        data = encode_frame(frame)
        if len(data) > self.max_bytes:
            logger.warning("frame %s (%d bytes) is larger than the cap; not kept", relative,
                           len(data))
            return False
        path = self.path_of(relative)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        tmp.replace(path)
        with self._lock:
            self._files.append((path, len(data)))
            self.total_bytes += len(data)
            self._evict()
        return True

    def _evict(self) -> None:
        while self.total_bytes > self.max_bytes and self._files:
            path, size = self._files.popleft()
            path.unlink(missing_ok=True)
            self.total_bytes -= size
            self.evicted += 1
            logger.info("evicted recorded frame %s (frames over %d bytes)", path.name,
                        self.max_bytes)
            with contextlib.suppress(OSError):  # only once the day's folder is empty
                path.parent.rmdir()

    def exists(self, relative: str | None) -> bool:
        return relative is not None and self.path_of(relative).is_file()


class FrameHold:
    """Frames kept in memory for ``hold_s`` seconds, at most ``max_bytes`` in all."""

    def __init__(self, hold_s: float, max_bytes: int,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.hold_s = hold_s
        self.max_bytes = max_bytes
        self._clock = clock
        self._lock = threading.Lock()
        self._frames: OrderedDict[str, tuple[float, datetime, Frame]] = OrderedDict()
        self.total_bytes = 0

    def __len__(self) -> int:
        return len(self._frames)

    def put(self, request_id: str, answered_at: datetime, frame: Frame) -> None:
        if frame.nbytes > self.max_bytes:
            return
        with self._lock:
            self._expire()
            self._frames[request_id] = (self._clock(), answered_at, frame)
            self.total_bytes += frame.nbytes
            while self.total_bytes > self.max_bytes and self._frames:
                self._drop_oldest()

    def pop(self, request_id: str) -> tuple[datetime, Frame] | None:
        """The held frame of ``request_id`` (removed), or None when gone or never held."""
        with self._lock:
            self._expire()
            entry = self._frames.pop(request_id, None)
            if entry is None:
                return None
            self.total_bytes -= entry[2].nbytes
            return entry[1], entry[2]

    def _drop_oldest(self) -> None:
        _, (_, _, frame) = self._frames.popitem(last=False)
        self.total_bytes -= frame.nbytes

    def _expire(self) -> None:
        limit = self._clock() - self.hold_s
        while self._frames and next(iter(self._frames.values()))[0] < limit:
            self._drop_oldest()
