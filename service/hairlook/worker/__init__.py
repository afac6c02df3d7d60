"""Workers: claim jobs from the store and render them through hairlook.renderer.render_job.

embedded.py: the pool ``hairlook serve`` runs in the API's process (a thread per device, leases, a reaper).
"""

from hairlook.worker.embedded import DeviceSlot, WorkerPool, data_dirs, discover_devices, service_policy

__all__ = ["DeviceSlot", "WorkerPool", "data_dirs", "discover_devices", "service_policy"]
