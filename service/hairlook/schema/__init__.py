"""The job contract: the pydantic job models (job.py) and groom / mesh source strings (sources.py); the prepared
scene contract hairpt reads (scene.py). Imports nothing else of the package."""
