"""``hairpt devices --json``: the Vulkan devices of this host, as one typed document (docs/RENDERER.md)."""

from __future__ import annotations

import json
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from hairlook.renderer.errors import RenderFailed
from hairlook.renderer.process import run_hairpt

DEVICES_VERSION = 1


class Driver(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    info: str
    id: int


class Device(BaseModel):
    # New fields hairpt adds later are kept (extra="allow"); the ones below are the contract.
    model_config = ConfigDict(extra="allow")
    index: int
    uuid: str               # stable across hosts and reboots (indices are not): what a worker should name
    name: str
    type: str               # discrete, integrated, virtual, cpu, other
    backend: str            # nvidia, lavapipe, ...
    driver: Driver
    api_version: str
    ray_tracing_pipeline: bool
    ray_query: bool
    native_lss: bool        # VK_NV_ray_tracing_linear_swept_spheres usable
    can_trace: bool
    reason: str | None = None   # why it cannot trace, when it cannot
    selected: bool
    memory: dict[str, int]
    limits: dict[str, Any]         # Vulkan limits a frame is checked against (docs/RENDERER.md)


class DeviceList(BaseModel):
    model_config = ConfigDict(extra="allow")
    version: int
    selected: int | None
    devices: list[Device]

    def chosen(self) -> Device | None:
        """The device hairpt picks by default (or the one --device named)."""
        return next((d for d in self.devices if d.selected), None)

    def find(self, device: int | str | None) -> Device | None:
        if device is None:
            return self.chosen()
        for d in self.devices:
            if str(d.index) == str(device) or d.uuid == str(device).lower():
                return d
        return None


def parse_devices(text: str) -> DeviceList:
    try:
        data = DeviceList.model_validate(json.loads(text))
    except (json.JSONDecodeError, ValidationError) as e:
        raise RenderFailed("protocol", f"hairpt devices --json printed an unexpected document: {e}") from None
    if data.version != DEVICES_VERSION:
        raise RenderFailed("protocol", f"hairpt devices --json version {data.version}; this hairlook reads "
                                       f"version {DEVICES_VERSION}")
    return data


def list_devices(exe: str | None = None, device: int | str | None = None) -> DeviceList:
    """Run ``hairpt devices --json [--device D]``. Raises RendererNotFound / RenderFailed."""
    args = ["devices", "--json"]
    run = run_hairpt(args, exe=exe, device=device, capture_stdout=True)
    return parse_devices(run.stdout)
