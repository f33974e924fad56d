"""The report pictures explain themselves (issue 17, item 10): each plotting function returns its matplotlib Figure,
whose texts, legend labels and axis limits are checked here before it is saved as a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import pytest

from stages.evaluate.figures import table1_bars, table1_figure
from stages.evaluate.tables import Bootstrap, Evaluation, Tables, Unit, markdown, select, training_note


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
    boot = Bootstrap(images, 200, 0, 0.95, "wiou")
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
