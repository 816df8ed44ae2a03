"""Identification core: ARX, the paper's averaging, and estimators that reach the CRB.

Public API::

    Experiment(u, y, dt, t=None, at_rest=True)   # at_rest=False: initial state estimated
    fit(experiments, method=DEFAULT_METHOD, na=2, nb=2, nk=1) -> Model      # pooled
    fit_each(experiments, method="arx", na=2, nb=2, nk=1) -> ModelBatch     # batched
    average(models) -> AveragedModel          # the paper's mean, with spread
    merge(models) -> MergedModel              # covariance-weighted, χ² consistency
    RecursiveLeastSquares(na, nb, nk, forgetting=1.0)
    fit_physical(experiments, structure=Structure(...), known={...}) -> PhysicalModel

``theta = [a1 … a_na, b1 … b_nb]`` for
``y_k + a1 y_{k−1} + … = b1 u_{k−nk} + … + b_nb u_{k−nk−nb+1}``. Every :class:`Model` says
whether its estimator converged, in how many iterations, and its cost over the noise
estimate (``converged``, ``iterations``, ``cost_ratio``). See also
:mod:`motorid.ident.metrics`, :mod:`motorid.ident.crb`, :mod:`motorid.ident.validation`,
:mod:`motorid.ident.diagnostics` and :mod:`motorid.ident.study`.
"""

from motorid.ident.combine import average, merge
from motorid.ident.errors import DegenerateFit, PoorExcitation
from motorid.ident.estimate import DEFAULT_METHOD, METHODS, fit, fit_each
from motorid.ident.experiment import Experiment
from motorid.ident.model import AveragedModel, MergedModel, Model, ModelBatch
from motorid.ident.physical import PhysicalModel, Structure, fit_physical
from motorid.ident.rls import RecursiveLeastSquares

__all__ = [
    "Experiment", "Model", "ModelBatch", "AveragedModel", "MergedModel",
    "fit", "fit_each", "average", "merge", "RecursiveLeastSquares",
    "DEFAULT_METHOD", "METHODS", "PoorExcitation", "DegenerateFit",
    "fit_physical", "PhysicalModel", "Structure",
]
