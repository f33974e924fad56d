"""docs/nuisances.png: one frame of each field nuisance beside its affected mask (magenta), as the study's
params configure them (studies/nuisances/params.yaml), so a reader can see what the nuisance study scores.

    .venv/bin/python benchmarks/nuisance_sheet.py [--out docs/nuisances.png]

Prints the share of frames and pixels each nuisance touched in the recording shown.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
import yaml

from stages.simulate.config import SimulateConfig
from stages.simulate.recording import RecordingJob, simulate_recording

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("clean", "shadow", "robot", "blur", "exposure", "glare")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "nuisances.png"))
    args = parser.parse_args()
    study = yaml.safe_load((ROOT / "studies" / "nuisances" / "params.yaml").read_text())["simulate"]
    rows = []
    for variant in VARIANTS:
        config = SimulateConfig.model_validate({**study, "preset": "field", "recordings": 1, "duration": 6.0,
                                                "variant": variant})  # fmt: skip
        frames = int(config.duration * config.fps)
        result = simulate_recording(RecordingJob(config, 0, tempfile.mkdtemp(), keep_preview_frames=frames))
        shown = max(result.preview, key=lambda p: int((p["affected"] > 0).sum()))
        hit = [p for p in result.preview if (p["affected"] > 0).any()]
        share = float(np.mean([(p["affected"] > 0).mean() for p in result.preview]))
        print(f"{variant:9s} frames touched {len(hit):3d}/{len(result.preview)}  mean pixel share {100 * share:5.1f} %")
        rgb = shown["rgb"]
        over = rgb.copy()
        mask = shown["affected"] > 0
        over[mask] = (0.45 * over[mask] + 0.55 * np.array([255, 0, 255])).astype(np.uint8)
        row = np.concatenate([rgb, np.full((rgb.shape[0], 4, 3), 255, np.uint8), over], 1)
        label = f"{variant}: frame {int(shown['frame'])}" + ("" if variant == "clean" else " | affected (magenta)")
        cv2.putText(row, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(row, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate([row, np.full((4, row.shape[1], 3), 255, np.uint8)], 0))
    sheet = np.concatenate(rows, 0)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(args.out, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
