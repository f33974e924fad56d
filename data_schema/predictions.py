"""Typed access to ``predictions.zarr``: per recording the label map and confidence a trained model gave every frame.

``croptrail predict`` writes the root attributes as a :class:`PredictionsRootAttrs` (the model's identity, a
:class:`PredictedModel`) and each recording's group attributes as a :class:`PredictionsAttrs`; readers open the
store with :meth:`PredictionsStore.open`. ``confidence`` is the max softmax probability quantised to uint8
(:func:`encode_confidence`, :func:`decode_confidence`: probability = stored / 255).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.attrs import AttrReader, extra_attrs, put
from data_schema.errors import StoreError
from data_schema.spec import CONFIDENCE_SCALE, WRITER_STAGE
from data_schema.store import Store, StoreWriter, ZArray, read
from data_schema.views import GroupView, StoreView

_STAGE = WRITER_STAGE["predictions"]


def encode_confidence(probability: NDArray[np.floating[Any]]) -> NDArray[np.uint8]:
    """Probabilities in [0, 1] -> uint8 ``round(p * 255)`` (half to even; values outside [0, 1] are clipped)."""
    p = np.clip(np.asarray(probability, dtype=np.float64), 0.0, 1.0)
    out: NDArray[np.uint8] = np.rint(p * CONFIDENCE_SCALE).astype(np.uint8)
    return out


def decode_confidence(stored: NDArray[np.uint8]) -> NDArray[np.float32]:
    """uint8 -> float32 probability (stored / 255; the quantisation error is at most 1/510)."""
    out: NDArray[np.float32] = np.asarray(stored).astype(np.float32) / np.float32(CONFIDENCE_SCALE)
    return out


@dataclass(frozen=True)
class PredictedModel:
    """The trained model that made a predictions store: its name (``st-atte``, ...), the experiment and preset it
    was trained as, its folder, the checkpoint file and the first 16 hex digits of its SHA-256, the network input
    size (width, height) and the mode (``streaming``: every frame in time order, state carried)."""

    name: str
    folder: str
    checkpoint: str
    checkpoint_sha256: str
    size: list[int]
    experiment: str | None = None
    preset: str | None = None
    mode: str = "streaming"
    extra: dict[str, Any] = field(default_factory=dict)

    _KNOWN = ("name", "experiment", "preset", "folder", "checkpoint", "checkpoint_sha256", "size", "mode")

    def to_attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name}
        put(out, "experiment", self.experiment)
        put(out, "preset", self.preset)
        out["folder"] = self.folder
        out["checkpoint"] = self.checkpoint
        out["checkpoint_sha256"] = self.checkpoint_sha256
        out["size"] = [int(self.size[0]), int(self.size[1])]
        out["mode"] = self.mode
        return {**out, **self.extra}

    @classmethod
    def from_mapping(cls, value: Mapping[str, Any], where: str) -> PredictedModel:
        r = AttrReader(value, f"{where} (root attribute 'model')", _STAGE)
        name, folder, checkpoint = r.string("name"), r.string("folder"), r.string("checkpoint")
        sha, size, mode = r.string("checkpoint_sha256"), r.integers("size", length=2), r.string("mode")
        assert name is not None and folder is not None and checkpoint is not None
        assert sha is not None and size is not None and mode is not None
        return cls(
            name=name,
            folder=folder,
            checkpoint=checkpoint,
            checkpoint_sha256=sha,
            size=size,
            experiment=r.string("experiment", required=False),
            preset=r.string("preset", required=False),
            mode=mode,
            extra=extra_attrs(value, cls._KNOWN),
        )


@dataclass(frozen=True)
class PredictionsRootAttrs:
    """Root attributes: the model that made the predictions."""

    model: PredictedModel

    def to_attrs(self) -> dict[str, Any]:
        return {"model": self.model.to_attrs()}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> PredictionsRootAttrs:
        model = AttrReader(attrs, where, _STAGE).mapping("model")
        assert model is not None
        return cls(PredictedModel.from_mapping(model, where))


@dataclass(frozen=True)
class PredictionsAttrs:
    """Attributes of a ``predictions.zarr/<recording>`` group, in stored order: the class names the label ids index,
    the label maps' size (width, height: the network input), the frame count, and the pose source of Δ (``None``
    for a model that takes no Δ, ``"none"`` for identity Δ). ``source_size`` is the camera's size, ``invalid_pairs``
    the frame pairs whose Δ had no usable pose (all invalid)."""

    class_names: list[str]
    image_size: list[int]
    frames: int
    pose_source: str | None
    source_size: list[int] | None = None
    invalid_pairs: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    _KNOWN = ("class_names", "image_size", "frames", "pose_source", "source_size", "invalid_pairs")

    @property
    def width(self) -> int:
        return int(self.image_size[0])

    @property
    def height(self) -> int:
        return int(self.image_size[1])

    def to_attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "class_names": self.class_names,
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "frames": int(self.frames),
            "pose_source": self.pose_source,  # stored as null for a model without Δ: the key is part of the contract
        }
        put(out, "source_size", self.source_size)
        put(out, "invalid_pairs", self.invalid_pairs)
        return {**out, **self.extra}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> PredictionsAttrs:
        r = AttrReader(attrs, where, _STAGE)
        names, size, frames = r.strings("class_names"), r.integers("image_size", length=2), r.integer("frames")
        assert names is not None and size is not None and frames is not None
        return cls(
            class_names=names,
            image_size=size,
            frames=frames,
            pose_source=r.string("pose_source"),
            source_size=r.integers("source_size", length=2, required=False),
            invalid_pairs=r.integer("invalid_pairs", required=False),
            extra=extra_attrs(attrs, cls._KNOWN),
        )


class PredictionsRecording(GroupView):
    """One recording's predictions: attributes and lazy arrays."""

    @cached_property
    def attrs(self) -> PredictionsAttrs:
        return PredictionsAttrs.from_attrs(self.group.attrs.asdict(), self.where)

    @property
    def frames(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def stamp_ns(self) -> ZArray:
        return self.array("stamp_ns")

    @property
    def label(self) -> ZArray:
        return self.array("label")

    @property
    def confidence(self) -> ZArray:
        """The stored uint8 confidence; :meth:`probability` decodes it."""
        return self.array("confidence")

    def probability(self, selection: Any = slice(None)) -> NDArray[np.float32]:
        """The max softmax probability of the frames selected, decoded to float32."""
        return decode_confidence(read(self.confidence, selection))


class PredictionsStore(StoreView[PredictionsRecording]):
    """A validated ``predictions.zarr``: the model's identity and one group per recording."""

    KIND = "predictions"
    VIEW = PredictionsRecording

    def __init__(self, store: Store):
        super().__init__(store)
        self.root_attrs = PredictionsRootAttrs.from_attrs(store.root.attrs.asdict(), store.path)

    @property
    def model(self) -> PredictedModel:
        return self.root_attrs.model

    def recording(self, name: str) -> PredictionsRecording:
        return self.view(name)

    def recordings(self) -> list[PredictionsRecording]:
        return [self.view(name) for name in self.names]


class PredictionsWriter:
    """Writes ``predictions.zarr`` recording groups, the mirror of :class:`PredictionsRecording`: :meth:`recording`
    lays a group out (its stamps, empty ``label`` and ``confidence``), which the stage fills frame block by block."""

    def __init__(self, writer: StoreWriter) -> None:
        if writer.spec.kind != "predictions":
            raise StoreError(f"a PredictionsWriter writes predictions stores, not {writer.spec.kind}")  # a bug
        self.writer = writer

    def recording(self, name: str, stamp_ns: NDArray[np.int64], size: tuple[int, int]) -> tuple[ZArray, ZArray]:
        """The empty ``(label, confidence)`` arrays of ``len(stamp_ns)`` frames at ``size`` (width, height)."""
        width, height = size
        group = self.writer.group(name)
        self.writer.write_array(group, "stamp_ns", stamp_ns)
        shape = (len(stamp_ns), height, width)
        return self.writer.create_array(group, "label", shape), self.writer.create_array(group, "confidence", shape)

    def finish(self, name: str, attrs: PredictionsAttrs) -> None:
        """The group's attributes, once its frames are written."""
        self.writer.group(name, attrs=attrs)
