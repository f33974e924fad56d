"""The LightningModule: one of the six models, the class-weighted loss on the labelled last frame, IoU metrics.

Adam (lr 1e-3) with StepLR (x gamma every ``decay_steps`` optimizer steps, or every ``step_size`` epochs' worth of
steps in an epoch run), paper §IV-E; the schedule is stepped per optimizer step. Validation accumulates the
data-set-level confusion matrix (a torchmetrics metric, summed across DDP processes) and logs ``val/loss``,
``val/miou``, ``val/wiou`` and ``val/iou/<class>`` (fractions in [0, 1]). :class:`History` records every
validation's metrics (kept in the checkpoints, so a resumed run knows its best epoch).
"""

from __future__ import annotations

import math
import random
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from torchmetrics import MeanMetric

from models.losses import WeightedCrossEntropy
from models.metrics import ConfusionMatrix
from models.trained import build_network, forward
from stages.train.data import rank_seed


class SegmentationTask(L.LightningModule):
    def __init__(
        self,
        model_name: str,
        num_classes: int,
        preset: str,
        width: float,
        class_names: list[str],
        class_weights: list[float],
        class_frequencies: list[float],
        lr: float = 1e-3,
        step_size: int = 10,
        gamma: float = 0.8,
        decay_steps: int | None = None,
        levels: list[str] | None = None,
        gate: str = "sigmoid",
        rounding: str = "round",
        output_stride: int = 8,
        atrous_rates: list[int] | None = None,
        config: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.model_name = model_name
        self.class_names = list(class_names)
        self.model = build_network(dict(self.hparams))
        self.criterion = WeightedCrossEntropy(class_weights, frequencies=class_frequencies)
        self.val_matrix = ConfusionMatrix(num_classes, torch.tensor(class_weights, dtype=torch.float64))
        # the batch-size-weighted mean of the validation loss, summed over DDP processes (exact for uneven shares)
        self.val_loss = MeanMetric()

    def on_fit_start(self) -> None:
        """Under DDP: each rank's own random streams (:func:`stages.train.data.rank_seed`); one process: untouched."""
        if self.trainer.world_size > 1:
            seed = rank_seed(int((self.hparams.get("config") or {}).get("seed", 0)), self.trainer.global_rank)
            random.seed(seed)
            np.random.seed(seed % 2**32)
            torch.manual_seed(seed)

    def on_validation_epoch_start(self) -> None:
        """Under DDP every rank validates rank 0's network, the one the checkpoint saves: BatchNorm's running
        statistics are per rank on CPU (SyncBatchNorm needs GPUs), so they are broadcast from rank 0 first."""
        if self.trainer.world_size > 1 and torch.distributed.is_initialized():
            for buffer in self.model.buffers():
                torch.distributed.broadcast(buffer, src=0)

    def forward(
        self, frames: torch.Tensor, shift: torch.Tensor | None = None, target_depth: torch.Tensor | None = None
    ) -> torch.Tensor:
        logits: torch.Tensor = forward(self.model, self.model_name, frames, shift, target_depth)
        return logits

    def _logits(self, batch: dict[str, Any]) -> torch.Tensor:
        logits: torch.Tensor = self(batch["frames"], batch.get("shift"), batch.get("target_depth"))
        return logits

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        loss: torch.Tensor = self.criterion(self._logits(batch), batch["label"])
        self.log(
            "train/loss",
            loss,
            on_step=False,
            on_epoch=True,
            prog_bar=True,
            batch_size=len(batch["label"]),
            sync_dist=True,
        )
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        logits = self._logits(batch)
        loss = self.criterion(logits, batch["label"])
        self.val_loss.update(loss.detach(), len(batch["label"]))
        self.val_matrix.update(logits.argmax(1), batch["label"])

    def on_validation_epoch_end(self) -> None:
        # compute() sums the states over DDP processes, so every process logs the same values (sync_dist: their
        # mean, the same value again, and no Lightning warning about unsynchronised epoch metrics)
        self.log("val/loss", self.val_loss.compute(), prog_bar=True, sync_dist=True)
        self.val_loss.reset()
        result = self.val_matrix.compute()
        self.log("val/miou", result["miou"].float(), prog_bar=True, sync_dist=True)
        self.log("val/wiou", result["wiou"].float(), prog_bar=True, sync_dist=True)
        for name, iou in zip(self.class_names, result["iou"].tolist(), strict=True):
            self.log(f"val/iou/{name}", float("nan") if math.isnan(iou) else float(iou), sync_dist=True)
        self.val_matrix.reset()

    def configure_optimizers(self) -> Any:
        """Adam + StepLR stepped per optimizer step: ``decay_steps`` steps between decays, or (not given: an epoch
        run) ``step_size`` epochs' worth of steps, so that the schedule is a function of the steps taken."""
        optimizer = torch.optim.Adam(self.parameters(), lr=self.hparams["lr"])
        period = self.hparams.get("decay_steps")
        if period is None:
            per_epoch = 1
            trainer = getattr(self, "_trainer", None)
            if trainer is not None and trainer.max_epochs and trainer.max_epochs > 0:
                per_epoch = max(1, int(trainer.estimated_stepping_batches) // int(trainer.max_epochs))
            period = int(self.hparams["step_size"]) * per_epoch
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=int(period), gamma=self.hparams["gamma"])
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


class History(Callback):
    """Every validation's metrics, in order; saved in (and restored from) the checkpoints."""

    def __init__(self) -> None:
        self.entries: list[dict[str, Any]] = []

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
        self.entries = [e for e in self.entries if e["step"] != trainer.global_step]  # a resumed run's repeat
        self.entries.append({"epoch": int(trainer.current_epoch), "step": int(trainer.global_step), "metrics": metrics})

    def best(self, monitor: str) -> dict[str, Any] | None:
        """The first entry with the highest ``monitor`` (ModelCheckpoint keeps the first of equal scores too)."""
        best = None
        for entry in self.entries:
            value = entry["metrics"].get(monitor, float("nan"))
            if math.isnan(value):
                continue
            if best is None or value > best["metrics"][monitor]:
                best = entry
        return best

    def state_dict(self) -> dict[str, Any]:
        return {"entries": self.entries}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.entries = list(state_dict.get("entries", []))
