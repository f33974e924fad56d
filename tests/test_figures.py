"""The report pictures explain themselves: each plotting function returns its matplotlib Figure,
whose texts, legend labels and axis limits are checked here before it is saved as a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import pytest

from models.trained.scoring import Evaluation, SeedBlockBootstrap, Unit
from stages.evaluate.figures import table1_bars, table1_figure
from stages.evaluate.tables import Tables, markdown, select, training_note


def _texts(fig: Any) -> list[str]:
    """Every text of a figure: figure texts, axes titles, texts and legend entries and titles."""
    out = [t.get_text() for t in fig.texts]
    for ax in fig.axes:
        out += [ax.get_title(), *(t.get_text() for t in ax.texts)]
        legend = ax.get_legend()
        if legend is not None:
            out += [legend.get_title().get_text(), *(t.get_text() for t in legend.get_texts())]
    out += [fig._suptitle.get_text()] if fig._suptitle is not None else []
    return out


def _png(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=60)
    plt.close(fig)
    image = mpimg.imread(path)
    assert image.ndim == 3 and image[..., :3].std() > 0.05, f"{path.name} is blank"


# ------------------------------------------------------------------------------------------------ evaluate


def _evaluation(name: str, model: str, seed: int, rng: np.random.Generator, steps: int = 120) -> Evaluation:
    images = [("rec", k) for k in range(6)]
    matrices = rng.integers(0, 50, size=(len(images), 3, 3)) + np.eye(3, dtype=np.int64) * 200
    return Evaluation(
        name=name,
        model=model,
        train_spacing="random",
        test_spacing="random",
        odometry="refined" if model.startswith("st-") else None,
        classes=["background", "crop", "weed"],
        weights=[1.0, 5.0, 10.0],
        sample_matrices=matrices,
        images=images,
        seed=seed,
        best_epoch=3,
        steps=steps,
        width=0.0625,
        size=(96, 64),
        budget={"steps": 120, "epochs": None, "batches_per_epoch": 15},
    )


def _tables(models: tuple[str, ...] = ("unet", "t-atte", "st-atte"), steps: int = 120) -> tuple[Tables, dict]:
    rng = np.random.default_rng(0)
    names = {"unet": "unet-random", "t-atte": "t-atte-random", "st-atte": "st-atte-random-refined"}
    units = {}
    for model in models:
        evs = [_evaluation(names[model], model, seed, rng, steps) for seed in (0, 1)]
        units[evs[0].unit_key] = Unit(evs)
    images = sorted({im for u in units.values() for ev in u.evaluations for im in ev.images})
    boot = SeedBlockBootstrap(images, 200, 0, 0.95, "wiou")
    chosen = select(units, "random", "regular", "refined", "wheel")
    return Tables("wiou", "field", *chosen, "random", "regular", "refined", "wheel", boot), units


def test_table1_has_values_paper_marks_bl_legend_and_the_training_note(tmp_path: Path) -> None:
    tables, _ = _tables()
    fig = table1_figure(tables)
    texts = _texts(fig)
    ax = fig.axes[0]
    # a value on every bar (3 models x 5 groups), and the paper's figure beside its dashed mark
    unit = tables.table1["st-atte"]
    assert f"{100 * unit.wiou:.1f}" in [t.get_text() for t in ax.texts]
    bar_values = [t for t in ax.texts if t.get_text() not in ("73.3", "77.5", "78.0")]
    assert len(bar_values) >= 15
    assert {"73.3", "77.5", "78.0"} <= {t.get_text() for t in ax.texts}
    marks = [c for c in ax.collections if c.get_label().startswith("paper SB20 wIoU")]
    assert len(marks) == 1, "one legend entry for the paper's dashed marks"
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(t.startswith("UNet (BL)") and "paper 73.3" in t for t in legend)
    assert "BL = baseline (UNet)" in ax.get_legend().get_title().get_text()
    note = " ".join(t.get_text() for t in fig.texts).replace("\n", " ")
    assert "width-1/16" in note and "96x64" in note and "120-step budget (8.0 epochs of 15 batches)" in note
    assert "500 epochs" in note and "640x480" in note
    _png(fig, tmp_path / "table1.png")
    assert any("dashed" in t for t in texts)


def test_table1_bars_writes_a_png_and_nothing_for_an_empty_table(tmp_path: Path) -> None:
    tables, _ = _tables()
    table1_bars(tmp_path / "t.png", tables)
    assert mpimg.imread(tmp_path / "t.png").shape[1] > 500
    empty, _ = _tables(models=())
    table1_bars(tmp_path / "empty.png", empty)
    assert not (tmp_path / "empty.png").exists()


def test_tables_md_puts_the_training_note_beside_ours_vs_paper() -> None:
    tables, units = _tables(steps=80)
    text = markdown(tables, units, [])
    table1 = text.split("## Table I")[1].split("| Model |")[0]
    assert "**Ours vs the paper SB20**" in table1 and "width-1/16 networks at 96x64 input" in table1
    assert "stopped early after 80 steps" in table1 and "not a reproduction" in table1
    assert "UNet baseline (BL)" in text


@pytest.mark.parametrize(
    ("width", "text"), [(0.0625, "width-1/16"), (1.0, "width-1 "), (0.3, "width-0.3 "), (0.25, "width-1/4")]
)
def test_training_note_names_the_width_as_people_say_it(width: float, text: str) -> None:
    ev = _evaluation("unet-random", "unet", 0, np.random.default_rng(0))
    ev.width = width
    assert text in training_note([ev], "glasshouse") and "704x416" in training_note([ev], "glasshouse")


# -------------------------------------------------------------------------------------------------- refine


def _recording(n: int = 40, offset: float = 0.03) -> Any:
    """A 4 m straight run: gt, and a wheel trajectory starting 30 mm off with a slow lateral drift."""
    from types import SimpleNamespace

    from data_schema.geometry import make_pose
    from stages.refine.quality import FALLBACK_QUALITY, REFINED

    gt = np.stack([make_pose(np.eye(3), [0.1 * k, 0.0, 0.0]) for k in range(n)])
    wheel = np.stack([make_pose(np.eye(3), [0.1 * k, offset + 0.001 * k, 0.0]) for k in range(n)])
    refined = np.stack([make_pose(np.eye(3), [0.1 * k, 0.0005 * k, 0.0]) for k in range(n)])
    edges = np.array([(i, i + 1) for i in range(n - 1)] + [(i, i + 6) for i in range(0, n - 6, 2)], np.int32)
    status = np.full(len(edges), REFINED, np.uint8)
    status[[3, 4, 5, 20]] = FALLBACK_QUALITY
    camera = SimpleNamespace(T_base_camera=np.eye(4))
    return SimpleNamespace(
        name="rec0",
        trajectories={"wheel": wheel, "refined": refined, "gt": gt},
        reference="gt",
        pairs=SimpleNamespace(edges=edges, status=status),  # RecordingOutput.pairs (data_schema.poses.PairQuality)
        camera=camera,
    )


def test_refine_top_down_fits_the_run_and_drift_is_aligned(tmp_path: Path) -> None:
    from stages.refine.report import DRIFT_FLOOR_MM, align_first_pose, trajectories_figure

    out = _recording()
    fig = trajectories_figure(out)
    top, drift = fig.axes[0], fig.axes[1]
    x0, x1 = top.get_xlim()
    y0, y1 = top.get_ylim()
    assert -0.3 < x0 < 0 and 3.9 < x1 < 4.2, "x limits from the data with a margin"
    assert y1 - y0 < 0.6, "not ±1.5 m for a 4 m straight run"
    assert top.get_aspect() == 1.0  # equal aspect: to scale
    assert "aligned" in drift.get_title() and "SE(3)" in drift.get_title()
    wheel = next(line for line in drift.lines if line.get_label() == "wheel")
    y = wheel.get_ydata()
    assert y[0] == pytest.approx(DRIFT_FLOOR_MM)  # the 30 mm start offset is aligned away
    assert y[-1] == pytest.approx(1000 * 0.001 * 39, rel=1e-6)  # what is left is the drift
    assert top.get_legend() is not None and "fallback (4 pairs)" in _texts(fig)
    _png(fig, tmp_path / "trajectories.png")
    aligned = align_first_pose(out.trajectories["wheel"], out.trajectories["gt"])
    assert np.allclose(aligned[0], out.trajectories["gt"][0])
    assert np.isnan(align_first_pose(out.trajectories["wheel"], np.full_like(aligned, np.nan))).all()


def test_refine_pair_errors_shade_fallbacks_in_the_legend_outside_the_axes(tmp_path: Path) -> None:
    from matplotlib.patches import Polygon, Rectangle

    from stages.refine.config import RefineConfig
    from stages.refine.report import pair_errors_figure

    fig = pair_errors_figure(_recording(), RefineConfig(delta_max=6))
    consecutive, gap = fig.axes
    spans = [p for p in consecutive.patches if isinstance(p, Polygon | Rectangle)]
    assert len(spans) == 2, "frames 3-5 are one run, 20 another"
    assert all(p.get_hatch() == "///" and float(p.get_facecolor()[-1]) >= 0.25 for p in spans)
    labels = [t.get_text() for t in consecutive.get_legend().get_texts()]
    assert "fell back to the prior (4 of 39 pairs)" in labels and "wheel" in labels
    assert consecutive.get_legend().get_bbox_to_anchor().x0 > consecutive.get_window_extent().x1 - 1
    assert "fell back" not in " ".join(t.get_text() for t in gap.get_legend().get_texts())
    _png(fig, tmp_path / "pair_errors.png")


# ------------------------------------------------------------------------------------------------ simulate


def test_simulate_preview_has_a_class_key_one_depth_scale_and_frame_indices(tmp_path: Path) -> None:
    from stages.simulate import SimulateConfig
    from stages.simulate.preview import contact_sheet, contact_sheet_figure, depth_range

    rng = np.random.default_rng(0)
    frames: list[dict[str, Any]] = []
    for k, base in ((0, 800), (5, 1200)):  # two frames whose depths differ: one scale must cover both
        depth = (base + rng.integers(0, 100, (48, 64))).astype(np.uint16)
        depth[:4] = 0  # holes
        frames.append(
            {
                "rgb": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                "depth": depth,
                "label": rng.integers(0, 3, (48, 64)).astype(np.uint8),
                "frame": np.array(k),
                "labelled": np.array(k == 0),
            }
        )
    config = SimulateConfig(width=128, height=96, label_every=5)
    fig = contact_sheet_figure(frames, config)
    texts = _texts(fig) + [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    assert {"background", "crop", "weed"} <= set(texts), "a class colour key by name"
    assert "frame 0 (t = 0.00 s)" in texts and "frame 5 (t = 0.33 s)" in texts
    assert "labels published" in texts and "labels not published (published every 5 frames)" in texts
    images = [ax.images[0] for ax in fig.axes if ax.images and ax.images[0].get_cmap().name == "turbo"]
    assert len(images) == 2 and images[0].get_clim() == images[1].get_clim() == depth_range(frames)
    lo, hi = depth_range(frames)
    assert lo < 0.81 and hi > 1.2
    bars = [ax for ax in fig.axes if "one scale" in ax.get_ylabel()]
    assert len(bars) == 1, "one colour bar in metres"
    _png(fig, tmp_path / "sheet.png")
    assert contact_sheet(frames, config, tmp_path / "sub" / "p.png") == str(tmp_path / "sub" / "p.png")


# --------------------------------------------------------------------------------------------------- train


def _dvclive(folder: Path) -> Path:
    """A dvclive folder as train leaves it: validations logged at dvclive steps 2, 5, 8 (optimizer steps 3, 6, 9)."""
    rows = {"train/loss": [1.2, 1.0, 0.9], "val/loss": [1.1, 1.05, 1.07], "val/wiou": [0.10, 0.25, 0.20]}
    for name, values in rows.items():
        tsv = folder / "plots" / "metrics" / f"{name}.tsv"
        tsv.parent.mkdir(parents=True, exist_ok=True)
        key = name.split("/")[-1]
        tsv.write_text(f"step\t{key}\n" + "".join(f"{s}\t{v}\n" for s, v in zip((2, 5, 8), values, strict=True)))
    return folder


def test_curves_name_the_experiment_and_mark_the_best_checkpoint(tmp_path: Path) -> None:
    from stages.train.curves import best_x, curves_figure, plot_curves, read_series

    dvclive = _dvclive(tmp_path / "dvclive")
    series = read_series(dvclive)
    best = {"epoch": 1, "step": 6, "metrics": {"val/wiou": 0.25, "val/loss": 1.05}}
    assert best_x(series, "val/wiou", best) == 5.0
    fig = curves_figure(series, "st-atte-random-refined", 1, "val/wiou", best, "120-step budget")
    title = fig._suptitle.get_text()
    assert "st-atte-random-refined, seed 1" in title and "120-step budget" in title
    right = fig.axes[1]
    star = next(line for line in right.lines if line.get_marker() == "*")
    assert (star.get_xdata()[0], star.get_ydata()[0]) == (5.0, pytest.approx(25.0))
    labels = [t.get_text() for t in right.get_legend().get_texts()]
    assert "best checkpoint: epoch 1, after 6 optimizer steps, wiou 25.0 %" in labels
    assert any(line.get_label() == "best checkpoint" for line in fig.axes[0].lines)
    _png(fig, tmp_path / "curves_fig.png")
    plot_curves(dvclive, "unet-random", 0, "val/wiou", None)  # no best (no validation): curves only
    assert mpimg.imread(dvclive / "plots" / "images" / "curves.png").shape[1] > 500
    plot_curves(tmp_path / "empty", "unet-random", 0, "val/wiou", best)
    assert not (tmp_path / "empty").exists()


@pytest.mark.slow
@pytest.mark.parametrize("models", [1, 3, 6])
def test_qualitative_texts_fit_inside_the_figure(tmp_path: Path, models: int) -> None:
    """No caption or title is cut: every text's extent lies within the figure."""
    from stages.evaluate.figures import qualitative

    rng = np.random.default_rng(0)
    rgb = [rng.random((48, 64, 3)) for _ in range(2)]
    labels = [rng.integers(0, 3, (48, 64)).astype(np.uint8) for _ in range(2)]
    names = ["unet", "deeplabv3", "t-gru", "st-gru", "t-atte", "st-atte"][:models]
    columns = [(m, labels, [0.5, 0.6]) for m in names]
    fig = qualitative(
        tmp_path / "q.png", rgb, labels, ["a #1", "b #2"], columns, [0.4, 0.5], ["bg", "crop", "weed"], "wiou"
    )
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)  # the closed figure's canvas is a bare one
    canvas.draw()
    renderer = canvas.get_renderer()
    box = fig.bbox
    texts = [t for t in fig.findobj(lambda a: a.__class__.__name__ in ("Text", "Annotation")) if t.get_text()]
    assert any("change against UNet" in t.get_text() for t in texts)
    for t in texts:
        extent = t.get_window_extent(renderer)
        assert extent.x0 >= box.x0 - 1 and extent.x1 <= box.x1 + 1, (t.get_text()[:40], extent, box)
        assert extent.y0 >= box.y0 - 1 and extent.y1 <= box.y1 + 1, (t.get_text()[:40], extent, box)


def test_learning_curves_draw_the_seed_mean_and_band_per_experiment(tmp_path: Path) -> None:
    import numpy as np
    from PIL import Image

    from stages.evaluate.figures import TrainingCurve, learning_curves

    steps = list(np.arange(100, 1300, 100, dtype=float))

    def curve(seed: int, rate: float, converged: bool) -> TrainingCurve:
        metric = [0.6 * (1 - np.exp(-s / rate)) + 0.01 * seed for s in steps]
        loss = [1.5 * np.exp(-s / rate) + 0.2 for s in steps]
        return TrainingCurve(seed, (steps, loss), (steps, metric), converged)

    curves = {
        "unet-random": [curve(k, 200.0, True) for k in range(3)],
        "st-atte-random-refined": [curve(k, 2000.0, k != 1) for k in range(3)],
    }
    path = tmp_path / "learning_curves.png"
    learning_curves(path, "glasshouse", "miou", curves)
    image = np.asarray(Image.open(path).convert("L"), dtype=float)
    assert image.shape[0] > 150 and image.shape[1] > 300 and image.std() > 10  # drawn, not blank
    learning_curves(tmp_path / "none.png", "glasshouse", "miou", {})
    assert not (tmp_path / "none.png").exists()
