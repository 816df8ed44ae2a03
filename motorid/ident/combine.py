"""Combining estimates: the paper's mean (:func:`average`) and a weighted :func:`merge`."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy.stats import chi2 as chi2_distribution

from motorid.ident.model import AveragedModel, MergedModel, Model, ModelBatch

__all__ = ["average", "merge"]


def _collect(models: Iterable[Model] | ModelBatch) -> tuple[np.ndarray, Model | ModelBatch,
                                                           list[np.ndarray | None]]:
    if isinstance(models, ModelBatch):
        theta = models.theta[models.ok]
        covs = list(models.covariance[models.ok])
        ref = models
    else:
        items = list(models)
        if not items:
            raise ValueError("models is empty; pass at least one Model")
        for i, m in enumerate(items):
            if not isinstance(m, Model):
                raise ValueError(f"models[{i}] must be a Model, got {type(m).__name__}")
        ref = items[0]
        for i, m in enumerate(items):
            if (m.na, m.nb, m.nk) != (ref.na, ref.nb, ref.nk) or not np.isclose(m.dt, ref.dt):
                raise ValueError(f"models[{i}] has orders (na={m.na}, nb={m.nb}, nk={m.nk}, "
                                 f"dt={m.dt}) unlike models[0] (na={ref.na}, nb={ref.nb}, "
                                 f"nk={ref.nk}, dt={ref.dt}); average models of one structure")
        theta = np.array([m.theta for m in items])
        covs = [m.covariance for m in items]
    if theta.shape[0] == 0:
        raise ValueError("no successful fits to combine")
    return theta, ref, covs


def average(models: Iterable[Model] | ModelBatch) -> AveragedModel:
    """The paper's estimate: the mean of per-experiment parameter vectors.

    Parameters
    ----------
    models : ModelBatch or iterable of Model
        Fits of one structure (failed fits of a batch are left out).

    Returns
    -------
    AveragedModel
        ``theta`` (mean), ``theta_std`` (sample spread, ddof = 1), ``theta_sem``
        (standard error of the mean), ``n``; ``covariance`` is that of the mean.
    """
    theta, ref, _ = _collect(models)
    n = theta.shape[0]
    mean = theta.mean(axis=0)
    if n > 1:
        sample_cov = np.cov(theta, rowvar=False, ddof=1).reshape(theta.shape[1], theta.shape[1])
        std = theta.std(axis=0, ddof=1)
    else:
        sample_cov = np.full((theta.shape[1],) * 2, np.nan)
        std = np.full(theta.shape[1], np.nan)
    return AveragedModel(mean, ref.na, ref.nb, ref.nk, ref.dt, "mean",
                         covariance=sample_cov / n, theta_std_sample=std, n=n)


def merge(models: Iterable[Model] | ModelBatch) -> MergedModel:
    """Covariance-weighted merge ``θ = (Σ P_i⁻¹)⁻¹ Σ P_i⁻¹ θ_i`` with a χ² consistency test.

    Every model needs a covariance. The result's ``chi2``, ``dof`` and ``p_value`` test
    whether the estimates describe one system; ``consistent`` is False below 1 %.
    """
    theta, ref, covs = _collect(models)
    if any(c is None or not np.all(np.isfinite(c)) for c in covs):
        raise ValueError("merge needs every model's covariance; fit with a method that "
                         "estimates it (arx, iv, sriv, oe)")
    p = theta.shape[1]
    infos = np.linalg.inv(np.asarray(covs))
    info = infos.sum(axis=0)
    cov = np.linalg.inv(info)
    mean = cov @ np.einsum("nij,nj->i", infos, theta)
    d = theta - mean
    chi2 = float(np.einsum("ni,nij,nj->", d, infos, d))
    n = theta.shape[0]
    dof = (n - 1) * p
    p_value = float(chi2_distribution.sf(chi2, dof)) if dof > 0 else float("nan")
    return MergedModel(mean, ref.na, ref.nb, ref.nk, ref.dt, "merge", covariance=cov,
                       chi2=chi2, dof=dof, p_value=p_value, n=n)
