"""Every Vulkan physical device's extension list and memory heaps and types, through the loader (ctypes).

Run on a GPU machine next to `hairpt devices --json`: the driver's whole extension list (which hairpt does not
print) and whether a host-visible device-local memory type exists (resizable BAR), as JSON on stdout.
"""

from __future__ import annotations

import ctypes as C
import json
import sys

FLAGS = {1: "DEVICE_LOCAL", 2: "HOST_VISIBLE", 4: "HOST_COHERENT", 8: "HOST_CACHED", 16: "LAZY", 32: "PROTECTED"}


class AppInfo(C.Structure):
    _fields_ = [("sType", C.c_int), ("pNext", C.c_void_p), ("app", C.c_char_p), ("appv", C.c_uint32),
                ("eng", C.c_char_p), ("engv", C.c_uint32), ("api", C.c_uint32)]


class InstInfo(C.Structure):
    _fields_ = [("sType", C.c_int), ("pNext", C.c_void_p), ("flags", C.c_uint32), ("app", C.POINTER(AppInfo)),
                ("nl", C.c_uint32), ("l", C.c_void_p), ("ne", C.c_uint32), ("e", C.c_void_p)]


class Ext(C.Structure):
    _fields_ = [("name", C.c_char * 256), ("ver", C.c_uint32)]


class MemType(C.Structure):
    _fields_ = [("flags", C.c_uint32), ("heap", C.c_uint32)]


class MemHeap(C.Structure):
    _fields_ = [("size", C.c_uint64), ("flags", C.c_uint32)]


class MemProps(C.Structure):
    _fields_ = [("nt", C.c_uint32), ("types", MemType * 32), ("nh", C.c_uint32), ("heaps", MemHeap * 16)]


def main() -> int:
    vk = C.CDLL("libvulkan.so.1")
    app = AppInfo(0, None, b"vkinfo", 1, b"none", 1, (1 << 22) | (3 << 12))   # VK_STRUCTURE_TYPE_APPLICATION_INFO
    ci = InstInfo(1, None, 0, C.pointer(app), 0, None, 0, None)               # ..._INSTANCE_CREATE_INFO
    inst = C.c_void_p()
    if vk.vkCreateInstance(C.byref(ci), None, C.byref(inst)) != 0:
        print("vkCreateInstance failed", file=sys.stderr)
        return 1
    n = C.c_uint32(0)
    vk.vkEnumeratePhysicalDevices(inst, C.byref(n), None)
    pds = (C.c_void_p * n.value)()
    vk.vkEnumeratePhysicalDevices(inst, C.byref(n), pds)
    out = []
    for pd in pds:
        props = (C.c_uint8 * 4096)()       # VkPhysicalDeviceProperties: deviceName at byte 20
        vk.vkGetPhysicalDeviceProperties(C.c_void_p(pd), props)
        name = bytes(props)[20:276].split(b"\0")[0].decode()
        ne = C.c_uint32(0)
        vk.vkEnumerateDeviceExtensionProperties(C.c_void_p(pd), None, C.byref(ne), None)
        exts = (Ext * ne.value)()
        vk.vkEnumerateDeviceExtensionProperties(C.c_void_p(pd), None, C.byref(ne), exts)
        mp = MemProps()
        vk.vkGetPhysicalDeviceMemoryProperties(C.c_void_p(pd), C.byref(mp))
        out.append({
            "name": name,
            "extensions": sorted(f"{e.name.decode()} v{e.ver}" for e in exts),
            "heaps": [{"size": mp.heaps[i].size, "device_local": bool(mp.heaps[i].flags & 1)} for i in range(mp.nh)],
            "types": [{"heap": mp.types[i].heap, "flags": [v for k, v in FLAGS.items() if mp.types[i].flags & k]}
                      for i in range(mp.nt)],
        })
    json.dump(out, sys.stdout, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
