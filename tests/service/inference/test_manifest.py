"""Bundle loading: the sha256 and the graph's I/O must match the manifest."""

from __future__ import annotations

import json
import logging
import shutil

import pytest

from service.inference.manifest import (
    MANIFEST_FILE,
    MODEL_FILE,
    IntegrityError,
    Manifest,
    ManifestError,
    SignatureMismatchError,
    canonical_json_sha256,
    load_bundle,
    read_manifest,
)
from service.inference.session import SessionConfig

SMALL_POINTS = 256


@pytest.fixture
def bundle_copy(bundle_dir, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(bundle_dir, target)
    return target


def _edit_manifest(directory, edit):
    path = directory / MANIFEST_FILE
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_load_bundle_verifies_and_warms_up(bundle_dir):
    bundle = load_bundle(bundle_dir, SessionConfig(intra_op_threads=1))
    assert bundle.manifest.num_points == SMALL_POINTS
    assert [s.name for s in bundle.session.inputs] == ["points", "normals"]
    assert bundle.session.config.intra_op_threads == 1


def test_manifest_round_trips_through_json(bundle_dir):
    manifest = read_manifest(bundle_dir)
    again = Manifest.from_json(manifest.to_json())
    assert again == manifest
    assert again.training_config_sha256 == canonical_json_sha256(manifest.training_config)


def test_tampered_model_is_refused(bundle_copy):
    model = bundle_copy / MODEL_FILE
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0x01
    model.write_bytes(bytes(data))
    with pytest.raises(IntegrityError, match="sha256") as info:
        load_bundle(bundle_copy)
    assert "modified or replaced" in str(info.value)


def test_wrong_input_names_are_refused(bundle_copy):
    def rename(data):
        data["inputs"][0]["name"] = "xyz"

    _edit_manifest(bundle_copy, rename)
    with pytest.raises(SignatureMismatchError, match="input names"):
        load_bundle(bundle_copy)


def test_wrong_output_shape_is_refused(bundle_copy):
    def reshape(data):
        data["outputs"][0]["shape"] = [1, SMALL_POINTS * 2]

    _edit_manifest(bundle_copy, reshape)
    with pytest.raises(SignatureMismatchError, match="point_scores' shape"):
        load_bundle(bundle_copy)


def test_missing_manifest_is_refused(bundle_copy):
    (bundle_copy / MANIFEST_FILE).unlink()
    with pytest.raises(ManifestError, match="cannot read"):
        load_bundle(bundle_copy)


def test_manifest_with_unknown_field_is_refused(bundle_copy):
    _edit_manifest(bundle_copy, lambda data: data.update(surprise=1))
    with pytest.raises(ManifestError, match="schema"):
        load_bundle(bundle_copy)


def test_loading_logs_the_model_identity(bundle_dir, caplog):
    with caplog.at_level(logging.INFO, logger="service.inference.manifest"):
        bundle = load_bundle(bundle_dir)
    assert bundle.manifest.sha256[:12] in caplog.text


def test_manifest_may_not_point_outside_its_bundle(bundle_copy):
    _edit_manifest(bundle_copy, lambda data: data.update(file="../elsewhere/model.onnx"))
    with pytest.raises(ManifestError, match="schema"):
        load_bundle(bundle_copy)
