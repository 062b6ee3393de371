"""What TPDn decided and why: its fitted histograms, polynomials and thresholds as JSON and
a PNG (matplotlib, Agg backend, imported only here)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pcstream._typing import PathLikeStr
from pcstream.denoising.threshold import DEGREES, ThresholdFit, Thresholds
from pcstream.denoising.tpdn import soft_centre
from pcstream.extras import require

__all__ = ["fit_to_dict", "thresholds_to_dict", "write_explanation"]

_UNITS = {"angle": "median dihedral angle of incident triangles (degrees)",
          "size": "normalised patch size log2((r / s)^2), s the expected spacing"}


def fit_to_dict(fit: ThresholdFit) -> dict[str, Any]:
    """A JSON-ready dict of one feature's fit (arrays as lists, AICs by degree)."""
    return {"edges": fit.edges.tolist(), "counts": fit.counts.tolist(), "range": [fit.lo, fit.hi],
            "degree": fit.degree, "coefficients": fit.coefficients.tolist(),
            "aic": {str(d): (None if not np.isfinite(a) else float(a)) for d, a in zip(DEGREES, fit.aics)},
            "mode": fit.mode, "inflection": None if fit.fallback else fit.threshold, "threshold": fit.threshold,
            "spread": fit.spread, "soft_centre": soft_centre(fit), "fallback": fit.fallback,
            "samples": int(fit.counts.sum())}


def thresholds_to_dict(thresholds: Thresholds) -> dict[str, Any]:
    """Both features' fits by name (None for a feature that was not fitted)."""
    return {name: (None if fit is None else fit_to_dict(fit) | {"feature": _UNITS[name]})
            for name, fit in zip(Thresholds._fields, thresholds)}


def _best(fit: ThresholdFit) -> int:
    """The degree the AIC would choose."""
    return DEGREES[int(np.argmin(fit.aics))]


def write_explanation(thresholds: Thresholds, prefix: PathLikeStr, *, title: str = "TPDn") -> tuple[Path, Path]:
    """Write ``<prefix>.json`` (per feature: histogram, polynomial, AICs, mode, inflection,
    threshold, soft-threshold centre) and ``<prefix>.png`` (histograms with the fitted
    polynomial and those three lines); returns both paths."""
    require("matplotlib", "--explain's pictures")
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    base = Path(prefix)
    base.parent.mkdir(parents=True, exist_ok=True)
    # appended, not with_suffix: a prefix like "frame_142255.814212" keeps its dot
    json_path, png_path = base.with_name(base.name + ".json"), base.with_name(base.name + ".png")
    json_path.write_text(json.dumps(thresholds_to_dict(thresholds), indent=1))
    fig, axes = plt.subplots(1, len(Thresholds._fields), figsize=(12, 4.5))
    for ax, name, fit in zip(np.atleast_1d(axes), Thresholds._fields, thresholds):
        ax.set_xlabel(_UNITS[name])
        ax.set_ylabel("points per bin")
        if fit is None:
            ax.set_title(f"{name}: not fitted (too few samples)")
            continue
        centres = 0.5 * (fit.edges[:-1] + fit.edges[1:])
        ax.bar(centres, fit.counts, width=np.diff(fit.edges), color="0.8", label=f"histogram ({len(fit.counts)} bins)")
        if fit.degree:
            poly = np.polynomial.Polynomial(fit.coefficients, domain=[fit.lo, fit.hi])
            x = np.linspace(fit.lo, fit.hi, 400)
            ax.plot(x, poly(x), color="C0", label=f"degree-{fit.degree} fit (min AIC)" if fit.degree == _best(fit)
                    else f"degree-{fit.degree} fit (forced)")
        marks = [(fit.mode, ":", "mode"), (fit.threshold, "--", "mode + 2 MAD (no inflection)" if fit.fallback
                                             else "inflection f'' = 0"), (soft_centre(fit), "-", "p = 0.5")]
        for value, style, label in marks:
            ax.axvline(value, color="C3", linestyle=style, label=f"{label}: {value:.3g}")
        ax.set_ylim(bottom=0, top=1.15 * fit.counts.max())
        ax.set_title(f"{name}: {fit.counts.sum():,} points, noise probability 0.5 at {soft_centre(fit):.3g}")
        ax.legend(fontsize=8, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return json_path, png_path
