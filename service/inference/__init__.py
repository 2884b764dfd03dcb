"""Loading and running exported grasp models with onnxruntime (no torch).

``manifest`` describes a model bundle (``model.onnx`` + ``manifest.json``) and verifies
it on load; ``session`` wraps the onnxruntime session that runs it.
"""
