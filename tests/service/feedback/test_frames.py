"""Frame files (cap, oldest-first eviction, round trip) and the in-memory frame hold."""

from __future__ import annotations

import os
from datetime import UTC, datetime

import numpy as np

from service.feedback.frames import Frame, FrameHold, FrameStore, encode_frame, read_frame

WHEN = datetime(2026, 3, 1, tzinfo=UTC)


def frame(seed: int, shape=(48, 64), with_mask: bool = False) -> Frame:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.4, 0.9, shape).astype(np.float32)
    depth[0, :5] = np.nan
    mask = rng.random(shape) > 0.5 if with_mask else None
    return Frame(depth_m=depth, mask=mask, K=np.eye(3) * 2.0, T_base_cam=np.eye(4))


def test_a_frame_file_reads_back_exactly(tmp_path):
    store = FrameStore(tmp_path, max_bytes=10**7)
    original = frame(0, with_mask=True)
    name = store.relative_name("req-1", WHEN)
    assert name == "2026-03-01/req-1.npz"
    assert store.write(name, original)
    back = read_frame(store.path_of(name))
    np.testing.assert_array_equal(back.depth_m, original.depth_m)  # NaN compares equal
    np.testing.assert_array_equal(back.mask, original.mask)
    np.testing.assert_array_equal(back.K, original.K)
    assert store.exists(name) and not store.exists("2026-03-01/other.npz")


def test_frames_are_compressed(tmp_path):
    flat = Frame(depth_m=np.full((480, 640), 0.75, np.float32), mask=None, K=np.eye(3),
                 T_base_cam=np.eye(4))
    assert len(encode_frame(flat)) < flat.depth_m.nbytes / 20


def test_the_oldest_frames_are_evicted_to_stay_under_the_cap(tmp_path):
    size = len(encode_frame(frame(0)))
    store = FrameStore(tmp_path, max_bytes=int(size * 3.5))
    names = [store.relative_name(f"r{i}", WHEN) for i in range(6)]
    for i, name in enumerate(names):
        assert store.write(name, frame(i))
    assert [store.exists(n) for n in names] == [False, False, False, True, True, True]
    assert store.total_bytes <= store.max_bytes
    assert store.evicted == 3


def test_a_restarted_store_counts_the_files_already_there(tmp_path):
    size = len(encode_frame(frame(0)))
    first = FrameStore(tmp_path, max_bytes=size * 10)
    for i in range(3):
        first.write(first.relative_name(f"r{i}", WHEN), frame(i))
        path = first.path_of(first.relative_name(f"r{i}", WHEN))
        os.utime(path, (1_000 + i, 1_000 + i))  # r0 oldest
    (tmp_path / "2026-03-01" / "broken.npz.tmp").write_bytes(b"half a frame")
    on_disk = sum(p.stat().st_size for p in (tmp_path / "2026-03-01").glob("*.npz"))
    assert FrameStore(tmp_path, max_bytes=size * 10).total_bytes == on_disk
    second = FrameStore(tmp_path, max_bytes=int(size * 2.5))  # lower cap: r0 goes now
    assert not second.exists("2026-03-01/r0.npz") and second.exists("2026-03-01/r1.npz")
    second.write(second.relative_name("r3", WHEN), frame(3))
    assert not second.exists("2026-03-01/r0.npz") and not second.exists("2026-03-01/r1.npz")
    assert second.exists("2026-03-01/r3.npz")
    assert not (tmp_path / "2026-03-01" / "broken.npz.tmp").exists()


def test_a_frame_larger_than_the_cap_is_not_kept(tmp_path):
    store = FrameStore(tmp_path, max_bytes=100)
    assert not store.write("2026-03-01/big.npz", frame(0))
    assert store.total_bytes == 0


def test_held_frames_expire_and_respect_the_memory_budget():
    now = [0.0]
    one = frame(0)
    hold = FrameHold(hold_s=10.0, max_bytes=one.nbytes * 2, clock=lambda: now[0])
    hold.put("a", WHEN, one)
    hold.put("b", WHEN, frame(1))
    hold.put("c", WHEN, frame(2))  # over budget: "a" goes
    assert hold.pop("a") is None
    assert hold.pop("b") is not None
    assert hold.pop("b") is None  # taken once
    now[0] = 11.0
    assert hold.pop("c") is None  # expired
    assert hold.total_bytes == 0 and len(hold) == 0
