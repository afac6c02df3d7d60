"""Batches of jobs made from one job: wedges (every combination of a few settings, wedge.py), turntables (the
camera, a light, the environment map or the lookdev rig orbiting the groom, turntable.py), and their contact
sheets and animations once every job has ended (sheets.py). The API queues them (POST /v1/batches), the worker
pool writes their sheets, ``hairlook wedge`` (hairlook.tools.wedge) renders a wedge locally."""
