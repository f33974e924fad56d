"""The study's measurement: per-image confusion matrices on all labelled pixels and on the *affected* ones, then a
paired bootstrap over eval images.

Affected pixels are the glare patches of the labelled frame: R == G == B == 255 in the published image (the
simulator's contract for ``colour.labelled_glare``), taken at the camera resolution and brought to the network
input by the nearest pixel, exactly as the labels are. Their label is the true class underneath, so the still
image alone cannot tell it; the frames before can.

Scores (the preset's metric, wIoU for field as in Table I, and mIoU) come from the confusion matrix summed over
the eval images. The interval of a score is the percentile interval of that score over ``bootstrap`` resamples of
the eval images; one set of resampled image indices serves every model, so differences between models are
paired by image (each resample's difference, then its percentiles).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from data_schema.dataset import SequenceDataset, SequenceSource, resize_nearest
from data_schema.provenance import sequences_fingerprint
from data_schema.raw import RawStore
from data_schema.sequences import SequencesStore
from data_schema.store import read
from models.metrics import confusion_matrix
from models.trained import forward, load_trained, network_dataset
from models.trained.scoring import class_iou, percentile_interval, resample_counts
from models.trained.scoring import scores as evaluate_scores
from stages.runtime import Progress
from stages.study.config import ARMS, SPACING, StudyConfig
from stages.study.errors import StudyError

#: What is measured: row name -> (trained arm whose weights are used, registration fed at test time).
#: The last row is an extra diagnostic: the trained ST-Atte, tested with Δ forced to the identity.
EVALUATIONS: dict[str, tuple[str, str | None]] = {
    "unet": ("unet", None),
    "t-atte": ("t-atte", None),
    "st-atte": ("st-atte", "real"),
    "st-atte-identity": ("st-atte-identity", "identity"),
    "st-atte@identity": ("st-atte", "identity"),
}
DISPLAY = {
    "unet": "UNet (still image)",
    "t-atte": "T-Atte",
    "st-atte": "ST-Atte",
    "st-atte-identity": "ST-Atte, Δ = I (ablation, trained and tested)",
    "st-atte@identity": "ST-Atte trained with Δ, tested with Δ = I",
}
#: Paired differences reported: name -> (a, b) meaning a - b.
DIFFERENCES = {
    "st-atte - t-atte": ("st-atte", "t-atte"),
    "st-atte-identity - t-atte": ("st-atte-identity", "t-atte"),
    "t-atte - unet": ("t-atte", "unet"),
    "st-atte - unet": ("st-atte", "unet"),
    "st-atte - st-atte@identity": ("st-atte", "st-atte@identity"),
}
REGIONS = ("affected", "overall", "clean")
#: An interval "excludes 0" only beyond ±0.05 IoU points, the tables' resolution: the ablation and T-Atte compute the
#: same function, and float summation order alone makes their scores differ by ~1e-5.
RESOLUTION = 5e-4
METRICS = ("wiou", "miou")


def confusion(pred: np.ndarray, label: np.ndarray, k: int) -> np.ndarray:
    """``M[gt, pred]`` over the labelled pixels (255 = not annotated), by training's own ``models.metrics``."""
    return confusion_matrix(
        torch.from_numpy(np.ascontiguousarray(pred)), torch.from_numpy(np.ascontiguousarray(label)), k
    ).numpy()


def scores(matrices: np.ndarray, weights: np.ndarray) -> dict[str, np.ndarray]:
    """wIoU, mIoU and per-class IoU (NaN where undefined) of ``matrices [..., K, K]``, as evaluate computes them."""
    iou, defined = class_iou(matrices)
    return {
        "wiou": evaluate_scores(matrices, weights, "wiou"),
        "miou": evaluate_scores(matrices, weights, "miou"),
        "iou": np.where(defined, iou, np.nan),
    }


def bootstrap_counts(n: int, resamples: int, seed: int) -> np.ndarray:
    """``[resamples, n]`` how often each image is drawn in each resample (one draw set shared by all models)."""
    return resample_counts(n, resamples, np.random.default_rng(seed))


def interval(values: np.ndarray, confidence: float) -> list[float]:
    return list(percentile_interval(values, confidence))


def _masks_and_motion(config: StudyConfig, dataset: SequenceDataset, size: tuple[int, int]) -> dict[str, Any]:
    """Affected masks at the network size, per eval sample, plus the frame gap of each sample's last pair."""
    raw = RawStore.open(config.path("raw"))
    masks, gaps = [], []
    for sample in dataset.indices:
        name = dataset.recordings[int(dataset.recording_of[sample])]
        frames = dataset.frames[sample]
        rgb = read(raw.recording(name).rgb, int(frames[-1]))
        full = (rgb == 255).all(axis=-1)
        masks.append(resize_nearest(full, size))
        gaps.append(int(frames[-1] - frames[-2]))
    return {"masks": np.stack(masks), "gaps": np.asarray(gaps)}


def measure(config: StudyConfig, metas: dict[str, dict[str, Any]], progress: Progress) -> dict[str, Any]:
    fingerprint = sequences_fingerprint(SequencesStore.open(config.path("sequences")).store)

    for arm, meta in metas.items():
        trained_on = meta.get("provenance", {}).get("sequences_fingerprint")
        if trained_on is not None and trained_on != fingerprint:
            raise StudyError(
                f"{config.model_dir(arm)} was trained on other samples than {config.path('sequences')} (sequences "
                f"fingerprint {trained_on} vs {fingerprint}): its eval images may have been training data. Re-run "
                f"`croptrail study --preset {config.preset} --start-at train`."
            )
    sizes = {tuple(int(v) for v in m["size"]) for m in metas.values()}
    classes = {tuple(m["classes"]) for m in metas.values()}
    weight_sets = {tuple(round(float(w), 9) for w in m["class_weights"]) for m in metas.values()}
    if len(sizes) != 1 or len(classes) != 1 or len(weight_sets) != 1:
        raise StudyError(
            f"the study's four models disagree on input size, classes or class weights ({sorted(sizes)}, "
            f"{sorted(classes)}): "
            f"they were not trained together. Re-run `croptrail study --preset {config.preset} --start-at train`."
        )
    width, height = sizes.pop()
    size = (width, height)
    class_names = list(classes.pop())
    k = len(class_names)
    weights = np.asarray(weight_sets.pop(), np.float64)
    threads = metas["st-atte"]["config"].get("threads")
    if threads:
        torch.set_num_threads(int(threads))

    stores = {"real": config.path("registration"), "identity": config.path("identity"), None: None}
    networks: dict[str, Any] = {}
    per_image: dict[str, dict[str, np.ndarray]] = {}
    preds_of: dict[str, np.ndarray] = {}
    reference_samples: np.ndarray | None = None
    extra: dict[str, Any] = {}
    for row, (arm, registration) in EVALUATIONS.items():
        model = ARMS[arm][0]
        source = SequenceSource(
            config.path("raw"), config.path("sequences"), stores[registration], SPACING, "eval", config.odometry
        )
        dataset = network_dataset(source, model, size)
        if len(dataset) == 0:
            raise StudyError(f"{config.path('sequences')}/{SPACING} has no eval sample: nothing to measure.")
        if reference_samples is None:
            reference_samples = np.asarray(dataset.indices)
            extra = _masks_and_motion(config, dataset, size)
        elif not np.array_equal(reference_samples, dataset.indices):
            raise StudyError("the models' eval datasets hold different samples; the comparison would not be paired.")
        if arm not in networks:
            networks[arm] = load_trained(config.model_dir(arm), "cpu")[0]
        network = networks[arm]
        matrices: dict[str, list[np.ndarray]] = {r: [] for r in REGIONS}
        preds_all, motion = [], []
        task = progress.task(f"study: evaluate {row}", total=len(dataset))
        position = 0
        with torch.inference_mode():
            for batch in DataLoader(dataset, batch_size=config.batch_size, shuffle=False):
                shift = batch.get("shift")
                depth = batch.get("target_depth")
                preds = forward(network, model, batch["frames"], shift, depth).argmax(1).numpy().astype(np.uint8)
                labels = batch["label"].numpy()
                if row == "st-atte" and shift is not None:
                    last = shift[:, -1].numpy()
                    motion += [float(np.nanmean(np.hypot(s[..., 0], s[..., 1]))) for s in last]
                for b in range(len(preds)):
                    mask = extra["masks"][position]
                    label = labels[b]
                    matrices["overall"].append(confusion(preds[b], label, k))
                    matrices["affected"].append(confusion(preds[b], np.where(mask, label, 255), k))
                    matrices["clean"].append(confusion(preds[b], np.where(mask, 255, label), k))
                    preds_all.append(preds[b])
                    position += 1
                task.advance(len(preds))
        task.close()
        per_image[row] = {r: np.stack(v) for r, v in matrices.items()}
        preds_of[row] = np.stack(preds_all)
        if motion:
            extra["motion_px"] = np.asarray(motion)

    assert reference_samples is not None
    n = len(reference_samples)
    counts = bootstrap_counts(n, config.bootstrap, config.bootstrap_seed)
    rows: dict[str, Any] = {}
    draws: dict[tuple[str, str, str], np.ndarray] = {}
    for row, mats in per_image.items():
        rows[row] = {"display": DISPLAY[row], "arm": EVALUATIONS[row][0], "registration_at_test": EVALUATIONS[row][1]}
        for region in REGIONS:
            total = mats[region].sum(0)
            point = scores(total, weights)
            resampled = scores(np.einsum("bn,nij->bij", counts, mats[region]), weights)
            entry: dict[str, Any] = {"pixels": int(total.sum())}
            for metric in METRICS:
                draws[(row, region, metric)] = resampled[metric]
                entry[metric] = float(point[metric])
                entry[f"{metric}_interval"] = interval(resampled[metric], config.confidence)
            entry["iou_per_class"] = {
                c: (None if np.isnan(v) else float(v)) for c, v in zip(class_names, point["iou"], strict=True)
            }
            rows[row][region] = entry
    differences: dict[str, Any] = {}
    for name, (first, second) in DIFFERENCES.items():
        differences[name] = {}
        for region in REGIONS:
            differences[name][region] = {}
            for metric in METRICS:
                d = draws[(first, region, metric)] - draws[(second, region, metric)]
                lo, hi = interval(d, config.confidence)
                differences[name][region][metric] = {
                    "difference": rows[first][region][metric] - rows[second][region][metric],
                    "interval": [lo, hi],
                    "excludes_zero": bool(lo > RESOLUTION or hi < -RESOLUTION),
                }

    masks = extra["masks"]
    identical = float((preds_of["st-atte-identity"] == preds_of["t-atte"]).mean())
    motion = extra.get("motion_px", np.array([np.nan]))
    metric = "wiou" if config.preset == "field" else "miou"
    verdict = _verdict(rows, differences, metric, config)
    return {
        "preset": config.preset,
        "metric": metric,
        "classes": class_names,
        "class_weights": weights.tolist(),
        "eval_images": n,
        "eval_recordings": sorted({str(r) for r in _recordings_of(config, reference_samples)}),
        "bootstrap": {
            "resamples": config.bootstrap,
            "seed": config.bootstrap_seed,
            "confidence": config.confidence,
            "paired_by": "eval image (one set of resampled indices for every model)",
        },
        "rows": rows,
        "differences": differences,
        "verdict": verdict,
        "diagnostics": {
            "affected_share_of_labelled_pixels": float(
                rows["unet"]["affected"]["pixels"] / max(1, rows["unet"]["overall"]["pixels"])
            ),
            "images_with_affected_pixels": int((masks.reshape(n, -1).any(1)).sum()),
            "last_pair_frame_gap": {
                "mean": float(extra["gaps"].mean()),
                "min": int(extra["gaps"].min()),
                "max": int(extra["gaps"].max()),
            },
            "last_pair_motion_px_at_network_input": {
                "mean": float(np.nanmean(motion)),
                "median": float(np.nanmedian(motion)),
                "min": float(np.nanmin(motion)),
                "max": float(np.nanmax(motion)),
            },
            "network_input": list(size),
            "ablation_predictions_identical_to_t_atte": identical,
        },
        "samples": reference_samples.tolist(),
    }


def _recordings_of(config: StudyConfig, samples: np.ndarray) -> list[str]:
    sequences = SequencesStore.open(config.path("sequences"))
    names = sequences.recordings
    rec = read(sequences.spacing(SPACING).recording)
    return [names[int(rec[s])] for s in samples]


def _verdict(rows: dict[str, Any], differences: dict[str, Any], metric: str, config: StudyConfig) -> dict[str, Any]:
    st, t, unet, ablation = (rows[r]["affected"][metric] for r in ("st-atte", "t-atte", "unet", "st-atte-identity"))
    gain = differences["st-atte - t-atte"]["affected"][metric]
    abl = differences["st-atte-identity - t-atte"]["affected"][metric]
    t_lo, t_hi = rows["t-atte"]["affected"][f"{metric}_interval"]
    checks = {
        "st_gt_t_gt_unet_on_affected": bool(st > t > unet),
        "st_minus_t_at_least_target": bool(100 * gain["difference"] >= config.target_gain),
        "st_minus_t_interval_excludes_zero": bool(gain["interval"][0] > RESOLUTION),
        "ablation_within_t_interval": bool(t_lo <= ablation <= t_hi),
        "ablation_minus_t_interval_contains_zero": not abl["excludes_zero"],
    }
    return {
        "checks": checks,
        "target_met": bool(
            checks["st_minus_t_at_least_target"]
            and checks["st_minus_t_interval_excludes_zero"]
            and checks["ablation_within_t_interval"]
        ),
        "target_gain_points": config.target_gain,
    }
