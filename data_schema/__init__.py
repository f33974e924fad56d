"""The croptrail data contract: store layouts and versions, validation, geometry conventions.

Usable on its own by other projects: it imports nothing else of croptrail.
"""

from data_schema.attrs import AttrsModel
from data_schema.camera import Camera
from data_schema.errors import CorruptedChunkError, CroptrailError, GeometryError, StoreError
from data_schema.poses import FusionInfo, KissIcpInfo, PosesAttrs, PosesRecording, PosesStore
from data_schema.predictions import (
    PredictedModel,
    PredictionsAttrs,
    PredictionsRecording,
    PredictionsRootAttrs,
    PredictionsStore,
)
from data_schema.raw import ImuStream, RawAttrs, RawRecording, RawRootAttrs, RawStore, Streams, WheelStream
from data_schema.registration import (
    RegistrationAttrs,
    RegistrationGroup,
    RegistrationRootAttrs,
    RegistrationStore,
    check_matches,
    read_pairs,
    write_shift_encoding,
)
from data_schema.sequences import SequencesRootAttrs, SequencesStore, SpacingAttrs, SpacingGroup
from data_schema.spec import (
    FLAG_NAMES,
    POSE_SOURCES,
    SCHEMA_VERSIONS,
    SPECS,
    STATUS_NAMES,
    UNLABELED,
    ArraySpec,
    StoreSpec,
    spec_for,
)
from data_schema.storage.verify import CorruptChunk, VerifyReport, verify_store
from data_schema.store import Store, StoreWriter, ZArray, create_store, describe, open_store, validation_count

__all__ = [
    "FLAG_NAMES",
    "POSE_SOURCES",
    "SCHEMA_VERSIONS",
    "SPECS",
    "STATUS_NAMES",
    "UNLABELED",
    "ArraySpec",
    "AttrsModel",
    "Camera",
    "CorruptChunk",
    "CorruptedChunkError",
    "CroptrailError",
    "FusionInfo",
    "GeometryError",
    "ImuStream",
    "KissIcpInfo",
    "PosesAttrs",
    "PosesRecording",
    "PosesStore",
    "PredictedModel",
    "PredictionsAttrs",
    "PredictionsRecording",
    "PredictionsRootAttrs",
    "PredictionsStore",
    "RawAttrs",
    "RawRecording",
    "RawRootAttrs",
    "RawStore",
    "RegistrationAttrs",
    "RegistrationGroup",
    "RegistrationRootAttrs",
    "RegistrationStore",
    "SequencesRootAttrs",
    "SequencesStore",
    "SpacingAttrs",
    "SpacingGroup",
    "Store",
    "StoreError",
    "StoreSpec",
    "StoreWriter",
    "Streams",
    "VerifyReport",
    "WheelStream",
    "ZArray",
    "check_matches",
    "create_store",
    "describe",
    "open_store",
    "read_pairs",
    "spec_for",
    "validation_count",
    "verify_store",
    "write_shift_encoding",
]
