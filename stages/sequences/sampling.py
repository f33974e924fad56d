"""The sampling rules of ``croptrail sequences``, as pure functions of numpy arrays (no I/O).

Frame indices follow paper Eq. 8 counted back from the labelled frame ``f``: ``f_{N-1} = f`` and
``f_i = f_{i+1} - δ_i`` with ``δ_i ~ U{1..δ_max}`` — the authors' ``[0, cumsum(randint(1, δmax+1, N-1))]``.

Start-of-recording policy (a labelled frame less than the span of a sample after the first frame):

* ``clamp`` (the default, as the authors' code): indices below 0 become 0, so the sample starts with a
  repeated first frame. Every labelled frame then yields a sample, so still-image and recurrent
  models, and regular and random spacing, are evaluated on *the same* labelled frames — a fair
  comparison needs that. A repeated frame is a static pair, which the registration maps to an exact
  identity (the authors' code wiped the prior there); ``clamped[sample]`` counts the repeated
  positions so that an analysis can leave such samples out.
* ``drop``: such samples are left out; every sample has full history and no repeats, at the price of
  losing the first labelled frames of each recording (and of different spacing modes covering
  different frames).

Randomness: each (spacing mode, recording, labelled frame, variant) draws from its own generator,
seeded from the seed and those four keys (names through CRC-32), so a sample does not change when
recordings, labelled frames or other modes are added or removed, and runs are reproducible.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Draw:
    """The samples of one recording for one spacing mode."""

    frames: NDArray[np.int32]  # [sample, N], oldest first
    target: NDArray[np.int32]  # [sample] the labelled frame (== frames[:, -1])
    variant: NDArray[np.int32]  # [sample]
    clamped: NDArray[np.uint8]  # [sample] positions clamped to frame 0


def _key(name: str) -> int:
    return zlib.crc32(name.encode())


def draw_frames(
    labelled: NDArray[np.int64],
    *,
    length: int,
    delta_max: int,
    variants: int,
    seed: int,
    spacing: str,
    recording: str,
    start: str = "clamp",
) -> Draw:
    """Samples ending on each frame of ``labelled`` (indices, ascending), ``variants`` per frame."""
    rows: list[NDArray[np.int64]] = []
    meta: list[tuple[int, int, int]] = []
    for f in np.asarray(labelled, dtype=np.int64):
        for k in range(variants):
            if delta_max == 1:
                gaps = np.ones(length - 1, dtype=np.int64)
            else:
                rng = np.random.default_rng(np.random.SeedSequence([seed, _key(spacing), _key(recording), int(f), k]))
                gaps = rng.integers(1, delta_max + 1, size=length - 1)
            back = np.concatenate([[0], np.cumsum(gaps[::-1])])[::-1]  # offsets from f, oldest first
            frames = int(f) - back
            n_clamped = int((frames < 0).sum())
            if n_clamped and start == "drop":
                continue
            rows.append(np.maximum(frames, 0))
            meta.append((int(f), k, n_clamped))
    if not rows:
        empty = np.zeros((0,), np.int32)
        return Draw(np.zeros((0, length), np.int32), empty, empty, np.zeros((0,), np.uint8))
    m = np.array(meta, dtype=np.int64)
    return Draw(
        np.stack(rows).astype(np.int32), m[:, 0].astype(np.int32), m[:, 1].astype(np.int32), m[:, 2].astype(np.uint8)
    )


def split_counts(n: int, fractions: list[float]) -> list[int]:
    """Whole recordings per split: largest remainder, then at least one for every split with a share.

    E.g. 4 recordings at (0.7, 0.15, 0.15) -> (2, 1, 1); 2 recordings -> (1, 1, 0).
    """
    quotas = [n * f for f in fractions]
    counts = [int(np.floor(q)) for q in quotas]
    order = sorted(range(len(quotas)), key=lambda k: (-(quotas[k] - counts[k]), k))
    for k in order[: n - sum(counts)]:
        counts[k] += 1
    for k, f in enumerate(fractions):
        if f > 0 and counts[k] == 0:
            donor = max(range(len(counts)), key=lambda d: (counts[d], -d))
            if counts[donor] > 1:
                counts[donor] -= 1
                counts[k] = 1
    return counts


def order_recordings(names: list[str], seed: int) -> list[str]:
    """A seeded order of recordings that does not depend on which other recordings exist."""
    return sorted(names, key=lambda n: (np.random.default_rng([seed, _key(n)]).random(), n))
