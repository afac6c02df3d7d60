"""Render quality against time: the quality knobs of a job (knobs.py), the error measures and the Pareto front
(metrics.py), the renderer fingerprint of cached references (fingerprint.py), the render-time model per device
class (cost_model.py), the time-budget choice (budget.py) and the benchmark regression rule (regression.py).
Pure: no store, no renderer process; the drivers that render (``hairlook trade``, ``hairlook bench``) are in
hairlook.tools."""
