"""cvfit: estimate left-ventricle elastances from non-invasive measurements of one heartbeat.

The public API::

    import cvfit
    patient = cvfit.synthesize(cvfit.load_case("healthy"), "D2", seed=0)
    result = cvfit.estimate(patient, cvfit.EstimateConfig())
    result.elastances["E_lv_s"], result.row("E_lv_s").ci95
    patient = cvfit.import_recordings(["pressure.hea", "flows.csv"], cvfit.ImportConfig())
"""

__version__ = "0.2.0"

_API = {
    "estimate": ("cvfit.estimator", "estimate"),
    "EstimateConfig": ("cvfit.estimator", "EstimateConfig"),
    "EstimateResult": ("cvfit.estimator", "EstimateResult"),
    "synthesize": ("cvfit.synth", "synthesize"),
    "recordings": ("cvfit.synth", "recordings"),
    "import_recordings": ("cvfit.recording", "import_recordings"),
    "ImportConfig": ("cvfit.recording", "ImportConfig"),
    "sensitivity": ("cvfit.indices", "run_sensitivity"),
    "load_patient": ("cvfit.schema", "load_patient"),
    "load_case": ("cvfit.schema", "load_case"),
    "Patient": ("cvfit.schema", "Patient"),
    "Case": ("cvfit.schema", "Case"),
}
__all__ = list(_API)


def __getattr__(name):  # the API loads the estimator only when used
    if name in _API:
        import importlib

        mod, attr = _API[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'cvfit' has no attribute {name!r}")
