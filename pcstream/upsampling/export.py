"""Export a training checkpoint to the shipped weights + card, and plot the loss curve."""
from __future__ import annotations

import csv
import json
import math
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

import torch

from pcstream.errors import InputError
from pcstream.extras import require
from pcstream.files import replacing
from pcstream.upsampling.checkpoint import load_checkpoint

__all__ = ["export", "plot_curve", "read_log", "git_commit"]


def read_log(log_csv: Path) -> list[dict[str, str]]:
    """The training log rows (see ``train.LOG_FIELDS``), or [] when there is none."""
    if not log_csv.exists():
        return []
    with log_csv.open() as f:
        return list(csv.DictReader(f))


def plot_curve(log_csv: Path) -> Path | None:
    """Write ``<log>.png``: training loss terms (50-step means) and validation CD by step."""
    rows = read_log(log_csv)
    if not rows:
        return None
    require("matplotlib", "the training curves' picture")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for kind in sorted({r["kind"] for r in rows}):
        sel = [r for r in rows if r["kind"] == kind]
        for i in range(0, len(sel), 50):
            chunk = sel[i:i + 50]
            ax.plot(int(chunk[-1]["step"]), sum(float(r["fidelity"]) for r in chunk) / len(chunk),
                    ".", color="C0" if kind == "chamfer" else "C1")
    ax.plot([], [], ".", color="C0", label="train Chamfer (50-step mean)")
    ax.plot([], [], ".", color="C1", label="train EMD (50-step mean)")
    val = [(int(r["step"]), float(r["val_cd"])) for r in rows if not math.isnan(float(r["val_cd"]))]
    if val:
        ax.plot(*zip(*val), "-o", color="C2", ms=3, label="validation CD")
    ax.set(xlabel="step", ylabel="unit-sphere patch units (squared)", yscale="log", title="PU-Net x4 training")
    ax.legend()
    fig.tight_layout()
    png = log_csv.with_suffix(".png")
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return png


def git_commit() -> str:
    """HEAD of the checkout this module runs from, or "unknown"."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _final(rows: list[dict[str, str]], kind: str, n: int = 50) -> float | None:
    sel = [float(r["fidelity"]) for r in rows if r["kind"] == kind][-n:]
    return sum(sel) / len(sel) if sel else None


def export(checkpoint: Path, weights_dir: Path, *, log_csv: Path, name: str = "punet_x4") -> Path:
    """Write ``weights_dir/<name>.pt`` (float32 state dict) and ``<name>.json`` (the card)."""
    state = load_checkpoint(checkpoint)
    missing = [k for k in ("model", "step", "wall_s", "config") if k not in state]
    if missing or not isinstance(state["model"], dict):
        raise InputError(f"{checkpoint}: not a training checkpoint of pcstream train (no {', '.join(missing) or 'model'})")
    weights_dir.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().to(torch.float32).contiguous() for k, v in state["model"].items()}
    pt = weights_dir / f"{name}.pt"
    with replacing(pt) as fh:
        torch.save(weights, fh)
    rows = [r for r in read_log(log_csv) if int(r["step"]) <= int(state["step"])]
    val = [(int(r["step"]), float(r["val_cd"])) for r in rows if not math.isnan(float(r["val_cd"]))]
    cfg: dict[str, Any] = state["config"]
    card = {
        "model": "PU-Net x4 (Yu et al. 2018), pcstream.upsampling.model.PUNet",
        "parameters": sum(v.numel() for v in weights.values()),
        "steps": state["step"], "wall_s": round(state["wall_s"], 1),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "threads": cfg["train"]["threads"], "torch": torch.__version__},
        "final_train": {"chamfer": _final(rows, "chamfer"), "emd": _final(rows, "emd"),
                        "repulsion": float(rows[-1]["repulsion"]) if rows else None},
        "validation_cd": {"step": val[-1][0], "cd": val[-1][1]} if val else None,
        "git_commit": state.get("git_commit") or git_commit(),
        "data": cfg["data"], "config": cfg["train"], "config_path": cfg.get("config_path"),
    }
    (weights_dir / f"{name}.json").write_text(json.dumps(card, indent=2) + "\n")
    return pt
