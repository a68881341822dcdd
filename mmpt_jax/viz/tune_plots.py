"""The picture of ``mmpt tune``: the loss curve (docs/tuning.md, "Outputs").

Legend. The history is the tuning run's list of rows (plain dicts), one per
iteration: ``iteration``, ``train_loss`` (``None`` before the first step),
``val_loss`` (``None`` where the validation set was not evaluated) and, where
it was, the weighted validation terms ``val.<term>``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mmpt_jax.common.atomic import atomic_path


def loss_curve(history: list[dict], terms: Sequence[str], path: Path) -> None:
    """Training loss per iteration and validation loss where evaluated (left);
    the validation loss's weighted ``terms`` (right). Written atomically as PNG,
    in a look of its own (matplotlib's defaults, ``tight_layout``, 120 dpi), not
    that of :mod:`mmpt_jax.viz.style`."""
    fig = Figure(figsize=(10.0, 3.6))
    FigureCanvasAgg(fig)
    ax, ax2 = fig.subplots(1, 2)
    it = [h["iteration"] for h in history if h["train_loss"] is not None]
    ax.plot(
        it,
        [h["train_loss"] for h in history if h["train_loss"] is not None],
        label="training batch",
    )
    val = [h for h in history if h["val_loss"] is not None]
    ax.plot([h["iteration"] for h in val], [h["val_loss"] for h in val], "o-", label="validation")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend()
    for k in terms:
        if val and val[0].get(f"val.{k}") is not None:
            ax2.plot([h["iteration"] for h in val], [h[f"val.{k}"] for h in val], "o-", label=k)
    ax2.set_xlabel("iteration")
    ax2.set_ylabel("weighted term (validation)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize="small")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
