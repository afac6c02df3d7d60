"""The Blender side of ``hairlook bench peer`` (hairlook.tools.peer): builds the exported scene in Blender and
renders it with Cycles. Run by the peer venv's python, never imported by hairlook:

    python peer_blender.py peer_scene.json

``peer_scene.json`` (hairlook.tools.peer.export_prepared, or a quality sweep's variant of it) names the render
settings, camera, lights, world, meshes and grooms; the ``.npy`` arrays it names lie next to it; ``output`` is
the EXR written. Plain Python for bpy (the PyPI wheel, its own venv): the standard library, numpy, bpy and
mathutils only, nothing of hairlook. The reference cache key of a Cycles reference hashes this file's bytes.
"""

import json
import sys
import time
from pathlib import Path


def main(argv: list[str]) -> None:
    import bpy
    import numpy as np
    from mathutils import Matrix, Vector

    cfg_path = Path(argv[0])
    cfg = json.loads(cfg_path.read_text())
    d = cfg_path.parent
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    c = scene.cycles
    c.device = "CPU"
    r = cfg["render"]
    c.samples = r["spp"]
    c.use_adaptive_sampling = bool(r.get("adaptive", False))   # the equal-samples run: off; the quality sweep: on
    if c.use_adaptive_sampling and r.get("adaptive_threshold"):
        c.adaptive_threshold = r["adaptive_threshold"]
    c.use_denoising = bool(r.get("denoise", False))
    if c.use_denoising:
        import _cycles
        if not _cycles.with_openimagedenoise:
            sys.exit("this Cycles build has no OpenImageDenoise")
        c.denoiser = "OPENIMAGEDENOISE"        # Blender's defaults: albedo + normal guides, accurate prefilter, high
        c.denoising_input_passes = "RGB_ALBEDO_NORMAL"
    for k in ("max_bounces", "diffuse_bounces", "glossy_bounces", "transmission_bounces", "volume_bounces",
              "transparent_max_bounces"):
        setattr(c, k, r["bounces"])
    c.min_light_bounces = 0
    c.min_transparent_bounces = 0
    c.blur_glossy = 0.0
    c.caustics_reflective = True
    c.caustics_refractive = True
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.pixel_filter_type = "BOX"
    c.filter_width = 1.0
    c.seed = r["seed"]
    scene.cycles_curves.shape = "THICK_LINEAR"
    scene.render.resolution_x = r["width"]
    scene.render.resolution_y = r["height"]
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = cfg["output"]

    cam = cfg["camera"]
    cd = bpy.data.cameras.new("camera")
    cd.lens = cam["focal_length_mm"]
    cd.sensor_width = cam["sensor_width_mm"]
    cd.sensor_fit = "HORIZONTAL"
    cd.clip_start = 1e-3
    cd.clip_end = 1e5
    co = bpy.data.objects.new("camera", cd)
    pos, at, up = Vector(cam["position"]), Vector(cam["look_at"]), Vector(cam["up"])
    fwd = (at - pos).normalized()
    right = fwd.cross(up).normalized()
    upv = right.cross(fwd)
    co.matrix_world = Matrix(((right.x, upv.x, -fwd.x, pos.x), (right.y, upv.y, -fwd.y, pos.y),
                              (right.z, upv.z, -fwd.z, pos.z), (0, 0, 0, 1)))
    scene.collection.objects.link(co)
    scene.camera = co

    for lt in cfg["lights"]:
        ld = bpy.data.lights.new(lt["name"], lt["type"])
        for k, v in lt["data"].items():
            setattr(ld, k, v)
        lo = bpy.data.objects.new(lt["name"], ld)
        lo.matrix_world = Matrix(lt["matrix_world"])
        scene.collection.objects.link(lo)

    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    wn = world.node_tree.nodes
    bg = wn["Background"]
    w = cfg["world"]
    if w["type"] == "uniform":
        bg.inputs["Color"].default_value = (*w["color"], 1.0)
    else:
        img = bpy.data.images.load(w["file"])
        img.colorspace_settings.name = w["colorspace"]
        tex = wn.new("ShaderNodeTexEnvironment")
        tex.image = img
        tex.interpolation = w["interpolation"]
        tex.projection = w["projection"]
        tc = wn.new("ShaderNodeTexCoord")
        mp = wn.new("ShaderNodeMapping")
        mp.vector_type = w["mapping"]["vector_type"]
        mp.inputs["Scale"].default_value = w["mapping"]["scale"]
        mp.inputs["Rotation"].default_value = w["mapping"]["rotation"]
        world.node_tree.links.new(tc.outputs["Generated"], mp.inputs["Vector"])
        world.node_tree.links.new(mp.outputs["Vector"], tex.inputs["Vector"])
        color = tex.outputs["Color"]
        if any(abs(t - 1.0) > 0 for t in w["tint"]):
            mul = wn.new("ShaderNodeVectorMath")
            mul.operation = "MULTIPLY"
            mul.inputs[1].default_value = w["tint"]
            world.node_tree.links.new(color, mul.inputs[0])
            color = mul.outputs["Vector"]
        world.node_tree.links.new(color, bg.inputs["Color"])
    bg.inputs["Strength"].default_value = w["strength"]
    scene.world = world

    for i, m in enumerate(cfg["meshes"]):
        p = np.load(d / m["positions"])
        f = np.load(d / m["indices"])
        me = bpy.data.meshes.new(f"mesh{i}")
        me.vertices.add(p.shape[0])
        me.vertices.foreach_set("co", p.ravel())
        me.loops.add(f.size)
        me.loops.foreach_set("vertex_index", f.ravel())
        me.polygons.add(f.shape[0])
        me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
        me.update()
        me.shade_smooth()
        mat = bpy.data.materials.new(f"mesh{i}")
        mat.use_nodes = True
        nt = mat.node_tree
        nt.nodes.clear()
        bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
        bsdf.inputs["Color"].default_value = (*m["albedo"], 1.0)
        bsdf.inputs["Roughness"].default_value = 0.0
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
        me.materials.append(mat)
        ob = bpy.data.objects.new(f"mesh{i}", me)
        scene.collection.objects.link(ob)

    for i, g in enumerate(cfg["grooms"]):
        pts = np.load(d / g["points"])
        rad = np.load(d / g["radius"])
        counts = np.load(d / g["counts"])
        hc = bpy.data.hair_curves.new(f"groom{i}")
        hc.add_curves(counts.tolist())
        hc.set_types(type="POLY")
        hc.position_data.foreach_set("vector", pts.ravel())
        ra = hc.attributes.get("radius") or hc.attributes.new("radius", "FLOAT", "POINT")
        ra.data.foreach_set("value", rad)
        mat = bpy.data.materials.new(f"hair{i}")
        mat.use_nodes = True
        nt = mat.node_tree
        nt.nodes.clear()
        h = nt.nodes.new("ShaderNodeBsdfHairPrincipled")
        h.model = "CHIANG"
        h.parametrization = "MELANIN"
        h.inputs["Melanin"].default_value = g["melanin"]
        h.inputs["Melanin Redness"].default_value = g["redness"]
        h.inputs["Tint"].default_value = (1, 1, 1, 1)
        h.inputs["Roughness"].default_value = g["roughness"]
        h.inputs["Radial Roughness"].default_value = g["radial_roughness"]
        h.inputs["Coat"].default_value = g["coat"]
        h.inputs["IOR"].default_value = g["ior"]
        h.inputs["Offset"].default_value = g["offset"]
        h.inputs["Random Color"].default_value = 0.0
        h.inputs["Random Roughness"].default_value = 0.0
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        nt.links.new(h.outputs["BSDF"], out.inputs["Surface"])
        hc.materials.append(mat)
        ob = bpy.data.objects.new(f"groom{i}", hc)
        scene.collection.objects.link(ob)

    t0 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    print(f"cycles render call: {time.perf_counter() - t0:.3f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
