"""Render a :class:`~pipeline.synth.scene.SceneSpec` with Blender's Cycles (CPU) and write NOCS files.

``bpy`` is process-global state, so this module is imported by the generator's worker
processes only (each one runs ``import bpy`` itself, lazily in :class:`Renderer`).

Two renders per image, on the same Blender scene:

1. **RGB**: Principled materials, sun/point lights, ``Standard`` view transform,
   ``samples`` paths per pixel, OpenImageDenoise on the CPU, 8-bit PNG (Blender writes a BMP,
   OpenCV encodes the PNG: cheaper than Blender's PNG writer).
2. **Data**: every object gets one emission material whose colour is its mesh-local
   coordinate + 0.5 (meshes are stored in the normalised NOCS frame, the object scale is the
   metric diagonal, so the colour *is* the NOCS coordinate + 0.5), ``Raw`` view transform,
   1 sample with ``filter_width = 0.01`` (every sample at the pixel centre: no blending across
   edges), no bounces, 32-bit float EXR; the object pass index rides on the red channel and
   depth is computed from the rendered surface points (see :meth:`Renderer.render_data`).
"""
from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass

import OpenImageIO as oiio
import cv2
import numpy as np

from lapose.blender.camera import apply_intrinsics
from lapose.blender.mesh import mesh_from_triangles
from lapose.formats import nocs_dataset as nd
from lapose.geometry.axes import blender_camera_matrix_world, invert_rigid
from lapose.geometry.boxes import mask_to_bbox

from .appearance import apply_camera_effects, srgb_to_linear as _srgb_to_linear
from .scene import HANDLE_OFFSET, ObjectSpec, SceneSpec

#: Depth values beyond this (metres) are Cycles' "no hit" and become 0.
MAX_DEPTH_M = 100.0
#: Side of the square table (metres).
TABLE_SIZE_M = 8.0


@dataclass(frozen=True)
class RenderConfig:
    """Render quality and performance knobs."""

    samples: int = 2  # the "balanced" preset
    denoise: bool = True
    #: OpenImageDenoise quality: 'HIGH', 'BALANCED' or 'FAST'.
    denoiser_quality: str = "BALANCED"
    max_bounces: int = 3
    #: Cycles threads of this process (0 = all cores).
    threads: int = 1
    #: OpenCV PNG compression level (0..9) of the colour image (1: fast; 9: about 5 % smaller, slower).
    color_png_level: int = 1
    #: OpenCV PNG compression level (0..9) of the coord/mask/depth images.
    data_png_level: int = 3
    #: Instances with fewer visible pixels are left out of the label (as the NOCS preparation does).
    min_label_pixels: int = 64
    #: Base Cycles seed (each image adds its index, so noise patterns differ between images).
    seed: int = 0

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ValueError(f"samples must be >= 1, got {self.samples}")
        if self.denoiser_quality not in ("HIGH", "BALANCED", "FAST"):
            raise ValueError(f"denoiser_quality must be HIGH, BALANCED or FAST, got {self.denoiser_quality!r}")
        if self.threads < 0:
            raise ValueError("threads must be >= 0")
        for name in ("color_png_level", "data_png_level"):
            if not 0 <= getattr(self, name) <= 9:
                raise ValueError(f"{name} must be in 0..9, got {getattr(self, name)}")


#: Named speed/quality trade-offs of the colour render (``lapose data generate --quality``);
#: docs/benchmarks.md has their measured cost and PSNR.
RENDER_PRESETS: dict[str, dict] = {
    "fast": {"samples": 1, "denoiser_quality": "FAST", "max_bounces": 1},
    "balanced": {"samples": 2, "denoiser_quality": "BALANCED", "max_bounces": 3},
    "high": {"samples": 8, "denoiser_quality": "HIGH", "max_bounces": 4},
}


def render_preset(name: str, **overrides) -> "RenderConfig":
    """A :class:`RenderConfig` from a preset name, with explicit overrides (None values ignored)."""
    if name not in RENDER_PRESETS:
        raise ValueError(f"unknown render quality {name!r}: expected one of {', '.join(RENDER_PRESETS)}")
    values = {**RENDER_PRESETS[name], **{k: v for k, v in overrides.items() if v is not None}}
    return RenderConfig(**values)


@dataclass
class RenderedImage:
    """What one render produced, in memory (all arrays full resolution)."""

    nocs: np.ndarray       # (H, W, 3) float32, NOCS coordinate (x − 0.5 removed) where index > 0
    index: np.ndarray      # (H, W) int32 object-index pass (0 = table/background)
    depth: np.ndarray      # (H, W) float32 z-depth in metres, 0 where nothing was hit
    seconds: dict


class Renderer:
    """One Blender scene in this process; build it from a :class:`SceneSpec`, then render views of it."""

    def __init__(self, config: RenderConfig, staging_dir: str):
        import bpy  # noqa: PLC0415 - only worker processes import Blender

        self.bpy = bpy
        self.config = config
        self.staging_dir = staging_dir
        os.makedirs(staging_dir, exist_ok=True)
        self.scene_spec: SceneSpec | None = None

    # ----------------------------------------------------------------------------------
    # Scene construction
    # ----------------------------------------------------------------------------------
    def build(self, spec: SceneSpec) -> None:
        """Replace the Blender scene with ``spec`` (factory-empty file, then meshes, materials, lights)."""
        bpy = self.bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        self.scene_spec = spec
        scene = bpy.context.scene
        self.scene = scene
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.render.threads_mode = "FIXED" if self.config.threads else "AUTO"
        if self.config.threads:
            scene.render.threads = self.config.threads
        scene.render.use_persistent_data = True
        scene.cycles.seed = int(self.config.seed)
        scene.cycles.use_animated_seed = False
        scene.render.use_file_extension = False
        self._camera(spec)
        self._world(spec)
        self._table(spec)
        for light in spec.lights:
            self._light(light)
        self.nocs_material = self._nocs_material()
        self.aux_material = self._aux_material()
        for obj in spec.objects:
            self._object(obj)

    def _camera(self, spec: SceneSpec) -> None:
        bpy = self.bpy
        cam_data = bpy.data.cameras.new("camera")
        apply_intrinsics(self.scene.render, cam_data, spec.intrinsics, clip_end=50.0)
        cam = bpy.data.objects.new("camera", cam_data)
        self.scene.collection.objects.link(cam)
        self.scene.camera = cam
        self.camera = cam
        self.set_camera(spec.T_world_cam)

    def set_camera(self, T_world_cam: np.ndarray) -> None:
        """Move the camera (OpenCV camera-to-world, metres)."""
        import mathutils  # noqa: PLC0415

        self.camera.matrix_world = mathutils.Matrix(blender_camera_matrix_world(T_world_cam).tolist())
        self.T_world_cam = np.asarray(T_world_cam, dtype=np.float64)

    def _world(self, spec: SceneSpec) -> None:
        bpy = self.bpy
        world = bpy.data.worlds.new("world")
        self.scene.world = world
        nt = world.node_tree
        nt.nodes.clear()
        background = nt.nodes.new("ShaderNodeBackground")
        background.inputs["Color"].default_value = (*spec.world["color"], 1.0)
        background.inputs["Strength"].default_value = spec.world["strength"]
        if spec.world.get("hdri"):  # image-based light (varied preset)
            coords = nt.nodes.new("ShaderNodeTexCoord")
            mapping = nt.nodes.new("ShaderNodeMapping")
            mapping.inputs["Rotation"].default_value = (0.0, 0.0, np.radians(spec.world.get("hdri_rotation_deg", 0.0)))
            env = nt.nodes.new("ShaderNodeTexEnvironment")
            env.image = bpy.data.images.load(spec.world["hdri"], check_existing=True)
            nt.links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
            nt.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
            nt.links.new(env.outputs["Color"], background.inputs["Color"])
            # A 256² importance map instead of the automatic 1024² one: the colour render's CPU time
            # drops by half (3.99 -> 2.03 s at 640x480, 1 spp) at 39-50 dB PSNR from the automatic map.
            world.cycles.sampling_method = "MANUAL"
            world.cycles.sample_map_resolution = 256
        out = nt.nodes.new("ShaderNodeOutputWorld")
        nt.links.new(background.outputs["Background"], out.inputs["Surface"])
        self.world_background = background

    def _principled(self, name: str, color, roughness: float, metallic: float = 0.0):
        bpy = self.bpy
        mat = bpy.data.materials.new(name)
        nt = mat.node_tree
        nt.nodes.clear()
        bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
        bsdf.inputs["Base Color"].default_value = (*color, 1.0)
        bsdf.inputs["Roughness"].default_value = roughness
        bsdf.inputs["Metallic"].default_value = metallic
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
        return mat, nt, bsdf

    # ----------------------------------------------------------------------------------
    # Varied looks (pipeline.synth.appearance): prints, photos, coat, bump, emission
    # ----------------------------------------------------------------------------------
    def _look_material(self, name: str, look: dict):
        """Principled material of a look dict; plain looks (colour, roughness, metallic) as before."""
        mat, nt, bsdf = self._principled(name, look["color"], look["roughness"], look["metallic"])
        if look.get("coat"):
            bsdf.inputs["Coat Weight"].default_value = float(look["coat"])
            bsdf.inputs["Coat Roughness"].default_value = 0.03
        if look.get("bump"):
            coords = nt.nodes.new("ShaderNodeTexCoord")
            noise = nt.nodes.new("ShaderNodeTexNoise")
            # Object coordinates are NOCS (unit diagonal): scale by the metric size for a size-true relief.
            noise.inputs["Scale"].default_value = float(look.get("bump_scale", 300.0)) * float(look.get("size_m", 0.2))
            noise.inputs["Detail"].default_value = 4.0
            bump = nt.nodes.new("ShaderNodeBump")
            bump.inputs["Strength"].default_value = float(look["bump"])
            bump.inputs["Distance"].default_value = 0.002
            nt.links.new(coords.outputs["Object"], noise.inputs["Vector"])
            nt.links.new(noise.outputs["Factor"], bump.inputs["Height"])
            nt.links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
        if look.get("print"):
            printed = look["print"]
            colour, mask = self._print_color(nt, printed)
            mix = nt.nodes.new("ShaderNodeMix")
            mix.data_type = "RGBA"
            mix.inputs[6].default_value = (*look["color"], 1.0)
            nt.links.new(colour, mix.inputs[7])
            rough = nt.nodes.new("ShaderNodeMix")  # the print has its own roughness, not metallic
            rough.data_type = "FLOAT"
            rough.inputs[2].default_value = look["roughness"]
            rough.inputs[3].default_value = printed.get("roughness", 0.4)
            metal = nt.nodes.new("ShaderNodeMix")
            metal.data_type = "FLOAT"
            metal.inputs[2].default_value = look["metallic"]
            metal.inputs[3].default_value = 0.0
            for node in (mix, rough, metal):
                if mask is None:
                    node.inputs[0].default_value = 1.0
                else:
                    nt.links.new(mask, node.inputs[0])
            nt.links.new(mix.outputs[2], bsdf.inputs["Base Color"])
            nt.links.new(rough.outputs[0], bsdf.inputs["Roughness"])
            nt.links.new(metal.outputs[0], bsdf.inputs["Metallic"])
        if look.get("emission"):
            emission = look["emission"]
            colour, _ = self._print_color(nt, {**emission["print"], "band": None})
            nt.links.new(colour, bsdf.inputs["Emission Color"])
            bsdf.inputs["Emission Strength"].default_value = float(emission["strength"])
        return mat

    def _mesh_look_material(self, name: str, mesh):
        """Principled material from a trimesh visual: PBR/OBJ material colour and factors, base-colour
        texture on the file's UVs, or per-vertex/per-face colours (attribute ``mesh_color``).

        Factors missing from the file: roughness 0.5, metallic 0 (not glTF's metallic default of
        1, which would turn every untagged OBJ/PLY into metal).  An OBJ texture (``map_Kd``)
        replaces the diffuse colour ``Kd``; a glTF base-colour texture is multiplied by its factor.
        """
        import trimesh  # noqa: PLC0415

        visual = mesh.visual
        if isinstance(visual, trimesh.visual.TextureVisuals):
            material = visual.material
            pbr = material.to_pbr() if hasattr(material, "to_pbr") else material
            factor = np.asarray(pbr.baseColorFactor if pbr.baseColorFactor is not None else [255] * 4, np.float64)
            factor = factor / 255.0 if factor.max() > 1.0 else factor
            if pbr.baseColorTexture is not None and not isinstance(material, trimesh.visual.material.PBRMaterial):
                factor = np.ones(4)  # OBJ: map_Kd replaces Kd (as Blender's OBJ importer does); glTF multiplies
            roughness = 0.5 if pbr.roughnessFactor is None else float(pbr.roughnessFactor)
            metallic = 0.0 if pbr.metallicFactor is None else float(pbr.metallicFactor)
            mat, nt, bsdf = self._principled(name, tuple(_srgb_to_linear(factor[:3])), roughness, metallic)
            image = pbr.baseColorTexture
            if image is not None and visual.uv is not None and len(visual.uv) == len(mesh.vertices):
                tex = nt.nodes.new("ShaderNodeTexImage")
                tex.image = self._image_from_array(f"{name}_texture", np.asarray(image.convert("RGBA")))
                uv = nt.nodes.new("ShaderNodeUVMap")
                uv.uv_map = "UVMap"
                tint = nt.nodes.new("ShaderNodeMix")
                tint.data_type = "RGBA"
                tint.blend_type = "MULTIPLY"
                tint.inputs[0].default_value = 1.0
                tint.inputs[7].default_value = (*_srgb_to_linear(factor[:3]), 1.0)
                nt.links.new(uv.outputs["UV"], tex.inputs["Vector"])
                nt.links.new(tex.outputs["Color"], tint.inputs[6])
                nt.links.new(tint.outputs[2], bsdf.inputs["Base Color"])
            return mat
        mat, nt, bsdf = self._principled(name, (0.8, 0.8, 0.8), 0.5, 0.0)
        attribute = nt.nodes.new("ShaderNodeAttribute")
        attribute.attribute_name = "mesh_color"
        nt.links.new(attribute.outputs["Color"], bsdf.inputs["Base Color"])
        return mat

    def _mesh_look_attributes(self, me, mesh) -> None:
        """UVs (``UVMap``) or corner colours (``mesh_color``, linear) of a trimesh on a Blender mesh."""
        import trimesh  # noqa: PLC0415

        visual, faces = mesh.visual, np.asarray(mesh.faces)
        if isinstance(visual, trimesh.visual.TextureVisuals):
            if visual.uv is not None and len(visual.uv) == len(mesh.vertices):
                layer = me.uv_layers.new(name="UVMap")
                layer.data.foreach_set("uv", np.asarray(visual.uv, np.float32)[faces.ravel()].ravel())
            return
        if visual.kind == "face":
            corner = np.repeat(np.asarray(visual.face_colors, np.float64), 3, axis=0)
        else:
            corner = np.asarray(visual.vertex_colors, np.float64)[faces.ravel()]
        rgba = corner / 255.0
        rgba[:, :3] = _srgb_to_linear(rgba[:, :3])
        attribute = me.color_attributes.new("mesh_color", "FLOAT_COLOR", "CORNER")
        attribute.data.foreach_set("color", rgba.astype(np.float32).ravel())

    def _image_from_array(self, name: str, rgba: np.ndarray):
        """A packed Blender image from an (H, W, 4) uint8 array (row 0 = top, as image files)."""
        h, w = rgba.shape[:2]
        image = self.bpy.data.images.new(name, width=w, height=h, alpha=True)
        image.pixels.foreach_set((np.flipud(rgba).astype(np.float32) / 255.0).ravel())
        image.pack()
        return image

    def _print_color(self, nt, printed: dict):
        """(colour socket, band-mask socket or None) of a print in object (NOCS) coordinates."""
        bpy = self.bpy
        coords = nt.nodes.new("ShaderNodeTexCoord")
        xyz = nt.nodes.new("ShaderNodeSeparateXYZ")
        nt.links.new(coords.outputs["Object"], xyz.inputs["Vector"])
        mask = None
        band = printed.get("band")
        if band is not None:
            above = nt.nodes.new("ShaderNodeMath")
            above.operation = "GREATER_THAN"
            above.inputs[1].default_value = band[0]
            below = nt.nodes.new("ShaderNodeMath")
            below.operation = "LESS_THAN"
            below.inputs[1].default_value = band[1]
            both = nt.nodes.new("ShaderNodeMath")
            both.operation = "MULTIPLY"
            nt.links.new(xyz.outputs["Y"], above.inputs[0])
            nt.links.new(xyz.outputs["Y"], below.inputs[0])
            nt.links.new(above.outputs[0], both.inputs[0])
            nt.links.new(below.outputs[0], both.inputs[1])
            mask = both.outputs[0]
        if printed["kind"] == "photo":
            uv = nt.nodes.new("ShaderNodeCombineXYZ")
            if printed.get("mapping") == "planar":  # the part's own box: u along x, v along y
                generated = coords.outputs["Generated"]
                sep = nt.nodes.new("ShaderNodeSeparateXYZ")
                nt.links.new(generated, sep.inputs["Vector"])
                nt.links.new(sep.outputs["X"], uv.inputs["X"])
                nt.links.new(sep.outputs["Y"], uv.inputs["Y"])
            else:  # wrapped around the y axis: u = angle / 2π · repeat, v over the band height
                angle = nt.nodes.new("ShaderNodeMath")
                angle.operation = "ARCTAN2"
                nt.links.new(xyz.outputs["X"], angle.inputs[0])
                nt.links.new(xyz.outputs["Z"], angle.inputs[1])
                u = nt.nodes.new("ShaderNodeMath")
                u.operation = "MULTIPLY_ADD"
                u.inputs[1].default_value = float(printed.get("repeat", 1.0)) / (2 * np.pi)
                u.inputs[2].default_value = 0.5
                nt.links.new(angle.outputs[0], u.inputs[0])
                y0, y1 = band if band is not None else (-0.5, 0.5)
                v = nt.nodes.new("ShaderNodeMath")
                v.operation = "MULTIPLY_ADD"
                v.inputs[1].default_value = 1.0 / max(y1 - y0, 1e-6)
                v.inputs[2].default_value = -y0 / max(y1 - y0, 1e-6)
                nt.links.new(xyz.outputs["Y"], v.inputs[0])
                nt.links.new(u.outputs[0], uv.inputs["X"])
                nt.links.new(v.outputs[0], uv.inputs["Y"])
            tex = nt.nodes.new("ShaderNodeTexImage")
            tex.image = bpy.data.images.load(printed["image"], check_existing=True)
            tex.extension = "REPEAT"
            nt.links.new(uv.outputs["Vector"], tex.inputs["Vector"])
            return tex.outputs["Color"], mask
        mapping = nt.nodes.new("ShaderNodeMapping")
        scale = float(printed.get("scale", 8.0))
        mapping.inputs["Scale"].default_value = (scale, scale, scale)
        mapping.inputs["Rotation"].default_value = (0.0, 0.0, np.radians(printed.get("rotation_deg", 0.0)))
        nt.links.new(coords.outputs["Object"], mapping.inputs["Vector"])
        c1, c2, c3 = (tuple(c) for c in printed["colors"])
        kind = printed["kind"]
        if kind in ("checker", "bricks"):
            tex = nt.nodes.new("ShaderNodeTexChecker" if kind == "checker" else "ShaderNodeTexBrick")
            tex.inputs["Color1"].default_value = (*c1, 1.0)
            tex.inputs["Color2"].default_value = (*c2, 1.0)
            if kind == "bricks":
                tex.inputs["Mortar"].default_value = (*c3, 1.0)
            nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
            return tex.outputs["Color"], mask
        node = {"stripes": "ShaderNodeTexWave", "wave": "ShaderNodeTexWave", "noise": "ShaderNodeTexNoise",
                "voronoi": "ShaderNodeTexVoronoi", "magic": "ShaderNodeTexMagic"}[kind]
        tex = nt.nodes.new(node)
        if kind == "stripes":  # sharp bands: the wave's factor through a constant colour ramp
            tex.inputs["Distortion"].default_value = 0.0
        elif kind == "wave":
            tex.inputs["Distortion"].default_value = 4.0
        nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
        ramp = nt.nodes.new("ShaderNodeValToRGB")
        if kind == "stripes":
            ramp.color_ramp.interpolation = "CONSTANT"
        elements = ramp.color_ramp.elements
        elements[0].color = (*c1, 1.0)
        elements[1].color = (*c2, 1.0)
        elements[1].position = 0.66
        third = elements.new(0.33)
        third.color = (*c3, 1.0)
        fac = tex.outputs["Distance"] if kind == "voronoi" else tex.outputs["Factor"]
        nt.links.new(fac, ramp.inputs["Fac"])
        return ramp.outputs["Color"], mask

    def _table(self, spec: SceneSpec) -> None:
        bpy = self.bpy
        t = spec.table
        mat, nt, bsdf = self._principled("table", t["color_a"], t["roughness"])
        if t["kind"] != "plain":
            coords = nt.nodes.new("ShaderNodeTexCoord")
            mapping = nt.nodes.new("ShaderNodeMapping")
            scale = t["scale"] * TABLE_SIZE_M if t["kind"] != "image" else TABLE_SIZE_M / t["image_tile_m"]
            mapping.inputs["Scale"].default_value = (scale, scale, scale)
            mapping.inputs["Rotation"].default_value = (0.0, 0.0, np.radians(t["rotation_deg"]))
            nt.links.new(coords.outputs["Object" if t["kind"] != "image" else "UV"], mapping.inputs["Vector"])
            kind = t["kind"]
            if kind == "checker":
                tex = nt.nodes.new("ShaderNodeTexChecker")
                tex.inputs["Color1"].default_value = (*t["color_a"], 1.0)
                tex.inputs["Color2"].default_value = (*t["color_b"], 1.0)
                color_out = tex.outputs["Color"]
            elif kind == "bricks":
                tex = nt.nodes.new("ShaderNodeTexBrick")
                tex.inputs["Color1"].default_value = (*t["color_a"], 1.0)
                tex.inputs["Color2"].default_value = (*t["color_b"], 1.0)
                tex.inputs["Mortar"].default_value = (*(0.5 * np.asarray(t["color_b"])), 1.0)
                color_out = tex.outputs["Color"]
            elif kind == "image":
                tex = nt.nodes.new("ShaderNodeTexImage")
                tex.image = bpy.data.images.load(t["image"], check_existing=True)
                color_out = tex.outputs["Color"]
                if "tint" in t:  # grey photo textures (varied preset) take a colour
                    tint = nt.nodes.new("ShaderNodeMix")
                    tint.data_type = "RGBA"
                    tint.blend_type = "MULTIPLY"
                    tint.inputs[0].default_value = 1.0
                    tint.inputs[7].default_value = (*t["tint"], 1.0)
                    nt.links.new(color_out, tint.inputs[6])
                    color_out = tint.outputs[2]
            else:
                node = {"noise": "ShaderNodeTexNoise", "voronoi": "ShaderNodeTexVoronoi",
                        "wave": "ShaderNodeTexWave"}[kind]
                tex = nt.nodes.new(node)
                ramp = nt.nodes.new("ShaderNodeValToRGB")
                ramp.color_ramp.elements[0].color = (*t["color_a"], 1.0)
                ramp.color_ramp.elements[1].color = (*t["color_b"], 1.0)
                fac = tex.outputs["Fac"] if "Fac" in tex.outputs else tex.outputs["Distance"]
                nt.links.new(fac, ramp.inputs["Fac"])
                color_out = ramp.outputs["Color"]
            nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
            nt.links.new(color_out, bsdf.inputs["Base Color"])
        # A unit square scaled to TABLE_SIZE: like every object, its local coordinates stay in
        # [-0.5, 0.5], which the index encoding of the data render relies on.
        verts = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], dtype=np.float32)
        faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
        ob = self._mesh_object("table", verts, faces, mat, smooth=False)
        ob.scale = (TABLE_SIZE_M, TABLE_SIZE_M, 1.0)
        if t["kind"] == "image":
            uv = ob.data.uv_layers.new(name="UV")
            uv.data.foreach_set("uv", (verts[faces.ravel(), :2] + 0.5).astype(np.float32).ravel())
        ob.pass_index = 0

    def _light(self, light) -> None:
        bpy, mathutils = self.bpy, __import__("mathutils")
        data = bpy.data.lights.new("light", type=light.kind)
        data.energy = light.strength
        data.color = light.color
        ob = bpy.data.objects.new("light", data)
        if light.kind == "SUN":
            data.angle = np.radians(light.angle_deg)
            ob.rotation_mode = "QUATERNION"
            ob.rotation_quaternion = mathutils.Vector(light.direction.tolist()).to_track_quat("Z", "Y")
        else:
            data.shadow_soft_size = light.radius_m
            ob.location = light.direction.tolist()
        ob.visible_camera = False
        self.scene.collection.objects.link(ob)

    def _nocs_material(self):
        """Emission of the mesh-local coordinate + 0.5 (the NOCS colour, before the z flip) + (2·pass index, 0, 0)."""
        bpy = self.bpy
        mat = bpy.data.materials.new("nocs")
        nt = mat.node_tree
        nt.nodes.clear()
        coords = nt.nodes.new("ShaderNodeTexCoord")
        add = nt.nodes.new("ShaderNodeVectorMath")
        add.operation = "ADD"
        add.inputs[1].default_value = (0.5, 0.5, 0.5)
        info = nt.nodes.new("ShaderNodeObjectInfo")
        double = nt.nodes.new("ShaderNodeMath")
        double.operation = "MULTIPLY"
        double.inputs[1].default_value = 2.0
        offset = nt.nodes.new("ShaderNodeCombineXYZ")
        add_index = nt.nodes.new("ShaderNodeVectorMath")
        add_index.operation = "ADD"
        emission = nt.nodes.new("ShaderNodeEmission")
        emission.inputs["Strength"].default_value = 1.0
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        nt.links.new(coords.outputs["Object"], add.inputs[0])
        nt.links.new(info.outputs["Object Index"], double.inputs[0])
        nt.links.new(double.outputs["Value"], offset.inputs["X"])
        nt.links.new(add.outputs["Vector"], add_index.inputs[0])
        nt.links.new(offset.outputs["Vector"], add_index.inputs[1])
        nt.links.new(add_index.outputs["Vector"], emission.inputs["Color"])
        nt.links.new(emission.outputs["Emission"], out.inputs["Surface"])
        return mat

    def _aux_material(self):
        """Emission of (z-depth along the view axis in metres, object pass index, 0)."""
        bpy = self.bpy
        mat = bpy.data.materials.new("aux")
        nt = mat.node_tree
        nt.nodes.clear()
        camera = nt.nodes.new("ShaderNodeCameraData")
        info = nt.nodes.new("ShaderNodeObjectInfo")
        combine = nt.nodes.new("ShaderNodeCombineXYZ")
        emission = nt.nodes.new("ShaderNodeEmission")
        emission.inputs["Strength"].default_value = 1.0
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        nt.links.new(camera.outputs["View Z Depth"], combine.inputs["X"])
        nt.links.new(info.outputs["Object Index"], combine.inputs["Y"])
        nt.links.new(combine.outputs["Vector"], emission.inputs["Color"])
        nt.links.new(emission.outputs["Emission"], out.inputs["Surface"])
        return mat

    def _mesh_object(self, name: str, vertices: np.ndarray, faces: np.ndarray, material, smooth: bool):
        bpy = self.bpy
        me = mesh_from_triangles(bpy, name, vertices, faces)
        if smooth:
            me.shade_smooth()
        me.materials.append(material)
        ob = bpy.data.objects.new(name, me)
        self.scene.collection.objects.link(ob)
        return ob

    def _object(self, obj: ObjectSpec) -> None:
        import mathutils  # noqa: PLC0415

        matrix = obj.T_world_obj.copy()
        matrix[:3, :3] *= obj.scale
        materials = {}
        for part in obj.shape.parts:
            if part.own_look:  # a user mesh's own material, texture or colours
                material = self._mesh_look_material(f"{obj.model_name}_{part.name}", part.mesh)
            else:
                look = obj.materials.get(part.role, obj.materials["body"])
                key = part.role
                if key not in materials:
                    materials[key] = self._look_material(f"{obj.model_name}_{key}", {**look, "size_m": obj.scale})
                material = materials[key]
            ob = self._mesh_object(f"{obj.inst_id}_{part.name}", part.mesh.vertices, part.mesh.faces,
                                   material, part.smooth)
            if part.own_look:
                self._mesh_look_attributes(ob.data, part.mesh)
            ob.matrix_world = mathutils.Matrix(matrix.tolist())
            ob.pass_index = obj.inst_id + (HANDLE_OFFSET if part.role == "handle" else 0)

    # ----------------------------------------------------------------------------------
    # Rendering
    # ----------------------------------------------------------------------------------
    def _set_rgb_mode(self) -> None:
        scene, cfg = self.scene, self.config
        scene.view_layers[0].material_override = None
        scene.render.film_transparent = False
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        scene.view_settings.exposure = 0.0
        scene.view_settings.gamma = 1.0
        cyc = scene.cycles
        cyc.samples = cfg.samples
        cyc.use_adaptive_sampling = False
        cyc.filter_width = 1.5
        cyc.max_bounces = cfg.max_bounces
        cyc.diffuse_bounces = min(cfg.max_bounces, 2)
        cyc.glossy_bounces = min(cfg.max_bounces, 2)
        cyc.transmission_bounces = min(cfg.max_bounces, 2)
        cyc.transparent_max_bounces = 4
        cyc.caustics_reflective = False
        cyc.caustics_refractive = False
        cyc.use_denoising = cfg.denoise
        if cfg.denoise:
            cyc.denoiser = "OPENIMAGEDENOISE"
            cyc.denoising_input_passes = "RGB_ALBEDO_NORMAL"
            cyc.denoising_prefilter = "FAST"
            cyc.denoising_quality = cfg.denoiser_quality
            cyc.denoising_use_gpu = False
        self.world_background.inputs["Strength"].default_value = self.scene_spec.world["strength"]
        for ob in self.scene.objects:
            if ob.type == "LIGHT":
                ob.hide_render = False
        # Blender writes an uncompressed BMP; OpenCV's PNG encoder then costs less CPU than Blender's.
        settings = scene.render.image_settings
        settings.media_type = "IMAGE"
        settings.file_format = "BMP"
        settings.color_mode = "RGB"

    def _set_data_mode(self) -> None:
        scene = self.scene
        scene.view_layers[0].material_override = self.nocs_material
        scene.render.film_transparent = True
        scene.view_settings.view_transform = "Raw"
        scene.view_settings.look = "None"
        cyc = scene.cycles
        cyc.samples = 1
        cyc.use_adaptive_sampling = False
        cyc.filter_width = 0.01
        cyc.max_bounces = 0
        cyc.use_denoising = False
        self.world_background.inputs["Strength"].default_value = 0.0
        for ob in self.scene.objects:
            if ob.type == "LIGHT":
                ob.hide_render = True
        settings = scene.render.image_settings
        # Single-part EXR: Blender 5.0 fails to write multi-part EXRs when the pixel aspect
        # is not 1 (REAL275's fx != fy), so depth and index come from a second emission render.
        settings.media_type = "IMAGE"
        settings.file_format = "OPEN_EXR"
        settings.color_mode = "RGBA"
        settings.color_depth = "32"
        settings.exr_codec = "NONE"

    def render_rgb(self, path: str, effects_seed: int = 0) -> float:
        """Render the colour image and write it to ``path`` (PNG, 8 bit RGB, atomically); returns seconds.

        The scene's ``camera_effects`` (varied preset) are applied to this image only, with noise
        drawn from ``effects_seed`` (the image or frame index).
        """
        start = time.perf_counter()
        self._set_rgb_mode()
        bmp = os.path.join(self.staging_dir, f"color_{os.getpid()}.bmp")
        self.scene.render.filepath = bmp
        self.bpy.ops.render.render(write_still=True)
        try:
            bgr = cv2.imread(bmp, cv2.IMREAD_COLOR)
            if bgr is None:
                raise RuntimeError(f"Blender wrote no readable colour image to {bmp}")
        finally:
            if os.path.exists(bmp):
                os.unlink(bmp)
        if self.scene_spec.camera_effects:
            bgr = apply_camera_effects(bgr, self.scene_spec.camera_effects, effects_seed)
        nd.atomic_write_bytes(path, nd.encode_png(bgr, self.config.color_png_level))
        return time.perf_counter() - start

    def _render_exr(self, material, name: str) -> np.ndarray:
        """Render with ``material`` on every object to a single-part RGBA float EXR; returns (H, W, 4)."""
        self.scene.view_layers[0].material_override = material
        path = os.path.join(self.staging_dir, f"{name}_{os.getpid()}.exr")
        self.scene.render.filepath = path
        self.bpy.ops.render.render(write_still=True)
        try:
            image = oiio.ImageBuf(path)
            pixels = image.get_pixels(oiio.FLOAT)
            if pixels is None or image.has_error:
                raise RuntimeError(f"cannot read {path}: {image.geterror()}")
        finally:
            if os.path.exists(path):
                os.unlink(path)
        return np.asarray(pixels, dtype=np.float32).reshape(image.spec().height, image.spec().width, -1)

    def render_data(self) -> RenderedImage:
        """NOCS, object index and depth at pixel centres from one 1-sample emission render.

        The emission is (x + 0.5 + 2·pass_index, y + 0.5, z + 0.5): the index rides on the
        red channel (float32 keeps 3e-5 of the coordinate at index 228).  Depth is the exact
        z of the surface point seen at each pixel centre: ``(d·R·x + t)_z`` for objects, the
        ray–table intersection for the table, 0 where nothing was hit.
        :meth:`render_depth_index` renders Cycles' own view-z instead (tests compare the two).
        """
        start = time.perf_counter()
        self._set_data_mode()
        rgba = self._render_exr(self.nocs_material, "nocs")
        hit = rgba[..., 3] > 0.5
        index = np.where(hit, np.floor(rgba[..., 0] / 2.0), 0).astype(np.int32)
        nocs = rgba[..., :3] - 0.5
        nocs[..., 0] -= 2.0 * index
        depth = self._geometric_depth(nocs, index, hit)
        return RenderedImage(nocs.astype(np.float32), index, depth.astype(np.float32),
                             {"data": time.perf_counter() - start})

    def _geometric_depth(self, nocs: np.ndarray, index: np.ndarray, hit: np.ndarray) -> np.ndarray:
        spec = self.scene_spec
        K = spec.intrinsics.K
        h, w = index.shape
        depth = np.zeros((h, w), dtype=np.float64)
        T_cam_world = invert_rigid(self.T_world_cam)
        inst = np.where(index >= HANDLE_OFFSET, index - HANDLE_OFFSET, index)
        for obj in spec.objects:
            pixels = inst == obj.inst_id
            if not pixels.any():
                continue
            T = T_cam_world @ obj.T_world_obj
            points = obj.scale * nocs[pixels].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            depth[pixels] = points[:, 2]
        table = hit & (index == 0)
        if table.any():
            v, u = np.nonzero(table)
            rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], axis=1)
            R_wc, centre = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
            dz = rays @ R_wc[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = np.where(np.abs(dz) > 1e-12, -centre[2] / dz, 0.0)
            depth[v, u] = np.where(lam > 0, lam, 0.0)
        return depth

    def render_depth_index(self) -> tuple[np.ndarray, np.ndarray]:
        """Cycles' own z-depth (metres) and object index at pixel centres (a second emission render)."""
        self._set_data_mode()
        aux = self._render_exr(self.aux_material, "aux")
        hit = aux[..., 3] > 0.5
        depth = np.where(hit & (aux[..., 0] < MAX_DEPTH_M), aux[..., 0], 0.0)
        return depth, np.where(hit, np.rint(aux[..., 1]), 0).astype(np.int32)

    # ----------------------------------------------------------------------------------
    # One NOCS-layout image
    # ----------------------------------------------------------------------------------
    def render_to_prefix(self, prefix: str, T_world_cam: np.ndarray | None = None,
                         extra_files: dict[str, str] | None = None, cycles_seed: int = 0) -> dict:
        """Render the current scene (optionally from another camera) and write the six files of ``prefix``.

        Every file is written atomically; the returned summary is what the completion record
        stores.  ``extra_files`` maps further destination paths to copy the colour image to
        (sequence frames).
        """
        spec = self.scene_spec
        if T_world_cam is not None:
            self.set_camera(T_world_cam)
        files = nd.image_files(prefix)
        os.makedirs(os.path.dirname(prefix) or ".", exist_ok=True)
        color_tmp = os.path.join(self.staging_dir, f"color_{os.getpid()}.png")
        self.scene.cycles.seed = int(self.config.seed) + int(cycles_seed)
        t_rgb = self.render_rgb(color_tmp, effects_seed=cycles_seed)
        data = self.render_data()
        start = time.perf_counter()
        label, meta_rows, coord_mask, mask = labels_from_render(spec, self.T_world_cam, data, self.config)
        cfg = self.config
        nd.write_coord(files["coord"], data.nocs, coord_mask, cfg.data_png_level)
        nd.write_mask(files["mask"], mask, cfg.data_png_level)
        nd.write_depth(files["depth"], data.depth, cfg.data_png_level)
        nd.write_meta(files["meta"], meta_rows)
        for path in (extra_files or {}).values():
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            with open(color_tmp, "rb") as src:
                nd.atomic_write_bytes(path, src.read())
        os.replace(color_tmp, files["color"])
        label_blob = nd.label_bytes(label)
        nd.atomic_write_bytes(files["label"], label_blob)

        return {"prefix": prefix,
                "instances": [[int(c), int(i), m] for c, i, m in zip(label["class_ids"], label["instance_ids"],
                                                                      label["model_list"])],
                "label_sha1": hashlib.sha1(label_blob).hexdigest(),
                "seconds": {"rgb": round(t_rgb, 4), **{k: round(v, 4) for k, v in data.seconds.items()},
                            "write": round(time.perf_counter() - start, 4)}}


def labels_from_render(spec: SceneSpec, T_world_cam: np.ndarray, data: RenderedImage, config: RenderConfig
                       ) -> tuple[dict, list[nd.MetaRow], np.ndarray, np.ndarray]:
    """Label dict, meta rows, coord mask (category pixels) and uint8 mask from a data render.

    Poses come from the scene description (exact); boxes, visibility and mug handle
    visibility from the rendered object-index pass.
    """
    index = data.index
    handle = index >= HANDLE_OFFSET
    inst = np.where(handle, index - HANDLE_OFFSET, index)
    mask = np.full(index.shape, nd.BACKGROUND_ID, dtype=np.uint8)
    meta_rows, coord_mask = [], np.zeros(index.shape, dtype=bool)
    class_ids, inst_ids, models, bboxes, scales, rots, trans, handles, sizes = ([] for _ in range(9))
    T_cam_world = invert_rigid(T_world_cam)
    for obj in spec.objects:
        pixels = inst == obj.inst_id
        count = int(pixels.sum())
        if count == 0:
            continue
        mask[pixels] = obj.inst_id
        meta_rows.append(nd.MetaRow(obj.inst_id, obj.cls_id, obj.model_name))
        if obj.cls_id == 0:
            continue
        coord_mask |= pixels
        if count < config.min_label_pixels:
            continue
        T = T_cam_world @ obj.T_world_obj
        class_ids.append(obj.cls_id)
        inst_ids.append(obj.inst_id)
        models.append(obj.model_name)
        bboxes.append(mask_to_bbox(pixels))
        scales.append(obj.scale)
        rots.append(T[:3, :3])
        trans.append(T[:3, 3])
        sizes.append(obj.shape.size)
        is_mug = obj.shape.category == "mug"
        handles.append(int(bool((handle & pixels).any())) if is_mug else 1)
    n = len(class_ids)
    label = nd.make_label(class_ids, inst_ids, models, np.asarray(bboxes).reshape(n, 4), np.asarray(scales),
                          np.asarray(rots).reshape(n, 3, 3), np.asarray(trans).reshape(n, 3), handles,
                          np.asarray(sizes).reshape(n, 3))
    return label, meta_rows, coord_mask, mask
