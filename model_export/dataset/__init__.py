"""Labelled scene datasets: records, shards, loader, dataset card, object splits.

The network code uses ``SceneRecord`` and ``ShardDataset(root, split)``; the schema is
in docs/DATASET.md.
"""

from model_export.dataset.loader import ShardDataset
from model_export.dataset.record import SUPPORT_INSTANCE, SceneRecord

__all__ = ["SUPPORT_INSTANCE", "SceneRecord", "ShardDataset"]
