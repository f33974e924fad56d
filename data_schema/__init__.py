"""The croptrail data contract: store layouts and versions, validation, geometry conventions.

Usable on its own by other projects: it imports nothing else of croptrail.
"""

from data_schema.errors import CroptrailError, GeometryError, StoreError
from data_schema.spec import SCHEMA_VERSIONS, SPECS, UNLABELED, ArraySpec, StoreSpec, spec_for
from data_schema.store import Store, StoreWriter, create_store, describe, open_store

__all__ = [
    "SCHEMA_VERSIONS",
    "SPECS",
    "UNLABELED",
    "ArraySpec",
    "CroptrailError",
    "GeometryError",
    "Store",
    "StoreError",
    "StoreSpec",
    "StoreWriter",
    "create_store",
    "describe",
    "open_store",
    "spec_for",
]
