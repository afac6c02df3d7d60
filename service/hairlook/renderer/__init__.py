"""The one place that runs the renderer binary ``hairpt``: finding it, running it with progress, time limits and
cancellation, typing its failures, reading its device list, and ``render_job`` (prepare, render, denoise,
previews) that the CLI, the tools and the service workers all call."""

from hairlook.renderer.devices import Device, DeviceList, list_devices
from hairlook.renderer.errors import RendererNotFound, RenderFailed
from hairlook.renderer.locate import find_hairpt, require_hairpt
from hairlook.renderer.process import HairptRun, Preview, Progress, run_hairpt
from hairlook.renderer.render import RenderResult, render_job
from hairlook.renderer.session import RendererSession

__all__ = ["Device", "DeviceList", "HairptRun", "Preview", "Progress", "RenderFailed", "RenderResult", "RendererNotFound", "RendererSession",
           "find_hairpt", "list_devices", "render_job", "require_hairpt", "run_hairpt"]
