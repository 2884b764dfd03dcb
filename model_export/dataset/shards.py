"""Shard files: byte-reproducible ``.npz`` archives of ``SceneRecord``s.

A shard is a zip of ``.npy`` members readable with ``np.load`` (no pickles): member
``"<j>/<field>"`` holds field ``<field>`` of the shard's j-th scene, and member
``"meta"`` a UTF-8 JSON document (uint8 array) with, per scene, its ``scene_id``,
``object_ids`` and generation details. Members are written in a fixed order, deflated,
with a fixed timestamp, so the same records give the same bytes (``np.savez_compressed``
stamps the current time into the zip, which would break "same seed, same bytes").
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np

from model_export.dataset.record import (
    IMAGE_FIELDS,
    OPTIONAL_POINT_FIELDS,
    POINT_FIELDS,
    SceneRecord,
)

#: Zip timestamp of every member (the zip format's epoch).
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
_COMPRESSION_LEVEL = 6
_FIELDS = (*IMAGE_FIELDS, *POINT_FIELDS)


def _member(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=_ZIP_EPOCH)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = 0o644 << 16
    return info


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def write_shard(path: Path, records: list[SceneRecord]) -> Path:
    """Write ``records`` to ``path`` (atomically: a temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    meta = {
        "scenes": [
            {"scene_id": r.scene_id, "object_ids": list(r.object_ids), "meta": r.meta}
            for r in records
        ]
    }
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=_COMPRESSION_LEVEL) as zf:
        meta_bytes = np.frombuffer(json.dumps(meta, sort_keys=True).encode("utf-8"), np.uint8)
        zf.writestr(_member("meta.npy"), _npy_bytes(meta_bytes))
        for j, record in enumerate(records):
            record.validate()
            arrays = record.array_fields()
            for name in (*_FIELDS, *OPTIONAL_POINT_FIELDS):
                if name in arrays:
                    zf.writestr(_member(f"{j:04d}/{name}.npy"), _npy_bytes(arrays[name]))
    tmp.replace(path)
    return path


def optional_arrays(npz, j: int) -> dict[str, np.ndarray]:
    """The optional per-point fields (``OPTIONAL_POINT_FIELDS``) scene ``j`` of an open
    shard holds."""
    return {name: npz[f"{j:04d}/{name}"] for name in OPTIONAL_POINT_FIELDS
            if f"{j:04d}/{name}" in npz.files}


def read_shard_meta(path: Path) -> list[dict]:
    """The per-scene metadata of a shard, without loading its arrays."""
    with np.load(path, allow_pickle=False) as npz:
        return json.loads(npz["meta"].tobytes().decode("utf-8"))["scenes"]


def read_shard(path: Path) -> list[SceneRecord]:
    """All records of one shard."""
    records = []
    with np.load(path, allow_pickle=False) as npz:
        scenes = json.loads(npz["meta"].tobytes().decode("utf-8"))["scenes"]
        for j, scene in enumerate(scenes):
            arrays = {name: npz[f"{j:04d}/{name}"] for name in _FIELDS}
            arrays.update(optional_arrays(npz, j))
            records.append(
                SceneRecord(
                    **arrays,
                    object_ids=list(scene["object_ids"]),
                    scene_id=scene["scene_id"],
                    meta=scene["meta"],
                )
            )
    return records
