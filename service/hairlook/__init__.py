"""hairlook: headless hair path-tracing render service (Python side)."""

__version__ = "0.1.0"
