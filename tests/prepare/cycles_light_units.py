"""Blender Cycles' light units, measured (a bpy script: ``python cycles_light_units.py OUT_DIR RESULT.json SPP``
with the peer venv's python, tests/prepare/test_cycles_light_units.py runs it).

Each scene is a 200 m diffuse plane of albedo 0.5 at z = 0 (Diffuse BSDF, roughness 0), a black world, one light
above the plane's centre and an orthographic camera 0.01 m wide looking straight down at that centre (so every
pixel sees the same point), 32 x 32 pixels, view transform Standard, no denoising, no adaptive sampling, one
bounce. The outgoing radiance of the plane is E * albedo / pi, so each render gives the irradiance E there (and,
for an area light, its radiance L = E / G with G the integral of cos cos / r^2 over the light, done numerically
here). Nothing here knows hairlook's formulas: the results are raw measurements, written as JSON.
"""

import json
import math
import sys

import bpy
import numpy as np

ALBEDO = 0.5
HEIGHT = 2.0
POWER = 100.0


def reset(samples):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = samples
    sc.cycles.use_denoising = False
    sc.cycles.use_adaptive_sampling = False
    sc.cycles.max_bounces = 1
    sc.cycles.diffuse_bounces = 1
    sc.cycles.sample_clamp_direct = 0.0
    sc.cycles.sample_clamp_indirect = 0.0
    sc.render.resolution_x = sc.render.resolution_y = 32
    sc.render.resolution_percentage = 100
    sc.view_settings.view_transform = "Standard"
    sc.view_settings.look = "None"
    sc.view_settings.exposure = 0.0
    sc.view_settings.gamma = 1.0
    sc.render.image_settings.file_format = "OPEN_EXR"
    sc.render.image_settings.color_depth = "32"
    world = bpy.data.worlds.new("world")
    sc.world = world
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    bpy.ops.mesh.primitive_plane_add(size=200.0, location=(0.0, 0.0, 0.0))
    plane = bpy.context.object
    plane.data.materials.append(_material("ShaderNodeBsdfDiffuse", Color=(ALBEDO, ALBEDO, ALBEDO, 1.0),
                                          Roughness=0.0))
    cam = bpy.data.cameras.new("camera")
    cam.type = "ORTHO"
    cam.ortho_scale = 0.01
    obj = bpy.data.objects.new("camera", cam)
    obj.location = (0.0, 0.0, 0.5)
    sc.collection.objects.link(obj)
    sc.camera = obj
    return sc


def _material(node_type, **inputs):
    mat = bpy.data.materials.new(node_type)
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    node = nt.nodes.new(node_type)
    for k, v in inputs.items():
        node.inputs[k].default_value = v
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(node.outputs[0], out.inputs["Surface"])
    return mat


def light(sc, kind, energy, rotation=(0.0, 0.0, 0.0), **props):
    data = bpy.data.lights.new(kind, kind)
    data.energy = energy
    for k, v in props.items():
        setattr(data, k, v)
    obj = bpy.data.objects.new(kind, data)
    obj.location = (0.0, 0.0, HEIGHT)
    obj.rotation_euler = rotation
    obj.visible_camera = False
    sc.collection.objects.link(obj)
    return obj


def irradiance(sc, out_dir, name):
    """E at the plane's centre from the mean pixel (and the standard error of that mean, in E)."""
    sc.render.filepath = f"{out_dir}/{name}.exr"
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(sc.render.filepath)
    px = np.array(img.pixels[:], dtype=np.float64).reshape(-1, 4)[:, 0]
    k = math.pi / ALBEDO
    return float(px.mean() * k), float(px.std() / math.sqrt(px.size) * k)


def rect_geometry(w, h, dist, n=2001):
    """G = integral of cos cos / r^2 over a w x h rectangle parallel to the receiver, centred above it."""
    xs = (np.arange(n) + 0.5) / n * w - w / 2
    ys = (np.arange(n) + 0.5) / n * h - h / 2
    x, y = np.meshgrid(xs, ys)
    r2 = x * x + y * y + dist * dist
    return float((dist * dist / (r2 * r2)).sum() * (w / n) * (h / n))


def main(out_dir, result_path, samples):
    res = {"albedo": ALBEDO, "height": HEIGHT, "power": POWER, "samples": samples}
    sc = reset(samples)
    light(sc, "POINT", POWER, shadow_soft_size=0.0, use_soft_falloff=False)
    res["point"] = irradiance(sc, out_dir, "point")
    for soft in (False, True):
        sc = reset(samples)
        light(sc, "POINT", POWER, shadow_soft_size=0.5, use_soft_falloff=soft)
        res[f"sphere_r0.5_soft_falloff_{str(soft).lower()}"] = irradiance(sc, out_dir, f"sphere{int(soft)}")
    res["area"] = []
    for w, h in ((0.5, 0.5), (0.8, 0.3), (2.0, 1.0)):
        sc = reset(samples)
        light(sc, "AREA", POWER, shape="RECTANGLE", size=w, size_y=h)   # faces -z (down) unrotated
        e, se = irradiance(sc, out_dir, f"area_{w}x{h}")
        g = rect_geometry(w, h, HEIGHT)
        res["area"].append({"size": [w, h], "E": e, "se": se, "G": g, "L": e / g})
    sc = reset(samples)
    light(sc, "AREA", POWER, rotation=(math.pi, 0.0, 0.0), shape="RECTANGLE", size=0.5, size_y=0.5)
    res["area_back"] = irradiance(sc, out_dir, "area_back")
    res["emissive_quad"] = []
    for flip in (False, True):   # a 0.5 m quad with Emission strength 10, its front down, then up
        sc = reset(samples)
        bpy.ops.mesh.primitive_plane_add(size=0.5, location=(0.0, 0.0, HEIGHT))
        quad = bpy.context.object
        quad.visible_camera = False
        if flip:
            quad.rotation_euler = (math.pi, 0.0, 0.0)
        quad.data.materials.append(_material("ShaderNodeEmission", Strength=10.0))
        e, se = irradiance(sc, out_dir, f"quad{int(flip)}")
        res["emissive_quad"].append({"strength": 10.0, "flipped": flip, "L": e / rect_geometry(0.5, 0.5, HEIGHT)})
    for deg in (0.0, 60.0):
        sc = reset(samples)
        light(sc, "SUN", 3.0, rotation=(math.radians(deg), 0.0, 0.0), angle=0.0)
        res[f"sun_strength3_at_{deg:g}deg"] = irradiance(sc, out_dir, f"sun{deg:g}")
    sc = reset(samples)   # Background strength 2 x a constant 0.25 lat-long image
    img = bpy.data.images.new("env", 64, 32, float_buffer=True)
    img.pixels[:] = [0.25, 0.25, 0.25, 1.0] * (64 * 32)
    nt = sc.world.node_tree
    tex = nt.nodes.new("ShaderNodeTexEnvironment")
    tex.image = img
    bg = nt.nodes["Background"]
    bg.inputs["Strength"].default_value = 2.0
    nt.links.new(tex.outputs["Color"], bg.inputs["Color"])
    e, se = irradiance(sc, out_dir, "world")
    res["world_strength2_map0.25"] = {"E": e, "se": se, "radiance": e / math.pi}
    with open(result_path, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    main(argv[0], argv[1], int(argv[2]) if len(argv) > 2 else 128)
