"""Train PU-Net ×4 on CPU, resumably: ``python -m pcstream.upsampling.train --config FILE``.

The run lives in ``[train] out_dir`` (under runs/, gitignored): ``checkpoint.pt`` (model,
optimiser, step, wall time, RNG states; written atomically every ``checkpoint_minutes``
and at the end) and the patch cache. The loss curve goes to ``[train] log_csv`` and a PNG
beside it. A rerun with the same config resumes from the checkpoint (``--no-resume`` starts
over); ``--export`` writes the shipped weights and card from the checkpoint and exits.

Loss: ``fidelity_weight·F + repulsion_weight·repulsion`` where F is Chamfer on batches of
``batch`` patches for the first ``warmup_steps`` steps (the exact EMD assignment is ~100×
slower on an untrained, collapsed output) and EMD afterwards on smaller batches of
``emd_batch`` patches, which bounds the assignment cost per step. Both terms always see the
same patches: repulsion alone on a patch pushes its points apart and off the surface (a
first run that took EMD on 8 of 32 patches and repulsion on all 32 lost half its NND-CV
and P2F gains within 200 steps).
Adam (betas 0.9, 0.999, no weight decay) with step decay ``lr·decay^(step // decay_every)``,
computed from the config so that a resumed run follows an edited schedule.
"""
from __future__ import annotations

import argparse
import csv
import math
import time
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pcstream._typing import is_number, is_whole
from pcstream.errors import InputError
from pcstream.files import replacing
from pcstream.upsampling.checkpoint import load_checkpoint
from pcstream.upsampling.data import INPUT_SIZE, PatchSet, load_or_build, sample_batch
from pcstream.upsampling.export import export, git_commit, plot_curve
from pcstream.upsampling.losses import chamfer, emd, repulsion
from pcstream.upsampling.registry import build_model

__all__ = ["train_main", "train", "load_config", "validation_cd", "learning_rate"]

LOG_FIELDS = ["step", "wall_s", "loss", "fidelity", "kind", "repulsion", "lr", "val_cd", "step_s"]


# Each key of a training config: (kind, least value); "files" may be left out (no such source).
_WHOLE, _NUMBER, _TEXT, _FILES, _WHOLES, _NUMBERS = "a whole number", "a number", "a text", "a list of paths", \
    "a list of whole numbers", "a list of numbers"
SCHEMA: dict[str, dict[str, tuple[str, float | None]]] = {
    "data": {"seed": (_WHOLE, None), "meshes": (_FILES, None), "mesh_densities": (_WHOLES, 1), "mesh_patches": (_WHOLE, 0),
             "parts": (_WHOLE, 0), "val_parts": (_WHOLE, 0), "part_densities": (_WHOLES, 1), "part_patches": (_WHOLE, 0),
             "las": (_FILES, None), "las_patches": (_WHOLE, 0), "las_holdout": (_NUMBER, 0)},
    "train": {"model": (_TEXT, None), "ratio": (_WHOLE, 2), "seed": (_WHOLE, None), "threads": (_WHOLE, 1),
              "batch": (_WHOLE, 1), "steps": (_WHOLE, 0), "warmup_steps": (_WHOLE, 0), "emd_batch": (_WHOLE, 1),
              "fidelity_weight": (_NUMBER, 0), "repulsion_weight": (_NUMBER, 0), "lr": (_NUMBER, 0),
              "decay": (_NUMBER, 0), "decay_every": (_WHOLE, 1), "scale": (_NUMBERS, 0), "jitter": (_NUMBER, 0),
              "jitter_clip": (_NUMBER, 0), "val_every": (_WHOLE, 1), "val_patches": (_WHOLE, 1),
              "checkpoint_minutes": (_NUMBER, 0), "out_dir": (_TEXT, None), "log_csv": (_TEXT, None),
              "weights_dir": (_TEXT, None)},
}
_OPTIONAL = {("data", "meshes"), ("data", "las"), ("train", "model")}


def _fits(value: Any, kind: str, least: float | None) -> bool:
    def whole(v: Any) -> bool:
        return is_whole(v) and (least is None or v >= least)

    def number(v: Any) -> bool:
        return is_number(v) and (least is None or v >= least)

    return {_WHOLE: whole, _NUMBER: number, _TEXT: lambda v: isinstance(v, str),
            _FILES: lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
            _WHOLES: lambda v: isinstance(v, list) and all(map(whole, v)),
            _NUMBERS: lambda v: isinstance(v, list) and all(map(number, v))}[kind](value)


def check_config(cfg: Mapping[str, Any], path: str | Path) -> None:
    """:class:`InputError` naming the config file and the first unknown, missing or
    mistyped key (a KeyError deep in training otherwise, or a silently ignored typo)."""
    unknown = sorted(set(cfg) - set(SCHEMA))
    if unknown:
        raise InputError(f"{path}: unknown section [{unknown[0]}]; sections: {', '.join(f'[{s}]' for s in SCHEMA)}")
    for section, keys in SCHEMA.items():
        given = cfg.get(section)
        if not isinstance(given, dict):
            raise InputError(f"{path}: missing section [{section}]")
        unknown = sorted(set(given) - set(keys))
        if unknown:
            raise InputError(f"{path}: [{section}] has no key {unknown[0]!r}; its keys: {', '.join(keys)}")
        for key, (kind, least) in keys.items():
            if key not in given:
                if (section, key) in _OPTIONAL:
                    continue
                raise InputError(f"{path}: [{section}] {key} is missing")
            if not _fits(given[key], kind, least):
                bound = "" if least is None else f" (at least {least:g})"
                raise InputError(f"{path}: [{section}] {key}: expected {kind}{bound}, got {given[key]!r}")


def load_config(path: str | Path) -> dict[str, Any]:
    """Read a TOML config; relative paths in [data] and [train] resolve against its folder."""
    path = Path(path)
    try:
        cfg = tomllib.loads(path.read_text())
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a training config") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read the training config ({err})") from None
    check_config(cfg, path)
    base = path.resolve().parent
    data = cfg["data"]
    for key in ("meshes", "las"):
        data[key] = [str((base / p).resolve()) for p in data.get(key, [])]
    for key in ("out_dir", "log_csv", "weights_dir"):
        cfg["train"][key] = str((base / cfg["train"][key]).resolve())
    cfg["config_path"] = str(path.resolve())
    return cfg


def validation_cd(model: torch.nn.Module, val: PatchSet, *, count: int, seed: int, batch: int) -> float:
    """Mean ``pcstream.metrics.cd`` (squared, both ways, unit-sphere patch units) of the
    output against the 1024-point GT over ``count`` validation patches spread evenly over
    the set (so every held-out source counts), unaugmented, inputs drawn with ``seed``."""
    from pcstream.metrics import cd

    rng = np.random.default_rng(seed)
    chosen = val.gt[np.linspace(0, len(val.gt) - 1, min(count, len(val.gt))).astype(np.int64)]
    scores = []
    with torch.inference_mode():
        for start in range(0, len(chosen), batch):
            target = torch.from_numpy(chosen[start:start + batch])
            keep = np.argsort(rng.random(target.shape[:2]), axis=1)[:, :INPUT_SIZE]
            inputs = torch.from_numpy(np.take_along_axis(chosen[start:start + batch], keep[..., None], axis=1))
            pred = model(inputs).double().numpy()
            scores += [cd(p, g) for p, g in zip(pred, target.double().numpy())]
    return float(np.mean(scores))


def _warming_up(step: int, t: Mapping[str, Any]) -> bool:
    return step < int(t["warmup_steps"])


def _fidelity(step: int, t: Mapping[str, Any], pred: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, str]:
    if _warming_up(step, t):
        return chamfer(pred, gt), "chamfer"
    return emd(pred, gt, workers=int(t["threads"])), "emd"


def _save(path: Path, state: dict[str, Any]) -> None:
    with replacing(path) as fh:
        torch.save(state, fh)


def _truncate_log(path: Path, step: int) -> None:
    """Drop log rows past ``step`` (written after the checkpoint a resumed run starts from)."""
    if not path.exists():
        return
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)


def train(cfg: Mapping[str, Any], *, resume: bool = True) -> Path:
    """Run (or resume) the training described by ``cfg``; returns the checkpoint path."""
    t = cfg["train"]
    torch.set_num_threads(int(t["threads"]))
    out = Path(t["out_dir"])
    log_csv = Path(t["log_csv"])
    ckpt_path = out / "checkpoint.pt"
    model = build_model(str(t.get("model", "punet")), ratio=int(t["ratio"]))
    opt = torch.optim.Adam(model.parameters(), lr=float(t["lr"]), betas=(0.9, 0.999))
    rng = np.random.default_rng(int(t["seed"]))
    torch.manual_seed(int(t["seed"]))
    step, wall = 0, 0.0
    if resume and ckpt_path.exists():  # before the data is built: a bad checkpoint fails at once
        state = load_checkpoint(ckpt_path)
        try:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            rng.bit_generator.state = state["numpy_rng"]
            torch.set_rng_state(state["torch_rng"])
            step, wall = int(state["step"]), float(state["wall_s"])
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise InputError(f"{ckpt_path}: not a checkpoint of this training ({type(err).__name__}: {err}); "
                             "move it away to start over") from None
        _truncate_log(log_csv, step)
    elif log_csv.exists():
        log_csv.unlink()
    train_set, val_set = load_or_build(cfg["data"], out)
    log_csv.parent.mkdir(parents=True, exist_ok=True)
    new_log = not log_csv.exists()
    with log_csv.open("a", newline="") as f:
        writer = csv.DictWriter(f, LOG_FIELDS)
        if new_log:
            writer.writeheader()
        _loop(cfg, model, opt, rng, train_set, val_set, step, wall, writer, f, ckpt_path)
    plot_curve(log_csv)
    return ckpt_path


def learning_rate(step: int, t: Mapping[str, Any]) -> float:
    """Step decay from the config (not from a saved scheduler, so a resumed run follows it)."""
    return float(t["lr"]) * float(t["decay"]) ** (step // int(t["decay_every"]))


def _loop(cfg: Mapping[str, Any], model: torch.nn.Module, opt: torch.optim.Optimizer,
          rng: np.random.Generator, train_set: PatchSet,
          val_set: PatchSet, step: int, wall: float, writer: csv.DictWriter, log: Any, ckpt_path: Path) -> None:
    t = cfg["train"]
    steps, every = int(t["steps"]), float(t["checkpoint_minutes"]) * 60.0
    last_ckpt = time.monotonic()
    start = time.monotonic() - wall
    commit = git_commit()  # of the code this run trains with, recorded in every checkpoint

    def checkpoint() -> None:
        _save(ckpt_path, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                          "numpy_rng": rng.bit_generator.state,
                          "torch_rng": torch.get_rng_state(), "step": step,
                          "wall_s": time.monotonic() - start, "config": dict(cfg), "git_commit": commit})
        plot_curve(Path(t["log_csv"]))

    while step < steps:
        tic = time.monotonic()
        model.train()
        batch = int(t["batch"] if _warming_up(step, t) else t["emd_batch"])
        inputs, target = sample_batch(train_set.gt, rng, batch=batch,
                                      scale=tuple(t["scale"]), jitter=float(t["jitter"]),
                                      jitter_clip=float(t["jitter_clip"]))
        pred = model(inputs)
        fid, kind = _fidelity(step, t, pred, target)
        rep = repulsion(pred)
        loss = float(t["fidelity_weight"]) * fid + float(t["repulsion_weight"]) * rep
        lr = learning_rate(step, t)
        for g in opt.param_groups:
            g["lr"] = lr
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        val_cd = math.nan
        if step % int(t["val_every"]) == 0 or step == steps:
            model.eval()
            val_cd = validation_cd(model, val_set, count=int(t["val_patches"]), seed=0, batch=int(t["batch"]))
        writer.writerow({"step": step, "wall_s": f"{time.monotonic() - start:.1f}", "loss": f"{float(loss.detach()):.6g}",
                         "fidelity": f"{float(fid.detach()):.6g}", "kind": kind, "repulsion": f"{float(rep.detach()):.6g}",
                         "lr": f"{lr:.3g}", "val_cd": f"{val_cd:.6g}",
                         "step_s": f"{time.monotonic() - tic:.3f}"})
        log.flush()
        if time.monotonic() - last_ckpt >= every or step == steps:
            checkpoint()
            last_ckpt = time.monotonic()


def train_main(config_path: str, *, resume: bool = True, export_only: bool = False) -> None:
    """Entry point for ``pcstream train --config FILE``: train (resuming), then export."""
    cfg = load_config(config_path)
    ckpt = Path(cfg["train"]["out_dir"]) / "checkpoint.pt"
    if not export_only:
        ckpt = train(cfg, resume=resume)
    export(ckpt, Path(cfg["train"]["weights_dir"]), log_csv=Path(cfg["train"]["log_csv"]))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m pcstream.upsampling.train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="training config TOML (e.g. configs/train_punet.toml)")
    parser.add_argument("--no-resume", dest="resume", action="store_false", help="start over, ignoring a checkpoint")
    parser.add_argument("--export", dest="export_only", action="store_true",
                        help="only export weights + card from the latest checkpoint")
    args = parser.parse_args(argv)
    train_main(args.config, resume=args.resume, export_only=args.export_only)


if __name__ == "__main__":
    main()
