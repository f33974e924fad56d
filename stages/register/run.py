"""The register stage: check the inputs -> lay out the store -> shift matrices per shard in parallel -> summary.

``registration.zarr/<source>/<spacing>`` mirrors ``sequences.zarr/<spacing>`` sample for sample; pair p
of a sample registers its frame p into its frame p + 1 (oldest first, as the recurrent models run).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from data_schema.registration import RegistrationAttrs, RegistrationRootAttrs, RegistrationWriter
from data_schema.store import StoreWriter, create_store
from stages.register.config import RegisterConfig
from stages.register.errors import RegisterError
from stages.register.plan import Plan, plan_registration
from stages.register.work import ShardJob, ShardResult, register_shard
from stages.runtime import StageContext, map_ordered


@dataclass
class RegisterSummary:
    out: str
    sources: list[str]
    spacings: list[str]
    samples: dict[str, int]
    pairs: int
    static_pairs: int
    seconds: float
    device: str
    #: "<source>/<spacing>" -> mean share of source pixels with a valid shift
    valid_fraction: dict[str, float]
    warnings: list[str] = field(default_factory=list)

    @property
    def pairs_per_second(self) -> float:
        return self.pairs / self.seconds if self.seconds > 0 else float("inf")


def run(config: RegisterConfig, ctx: StageContext | None = None) -> RegisterSummary:
    ctx = ctx or StageContext.inline()
    started = time.perf_counter()
    device = _device(ctx.device if config.device == "auto" else config.device)
    plan = plan_registration(config)
    for note in plan.warnings:
        ctx.progress.log(f"warning: {note}")
    with create_store(
        config.out,
        "registration",
        provenance=plan.provenance,
        root_attrs=RegistrationRootAttrs(plan.recordings).to_attrs(),
    ) as writer:
        _lay_out(writer, plan, config)
        jobs = _jobs(writer, plan, config, device)
        results = map_ordered(
            ctx.executor,
            register_shard,
            jobs,
            progress=ctx.progress,
            description=f"register {plan.pairs} pair(s) on {device}",
        )
        fractions = _write_small_arrays(writer, plan, results)
    return RegisterSummary(
        out=config.out,
        sources=plan.sources,
        spacings=plan.spacings,
        samples={s: len(plan.samples[s][1]) for s in plan.spacings},
        pairs=sum(r.pairs for r in results),
        static_pairs=sum(r.static_pairs for r in results),
        seconds=time.perf_counter() - started,
        device=device,
        valid_fraction=fractions,
        warnings=plan.warnings,
    )


def _device(choice: str) -> str:
    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda" and not torch.cuda.is_available():
        raise RegisterError("device 'cuda' was asked for, but torch sees no CUDA GPU here. Use --device cpu (or auto).")
    return choice


def _lay_out(writer: StoreWriter, plan: Plan, config: RegisterConfig) -> None:
    """Create every array (metadata only) before the workers fill their shards."""
    pairs = plan.length - 1
    for source in plan.sources:
        for spacing in plan.spacings:
            n = len(plan.samples[spacing][1])
            RegistrationWriter(writer).lay_out(
                source,
                spacing,
                RegistrationAttrs.for_samples(source, spacing, (plan.width, plan.height), plan.spacing_attrs[spacing]),
                samples=n,
                pairs=pairs,
                size=(plan.width, plan.height),
                scale=plan.scale,
                shard_samples=config.shard_samples,
            )


def _jobs(writer: StoreWriter, plan: Plan, config: RegisterConfig, device: str) -> list[ShardJob]:
    jobs = []
    for source in plan.sources:
        for spacing in plan.spacings:
            recording, frames = plan.samples[spacing]
            for lo in range(0, len(frames), config.shard_samples):
                hi = min(lo + config.shard_samples, len(frames))
                jobs.append(
                    ShardJob(
                        store_path=str(writer.tmp_path),
                        raw=config.raw,
                        poses=config.poses,
                        source=source,
                        spacing=spacing,
                        lo=lo,
                        hi=hi,
                        recording=recording[lo:hi],
                        frames=frames[lo:hi],
                        recordings=tuple(plan.recordings),
                        cameras=plan.cameras,
                        width=plan.width,
                        height=plan.height,
                        scale=plan.scale,
                        device=device,
                        batch_pairs=config.batch_pairs or (16 if device == "cuda" else 1),
                        torch_threads=config.torch_threads,
                    )
                )
    return jobs


def _write_small_arrays(writer: StoreWriter, plan: Plan, results: list[ShardResult]) -> dict[str, float]:
    fractions = {}
    for source in plan.sources:
        for spacing in plan.spacings:
            recording, frames = plan.samples[spacing]
            valid = np.zeros((len(frames), plan.length - 1), np.float32)
            for r in results:
                if (r.source, r.spacing) == (source, spacing):
                    valid[r.lo : r.hi] = r.valid_fraction
            RegistrationWriter(writer).finish(source, spacing, valid, recording, frames)
            fractions[f"{source}/{spacing}"] = float(valid.mean()) if valid.size else 0.0
    return fractions
