"""The estimator: ``estimate(patient, config) -> EstimateResult`` (:mod:`.pipeline`).

Modules, imports pointing down: ``problem`` (residuals, Jacobian) <- ``build`` (from a patient
file) <- ``start``, ``methods`` (optimisers) <- ``fit`` (passes, keep-the-lower refit) <- ``refine``
(guards), ``intervals`` <- ``pipeline``; ``config`` and ``result`` are the typed edges.
"""

from .config import EstimateConfig, default_parameters
from .pipeline import estimate
from .result import EstimateResult

__all__ = ["EstimateConfig", "EstimateResult", "default_parameters", "estimate"]
