"""Scene preparation: a validated job to scene.json + raw arrays (pipeline.py), with LOD, skinning, mesh animation,
materials and the BVH input order."""

from hairlook.prepare.pipeline import prepare, prepare_job

__all__ = ["prepare", "prepare_job"]
