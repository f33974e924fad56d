"""Simulated field frames against real sunny SB20 frames, measured one stated way.

Simulates field recordings with the default preset (SB20's growth stage, grey soil, sun with cast shadows, the
robot's wheel in view) and, for comparison, the diffuse variant (colour.cast_shadows 0, no wheel); takes frames
spread over each, measures them with ``stages.simulate.colour_stats.frame_colour`` (the method of
reference-notes.md: CIE L*, plant = excess green > 20, shadow = soil darker than 0.6 x its median L*, lit soil =
the rest of the soil) and prints each statistic beside the real frames' figures and the range the default preset
is held to (``ACCEPTED``), with the share of default frames inside it; writes docs/sim_vs_real_colour.png (example
frames and the statistics against the real ranges).

    .venv/bin/python benchmarks/bench_sim_colour.py [--recordings 8] [--out docs/sim_vs_real_colour.png]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from pipeline.context import stage_context
from pipeline.executor import default_workers
from stages.runtime import NullProgress
from stages.simulate import SimulateConfig
from stages.simulate import run as simulate
from stages.simulate.colour_stats import ACCEPTED, REAL_SB20, FrameColour, frame_colour
from stages.simulate.recording import TOPICS

VARIANTS: dict[str, dict] = {
    "default (sun, wheel)": {},
    "diffuse (no sun, no wheel)": {"colour": {"cast_shadows": 0.0}, "nuisances": {"robot": {"enabled": False}}},
}
PERCENT = {"plant_cover", "shadow_share", "saturated"}


def frames_of(overrides: dict, recordings: int, per_recording: int, seed: int) -> list[np.ndarray]:
    with tempfile.TemporaryDirectory() as tmp:
        config = SimulateConfig.model_validate(
            {
                "preset": "field",
                "out": f"{tmp}/bags",
                "recordings": recordings,
                "duration": 1.0,
                "seed": seed,
                **overrides,
            }
        )
        with stage_context(workers=default_workers(), progress=NullProgress()) as ctx:
            summary = simulate(config, ctx)
        images = []
        for recording in summary.recordings:
            with AnyReader([Path(recording.path)]) as reader:
                connections = [c for c in reader.connections if c.topic == TOPICS["color"]]
                messages = list(reader.messages(connections=connections))
                for k in np.linspace(0, len(messages) - 1, per_recording).astype(int):
                    connection, _, raw = messages[k]
                    msg = reader.deserialize(raw, connection.msgtype)
                    images.append(np.asarray(msg.data, np.uint8).reshape(msg.height, msg.width, 3))
        return images


def summarise(stats: list[FrameColour]) -> dict[str, tuple[float, float, float]]:
    out = {}
    for key in REAL_SB20:
        values = np.array([getattr(s, key) for s in stats], np.float64)
        values = values[np.isfinite(values)]
        out[key] = (float(values.mean()), float(values.min()), float(values.max())) if values.size else (np.nan,) * 3
    return out


def fmt(key: str, value: float) -> str:
    return f"{100 * value:.1f} %" if key in PERCENT else f"{value:.1f}"


def picture(path: Path, examples: dict[str, list[np.ndarray]], results: dict[str, dict[str, tuple]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ["plant_cover", "shadow_share", "lit_soil_L_median", "lit_soil_R_minus_B", "shadow_L_median", "soil_R",
            "soil_B"]  # fmt: skip
    fig = plt.figure(figsize=(14, 8.5))
    outer = fig.add_gridspec(2, 1, height_ratios=[1.2, 1])
    shown = [(name, image) for name, images in examples.items() for image in images[:2]]
    top = outer[0].subgridspec(1, len(shown))
    for k, (name, image) in enumerate(shown):
        ax = fig.add_subplot(top[0, k])
        ax.imshow(image)
        ax.set_title(f"simulated, {name}", fontsize=9)
        ax.axis("off")
    bottom = outer[1].subgridspec(1, len(keys))
    colours = {name: c for name, c in zip(results, ("tab:blue", "tab:orange"), strict=False)}
    for k, key in enumerate(keys):
        ax = fig.add_subplot(bottom[0, k])
        lo, hi = REAL_SB20[key]
        scale = 100 if key in PERCENT else 1
        pad = 0.2 if key in PERCENT else 0.4  # a single real figure still shows as a band
        ax.axhspan(lo * scale - pad, hi * scale + pad, color="0.75", label="real SB20 (reference-notes)")
        for x, (name, summary) in enumerate(results.items()):
            mean, vmin, vmax = (v * scale for v in summary[key])
            ax.errorbar([x], [mean], yerr=[[mean - vmin], [vmax - mean]], fmt="o", color=colours[name], capsize=4,
                        label=name)  # fmt: skip
        ax.set_xticks([])
        ax.set_xlim(-0.7, len(results) - 0.3)
        ax.set_title(key.replace("_", " ") + (" [%]" if key in PERCENT else ""), fontsize=9)
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(
        "Simulated field frames vs real sunny SB20 frames, one method (CIE L*, plant = 2G-R-B > 20, shadow = soil "
        "< 0.6 x soil median L*)\npoints: mean over the simulated frames, bars: their range; grey: the real frames' "
        "range (8 frames of one session)",
        fontsize=10,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=int, default=8, help="recordings per variant (1 s each, own sun)")
    parser.add_argument("--frames", type=int, default=2, help="frames measured per recording")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/sim_vs_real_colour.png"))
    args = parser.parse_args()
    examples, results, default_stats = {}, {}, []
    for name, overrides in VARIANTS.items():
        images = frames_of(overrides, args.recordings, args.frames, args.seed)
        examples[name] = images[:: max(1, args.frames)][:2]
        stats = [frame_colour(image) for image in images]
        default_stats = default_stats or stats
        results[name] = summarise(stats)
        print(f"{name}: {len(images)} frames of {args.recordings} recordings (seed {args.seed})")
    header = f"{'statistic':<20} {'real SB20':>14} {'accepted':>14} " + " ".join(f"{n:>30}" for n in results)
    print(header + f" {'default frames in range':>24}")
    for key, (lo, hi) in REAL_SB20.items():
        real = fmt(key, lo) if lo == hi else f"{fmt(key, lo)}-{fmt(key, hi)}"
        accepted = f"{fmt(key, ACCEPTED[key][0])}-{fmt(key, ACCEPTED[key][1])}" if key in ACCEPTED else ""
        cells = []
        for summary in results.values():
            mean, vmin, vmax = summary[key]
            cells.append(f"{fmt(key, mean)} [{fmt(key, vmin)}, {fmt(key, vmax)}]")
        inside = ""
        if key in ACCEPTED:
            values = np.array([getattr(s, key) for s in default_stats])
            inside = f"{int(((values >= ACCEPTED[key][0]) & (values <= ACCEPTED[key][1])).sum())}/{len(values)}"
        print(f"{key:<20} {real:>14} {accepted:>14} " + " ".join(f"{c:>30}" for c in cells) + f" {inside:>24}")
    outside = [
        (k, s)
        for k, s in enumerate(default_stats)
        if any(not (ACCEPTED[key][0] <= getattr(s, key) <= ACCEPTED[key][1]) for key in ACCEPTED)
    ]
    for k, s in outside:
        keys = [key for key in ACCEPTED if not (ACCEPTED[key][0] <= getattr(s, key) <= ACCEPTED[key][1])]
        print(
            f"default frame {k} (recording {k // args.frames}) outside on {', '.join(keys)}: "
            + ", ".join(f"{key} {fmt(key, getattr(s, key))}" for key in keys)
            + f"; saturated {fmt('saturated', s.saturated)}"
        )
    picture(args.out, examples, results)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
