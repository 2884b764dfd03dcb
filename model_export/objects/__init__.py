"""Objects for synthetic scenes: procedural families (2-30 cm) and real meshes."""

from model_export.objects.asset import ObjectAsset
from model_export.objects.catalog import ObjectCatalog

__all__ = ["ObjectAsset", "ObjectCatalog"]
