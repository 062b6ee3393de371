"""Denoising: TPDn (triangulation-based, parameter-free), feature-preserving smoothing
(:mod:`pcstream.denoising.smooth`, also ``pcstream.smooth``), and the SOR / radius baselines.

Stage declarations live in :mod:`pcstream.denoising.stage` (imported by the engine by name).
"""
from __future__ import annotations

from pcstream.denoising.outliers import radius_outlier, sor
from pcstream.denoising.threshold import Histograms, ThresholdFit, Thresholds
from pcstream.denoising.tpdn import DenoiseResult, denoise, tpdn_partial


__all__ = ["denoise", "tpdn_partial", "DenoiseResult", "Histograms", "Thresholds", "ThresholdFit", "sor",
           "radius_outlier"]
