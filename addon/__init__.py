"""LaPose Studio for Blender: AR preview of 9DoF poses over footage, pose correction, export.

Reads ``poses.jsonl`` (schema in ``_lapose/formats/poses_schema.json``, copied from the LaPose
Studio repository at build time together with the numpy-only geometry conventions), shows each
tracked object as a scaled proxy over the footage through a camera that reproduces K exactly,
lets people correct poses, and writes corrections and NOCS-layout training samples.

No torch, no network, nothing written into the add-on folder.
"""
from __future__ import annotations

import os

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty,
                       IntProperty, PointerProperty, StringProperty)
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import ar_export
from . import blender_io as bio
from . import export as exporter
from . import finetune, missed_object, preview, review

PROXY_SHAPES = [("BOX", "Box", "A box of the predicted size in the category colour"),
                ("MESH", "Category mesh", "A category proxy mesh stretched to the predicted size")]


# --------------------------------------------------------------------------------------
# Properties
# --------------------------------------------------------------------------------------
def _on_active_index(self, context):
    if 0 <= self.active_index < len(self.items) and self.follow_selection:
        review.focus_item(context, self.active_index)


class LAPOSE_PG_review_item(bpy.types.PropertyGroup):
    track_id: IntProperty(name="Track")
    frame: IntProperty(name="Frame")
    category: StringProperty(name="Category")
    uncertainty: FloatProperty(name="σ²", description="Mean per-stream predicted σ² (−1: none)", default=-1.0)
    verified: BoolProperty(name="Verified", description="A person accepted this pose")
    corrected: BoolProperty(name="Corrected", description="A person changed this pose")


class LAPOSE_PG_scene(bpy.types.PropertyGroup):
    items: CollectionProperty(type=LAPOSE_PG_review_item)
    active_index: IntProperty(default=-1, update=_on_active_index)
    follow_selection: BoolProperty(name="Jump on click", default=True,
                                   description="Clicking a row jumps to its frame and selects its proxy")
    review_started: BoolProperty(default=False, options={"HIDDEN"})
    known_size: FloatProperty(name="Known size", unit="LENGTH", default=0.1, min=1e-4, precision=4,
                              description="Real size of the active track's object along the chosen dimension")
    known_dimension: EnumProperty(name="Dimension", items=[("X", "Width (x)", ""), ("Y", "Height (y)", ""),
                                                           ("Z", "Depth (z)", ""), ("DIAGONAL", "Diagonal", "")],
                                  default="Y")
    finetune_status: StringProperty(name="Fine-tune", default="", options={"SKIP_SAVE"})
    copy_before: IntProperty(name="Before", default=2, min=0)
    copy_after: IntProperty(name="After", default=2, min=0)


class LAPOSE_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    preview_samples: IntProperty(name="Preview samples", default=16, min=1, max=4096)
    lapose_command: StringProperty(
        name="lapose command", subtype="FILE_PATH", default="lapose",
        description="The installed `lapose` command (e.g. /path/to/venv/bin/lapose); the add-on runs it for "
                    "model features such as adding a missed object")

    base_checkpoint: StringProperty(
        name="Base checkpoint", subtype="FILE_PATH", default="",
        description="Pose checkpoint that fine-tuning starts from (e.g. models/lapose_default.pt of the LaPose "
                    "Studio install); it is only read, never written")
    replay_data: StringProperty(
        name="Replay data", subtype="DIR_PATH", default="",
        description="Optional NOCS-layout training root (train_list.txt) mixed into fine-tuning so the model "
                    "keeps what it knew")

    def draw(self, context):
        self.layout.prop(self, "preview_samples")
        self.layout.prop(self, "lapose_command")
        self.layout.prop(self, "base_checkpoint")
        self.layout.prop(self, "replay_data")


# --------------------------------------------------------------------------------------
# Operators
# --------------------------------------------------------------------------------------
class _NeedsImportedPoses:
    """Mixin: the operator is available once a LaPose poses file has been imported into the scene."""

    @classmethod
    def poll(cls, context):
        return bio.find_root(context.scene) is not None


class IMPORT_SCENE_OT_lapose_poses(bpy.types.Operator, ImportHelper):
    """Import LaPose poses (.jsonl): matched camera, footage background, keyframed proxies"""

    bl_idname = "import_scene.lapose_poses"
    bl_label = "Import LaPose poses"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filename_ext = ".jsonl"
    filter_glob: StringProperty(default="*.jsonl", options={"HIDDEN"})
    proxy_shape: EnumProperty(name="Proxy", items=PROXY_SHAPES, default="BOX")
    footage: BoolProperty(name="Footage", default=True, description="Load the frames as camera background")
    auto_key: BoolProperty(name="Auto-key edits", default=True,
                           description="Turn on auto-keying in this scene so gizmo edits of a proxy stick to the frame")

    def execute(self, context):
        try:
            summary = bio.import_poses(context.scene, self.filepath, self.proxy_shape, self.footage)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        review.rebuild_items(context.scene)
        context.scene.lapose.review_started = False
        if self.auto_key:
            context.scene.tool_settings.use_keyframe_insert_auto = True
        for warning in summary["warnings"]:
            self.report({"WARNING"}, f"LaPose: {warning}")
        self.report({"INFO"}, "LaPose: {frames} frames, {tracks} tracks ({created} new, {updated} updated, "
                              "{removed} removed)".format(**summary)
                    + (f"; world.json: solved camera path, {summary['world_objects']} fused object(s)"
                       if summary["world_objects"] else ""))
        return {"FINISHED"}


class LAPOSE_OT_export_poses(_NeedsImportedPoses, bpy.types.Operator, ExportHelper):
    """Write the corrected poses as poses.jsonl (never over the imported file)"""

    bl_idname = "lapose.export_poses"
    bl_label = "Export LaPose poses"
    bl_options = {"REGISTER"}

    filename_ext = ".jsonl"
    filter_glob: StringProperty(default="*.jsonl", options={"HIDDEN"})
    overwrite: BoolProperty(name="Overwrite", default=False, description="Replace an existing file (not the input)")

    def execute(self, context):
        try:
            path = exporter.export_poses(context.scene, self.filepath, self.overwrite)
        except (ValueError, FileExistsError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"LaPose: wrote {path}")
        return {"FINISHED"}


class LAPOSE_OT_export_ar(_NeedsImportedPoses, bpy.types.Operator, ExportHelper):
    """Export the camera and proxies for AR viewers: USDZ (iOS Quick Look) or GLB (Scene Viewer, model-viewer)"""

    bl_idname = "lapose.export_ar"
    bl_label = "Export for AR viewers"
    bl_options = {"REGISTER"}

    filename_ext = ".usdz"
    filter_glob: StringProperty(default="*.usdz;*.glb", options={"HIDDEN"})
    format: EnumProperty(name="Format", default="usdz",
                         items=[("usdz", "USDZ", "iOS / visionOS Quick Look"),
                                ("glb", "GLB", "Android Scene Viewer, <model-viewer>, web")])
    overwrite: BoolProperty(name="Overwrite", default=False, description="Replace an existing file")

    def check(self, context):
        """Keep the file extension in step with the chosen format."""
        ext = ar_export.FORMATS[self.format]
        root, old = os.path.splitext(self.filepath)
        if old.lower() != ext:
            self.filepath = (root if old.lower() in ar_export.FORMATS.values() else self.filepath) + ext
            return True
        return False

    def execute(self, context):
        self.check(context)
        try:
            path = ar_export.export_ar(context.scene, self.filepath, self.format, self.overwrite)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"LaPose: wrote {path}")
        return {"FINISHED"}


class LAPOSE_OT_export_training(_NeedsImportedPoses, bpy.types.Operator):
    """Render NOCS maps and masks of the reviewed proxies and write NOCS-layout training samples"""

    bl_idname = "lapose.export_training"
    bl_label = "Export training samples"
    bl_options = {"REGISTER"}

    directory: StringProperty(name="Dataset root", subtype="DIR_PATH")
    only_reviewed: BoolProperty(name="Only reviewed frames", default=True,
                                description="Export frames whose every instance is verified or corrected")
    split: EnumProperty(name="Split", items=[("train", "train", ""), ("val", "val", ""), ("test", "test", "")],
                        default="train")
    sequence: StringProperty(name="Sequence", default="",
                             description="Sub-folder name of the samples (empty: the poses file's folder name)")
    proxy_shape: EnumProperty(name="Proxy", items=PROXY_SHAPES, default="MESH")
    partial_frames: BoolProperty(name="Frames partly reviewed", default=False,
                                 description="Also export frames with unreviewed instances, labelling only the "
                                             "reviewed ones (for pose fine-tuning; not for detector training)")
    masks: EnumProperty(name="Object masks", default="PROXY", items=[
        ("RUN", "The run's masks", "The masks the pose network was given (masks/ of the lapose run beside the "
                                   "poses file); the proxy silhouette where the run has none"),
        ("PROXY", "Proxy silhouettes", "The proxy mesh's silhouette at the corrected pose")])

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not self.directory:
            self.report({"ERROR"}, "choose a dataset root folder")
            return {"CANCELLED"}
        counts: dict = {}
        try:
            written = exporter.export_training(context.scene, self.directory, self.only_reviewed, self.split,
                                               self.proxy_shape, self.sequence, self.partial_frames,
                                               masks=self.masks.lower(), report=counts)
        except (ValueError, FileNotFoundError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"LaPose: wrote {len(written)} training samples to {self.directory} "
                              f"({counts['run_masks']} objects with the run's masks, {counts['proxy_masks']} "
                              "with proxy silhouettes)")
        return {"FINISHED"}


class LAPOSE_OT_render_preview(_NeedsImportedPoses, bpy.types.Operator):
    """Render the AR preview (proxies over the footage) with Cycles on the CPU"""

    bl_idname = "lapose.render_preview"
    bl_label = "Render AR preview"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="Output", subtype="FILE_PATH",
                             description="Folder for an image sequence, or the .mp4 file for a video")
    kind: EnumProperty(name="Output", items=[("IMAGES", "Image sequence", ""), ("VIDEO", "Video (MP4)", "")])
    samples: IntProperty(name="Samples", default=0, min=0, description="0: the add-on preference")
    shadow_catcher: BoolProperty(name="Shadow catcher", default=False)
    frame_start: IntProperty(name="Start", default=-1, description="−1: first imported frame")
    frame_end: IntProperty(name="End", default=-1, description="−1: last imported frame")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        samples = self.samples
        if samples <= 0:
            prefs = context.preferences.addons.get(__package__)
            samples = prefs.preferences.preview_samples if prefs else 16
        try:
            paths = preview.render_preview(context.scene, self.filepath, self.kind,
                                           None if self.frame_start < 0 else self.frame_start,
                                           None if self.frame_end < 0 else self.frame_end,
                                           samples, self.shadow_catcher)
        except (ValueError, RuntimeError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"LaPose: preview written ({len(paths)} file(s))")
        return {"FINISHED"}


class LAPOSE_OT_place_box(_NeedsImportedPoses, bpy.types.Operator):
    """Place a rectangle in front of the LaPose camera; move and scale it over a missed object in camera view"""

    bl_idname = "lapose.place_box"
    bl_label = "Place box"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        obj = missed_object.place_box(context.scene)
        vl = context.view_layer
        for o in vl.objects:
            o.select_set(False)
        obj.select_set(True)
        vl.objects.active = obj
        self.report({"INFO"}, "LaPose: move/scale 'LaPose box' over the missed object (camera view), then Add")
        return {"FINISHED"}


class LAPOSE_OT_add_missed_object(_NeedsImportedPoses, bpy.types.Operator):
    """Estimate and track an object the detector missed, from a box on the current frame (runs `lapose add-object`)"""

    bl_idname = "lapose.add_missed_object"
    bl_label = "Add missed object"
    bl_options = {"REGISTER", "UNDO"}

    category: EnumProperty(name="Category", items=[(c, c, "") for c in bio.instance_categories()], default="mug")
    box: FloatVectorProperty(name="Box (px)", size=4, default=(0.0, 0.0, 0.0, 0.0),
                             description="x1, y1, x2, y2 in image pixels; all 0: use the placed 'LaPose box'")
    out_dir: StringProperty(name="Output", subtype="DIR_PATH", default="",
                            description="Folder for the run (empty: added_objects/ beside the imported poses file)")
    proxy_shape: EnumProperty(name="Proxy", items=PROXY_SHAPES, default="BOX")

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        scene = context.scene
        try:
            if any(self.box):
                box = tuple(float(v) for v in self.box)
            else:
                placed = missed_object.placed_box(scene)
                if placed is None:
                    raise ValueError("place a box first (Place box) or type its pixels")
                box = missed_object.box_pixels(scene, placed)
            poses = bio.source_path(scene)
            if not poses or not os.path.isfile(poses):
                raise ValueError(f"the imported poses file {poses!r} is gone; import it again")
            frame = scene.frame_current
            out = bpy.path.abspath(self.out_dir) if self.out_dir else missed_object.default_out(poses, frame,
                                                                                                self.category)
            prefs = context.preferences.addons.get(__package__)
            command = prefs.preferences.lapose_command if prefs else "lapose"
            added_poses = missed_object.run_add_object(command, poses, frame, box, self.category, out)
            new_ids = bio.add_tracks(scene, added_poses, self.proxy_shape)
        except (ValueError, RuntimeError, FileNotFoundError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        review.rebuild_items(scene, keep_flags=True)
        placed = missed_object.placed_box(scene)
        if placed is not None:
            placed.hide_viewport = True
        frames = sorted(bio.frames_data(bio.proxies(scene)[new_ids[0]])) if new_ids else []
        self.report({"INFO"}, f"LaPose: added {self.category} as track(s) {new_ids} on {len(frames)} frame(s) "
                              f"(from {out})")
        return {"FINISHED"}


class LAPOSE_OT_next_uncertain(bpy.types.Operator):
    """Jump to the next most uncertain unreviewed instance and select its proxy"""

    bl_idname = "lapose.next_uncertain"
    bl_label = "Next most uncertain"
    bl_options = {"REGISTER", "UNDO"}

    include_reviewed: BoolProperty(name="Include reviewed", default=False)

    @classmethod
    def poll(cls, context):
        return len(context.scene.lapose.items) > 0

    def execute(self, context):
        idx = review.next_most_uncertain(context.scene, self.include_reviewed)
        if idx < 0:
            self.report({"INFO"}, "LaPose: every instance is reviewed")
            return {"CANCELLED"}
        review.focus_item(context, idx)
        return {"FINISHED"}


class LAPOSE_OT_set_flag(bpy.types.Operator):
    """Set the verified or corrected flag of the active proxy in the current frame"""

    bl_idname = "lapose.set_flag"
    bl_label = "Set review flag"
    bl_options = {"REGISTER", "UNDO"}

    flag: EnumProperty(items=[("VERIFIED", "Verified", ""), ("CORRECTED", "Corrected", "")], default="VERIFIED")
    action: EnumProperty(items=[("SET", "Set", ""), ("CLEAR", "Clear", ""), ("TOGGLE", "Toggle", "")],
                         default="TOGGLE")

    def execute(self, context):
        obj, track = review.active_track(context)
        if obj is None:
            self.report({"ERROR"}, "select a LaPose proxy")
            return {"CANCELLED"}
        _, item = review.find_item(context.scene, track, context.scene.frame_current)
        if item is None:
            self.report({"ERROR"}, f"track {track} has no instance in frame {context.scene.frame_current}")
            return {"CANCELLED"}
        attr = self.flag.lower()
        value = {"SET": True, "CLEAR": False, "TOGGLE": not getattr(item, attr)}[self.action]
        setattr(item, attr, value)
        return {"FINISHED"}


class LAPOSE_OT_nudge(bpy.types.Operator):
    """Nudge the active proxy: translate along camera axes or rotate about its own axes"""

    bl_idname = "lapose.nudge"
    bl_label = "Nudge pose"
    bl_options = {"REGISTER", "UNDO"}

    mode: EnumProperty(items=[("TRANSLATE", "Translate", ""), ("ROTATE", "Rotate", "")], default="TRANSLATE")
    axis: EnumProperty(items=[("X", "X", ""), ("Y", "Y", ""), ("Z", "Z", "")], default="X")
    direction: IntProperty(default=1, min=-1, max=1)
    coarse: BoolProperty(name="Coarse", default=False,
                         description="Coarse step (1 cm / 15°) instead of fine (1 mm / 1°)")

    def execute(self, context):
        obj, _ = review.active_track(context)
        if obj is None:
            self.report({"ERROR"}, "select a LaPose proxy")
            return {"CANCELLED"}
        try:
            moved = review.nudge(context.scene, obj, context.scene.frame_current, self.mode, self.axis,
                                 self.direction, self.coarse)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if not moved:
            self.report({"WARNING"}, "rotation about the symmetry axis is locked for this category")
            return {"CANCELLED"}
        return {"FINISHED"}


class LAPOSE_OT_key_pose(bpy.types.Operator):
    """Keep the active proxy's current transform (after a gizmo edit) for this frame, marked corrected"""

    bl_idname = "lapose.key_pose"
    bl_label = "Key corrected pose"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        obj, _ = review.active_track(context)
        if obj is None:
            self.report({"ERROR"}, "select a LaPose proxy")
            return {"CANCELLED"}
        try:
            review.key_current(context.scene, obj, context.scene.frame_current)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


class LAPOSE_OT_set_track_size(bpy.types.Operator):
    """Rescale the active track to a known real size: t and size change together on every frame"""

    bl_idname = "lapose.set_track_size"
    bl_label = "Set known size"
    bl_options = {"REGISTER", "UNDO"}

    size: FloatProperty(name="Size", unit="LENGTH", default=0.0, min=0.0, precision=4,
                        description="Known size in metres (0: use the panel value)")
    dimension: EnumProperty(items=[("X", "Width (x)", ""), ("Y", "Height (y)", ""), ("Z", "Depth (z)", ""),
                                   ("DIAGONAL", "Diagonal", ""), ("PANEL", "Panel setting", "")], default="PANEL")

    def execute(self, context):
        obj, _ = review.active_track(context)
        if obj is None:
            self.report({"ERROR"}, "select a LaPose proxy")
            return {"CANCELLED"}
        settings = context.scene.lapose
        size = self.size if self.size > 0 else settings.known_size
        dim = settings.known_dimension if self.dimension == "PANEL" else self.dimension
        try:
            d = review.set_track_size(context.scene, obj, size, dim)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"LaPose: track metric scale d = {d:.4f} m")
        return {"FINISHED"}


class LAPOSE_OT_copy_pose(bpy.types.Operator):
    """Copy the active proxy's pose in this frame to its neighbouring frames"""

    bl_idname = "lapose.copy_pose"
    bl_label = "Copy pose to neighbours"
    bl_options = {"REGISTER", "UNDO"}

    before: IntProperty(name="Before", default=-1, min=-1, description="−1: the panel value")
    after: IntProperty(name="After", default=-1, min=-1, description="−1: the panel value")

    def execute(self, context):
        obj, _ = review.active_track(context)
        if obj is None:
            self.report({"ERROR"}, "select a LaPose proxy")
            return {"CANCELLED"}
        s = context.scene.lapose
        before = s.copy_before if self.before < 0 else self.before
        after = s.copy_after if self.after < 0 else self.after
        try:
            changed = review.copy_pose(context.scene, obj, context.scene.frame_current, before, after)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"LaPose: pose copied to {len(changed)} frame(s)")
        return {"FINISHED"}


# --------------------------------------------------------------------------------------
# UI
class LAPOSE_OT_finetune(_NeedsImportedPoses, bpy.types.Operator):
    """Fine-tune the pose model on the reviewed poses (runs `lapose train` and `lapose run`), then re-import
    the new poses of every instance nobody verified or corrected"""

    bl_idname = "lapose.finetune"
    bl_label = "Fine-tune on my corrections"
    bl_options = {"REGISTER"}

    # Defaults: the closed loop's best measured recipe (docs/closed_loop.md).
    minutes: FloatProperty(name="Minutes", default=15.0, min=0.0,
                           description="Training time budget in minutes (0: none, Max steps alone decides)")
    steps: IntProperty(name="Max steps", default=5000, min=1, description="At most this many steps (batches of 16 crops)")
    lr: FloatProperty(name="Learning rate", default=2e-4, min=1e-7, precision=6,
                      description="Peak learning rate of the fine-tune")
    replay_weight: FloatProperty(name="Replay share", default=9.0, min=0.01,
                                 description="Replay samples per correction sample (needs replay data in the "
                                             "preferences; 9 with self-training 2 keeps replay at three quarters; "
                                             "3 with self-training off)")
    self_train_weight: FloatProperty(name="Self-training share", default=2.0, min=0.0,
                                     description="Also learn the poses nobody reviewed, as they stand (the model's, "
                                                 "fused ones included): samples per correction sample (0: off)")
    threads: IntProperty(name="Threads", default=0, min=0, description="torch CPU threads (0: torch's default)")
    preset: StringProperty(name="Preset", default="small", description="The base checkpoint's model preset")
    proxy_shape: EnumProperty(name="Proxy", items=PROXY_SHAPES, default="MESH")

    _timer = None
    _job = None

    def _prefs(self, context):
        prefs = context.preferences.addons.get(__package__)
        return prefs.preferences if prefs else None

    def _start(self, context) -> bool:
        prefs = self._prefs(context)
        try:
            self._job = finetune.start_finetune(
                context.scene, prefs.lapose_command if prefs else "lapose", prefs.base_checkpoint if prefs else "",
                bpy.path.abspath(prefs.replay_data) if prefs and prefs.replay_data else "", self.replay_weight,
                self.steps, self.threads, self.preset, self.lr, self.minutes, self.self_train_weight)
        except (ValueError, RuntimeError, FileNotFoundError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return False
        return True

    def _status(self, context, stage: str, share: float) -> None:
        context.scene.lapose.finetune_status = f"{stage} {100 * share:.0f} %"
        context.window_manager.progress_update(int(100 * share))

    def _finish(self, context):
        job, self._job = self._job, None
        context.window_manager.progress_end()
        if job.stage != "done":
            context.scene.lapose.finetune_status = f"failed: {job.error}"
            self.report({"ERROR"}, f"LaPose: fine-tune {job.error}; the scene is unchanged")
            return {"CANCELLED"}
        try:
            counts = finetune.finish_finetune(context.scene, job, self.proxy_shape)
        except (ValueError, RuntimeError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        context.scene.lapose.finetune_status = f"done: {counts['updated']} re-posed, {counts['human_kept']} kept"
        self.report({"INFO"}, f"LaPose: fine-tuned model {counts['model']}; re-imported {counts['updated']} "
                              f"instance(s), kept {counts['human_kept']} verified/corrected, "
                              f"{counts['unmatched_kept']} without a match")
        return {"FINISHED"}

    def execute(self, context):
        # Scripts and background Blender: run to the end here (progress on the console).
        if not self._start(context):
            return {"CANCELLED"}
        context.window_manager.progress_begin(0, 100)
        last = [""]

        def show(stage, share):
            self._status(context, stage, share)
            line = f"LaPose fine-tune: {stage} {100 * share:.0f} %"
            if line != last[0]:
                print(line, flush=True)
                last[0] = line
        self._job.wait(show)
        return self._finish(context)

    def invoke(self, context, event):
        if not self._start(context):
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.modal_handler_add(self)
        self.report({"INFO"}, "LaPose: fine-tuning in the background (Esc cancels)")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._job.cancel()
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}
        stage, share = self._job.poll()
        self._status(context, stage, share)
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()
        if stage not in ("done", "failed"):
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        return self._finish(context)


# --------------------------------------------------------------------------------------
class LAPOSE_UL_review(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.label(text=f"{item.frame:>5}  #{item.track_id} {item.category}")
        row.label(text="—" if item.uncertainty < 0 else f"{item.uncertainty:.2e}")
        row.prop(item, "verified", text="", icon="CHECKMARK", emboss=False)
        row.prop(item, "corrected", text="", icon="GREASEPENCIL", emboss=False)


class LAPOSE_PT_review(bpy.types.Panel):
    bl_label = "LaPose review"
    bl_idname = "LAPOSE_PT_review"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "LaPose"

    def draw(self, context):
        layout = self.layout
        s = context.scene.lapose
        if bio.find_root(context.scene) is None:
            layout.operator(IMPORT_SCENE_OT_lapose_poses.bl_idname, icon="IMPORT")
            return
        layout.template_list("LAPOSE_UL_review", "", s, "items", s, "active_index", rows=8)
        layout.prop(s, "follow_selection")
        layout.operator(LAPOSE_OT_next_uncertain.bl_idname, icon="VIEWZOOM")
        row = layout.row(align=True)
        row.operator(LAPOSE_OT_set_flag.bl_idname, text="Verified", icon="CHECKMARK").flag = "VERIFIED"
        row.operator(LAPOSE_OT_key_pose.bl_idname, text="Key edit", icon="KEYINGSET")
        box = layout.box()
        box.label(text="Nudge (Shift: coarse)")
        for mode in ("TRANSLATE", "ROTATE"):
            row = box.row(align=True)
            for axis in "XYZ":
                for direction, sign in ((-1, "−"), (1, "+")):
                    op = row.operator(LAPOSE_OT_nudge.bl_idname, text=f"{'T' if mode == 'TRANSLATE' else 'R'}{axis}{sign}")
                    op.mode, op.axis, op.direction = mode, axis, direction
        box = layout.box()
        box.label(text="Metric scale of the active track")
        row = box.row(align=True)
        row.prop(s, "known_size")
        row.prop(s, "known_dimension", text="")
        box.operator(LAPOSE_OT_set_track_size.bl_idname)
        row = layout.row(align=True)
        row.prop(s, "copy_before")
        row.prop(s, "copy_after")
        layout.operator(LAPOSE_OT_copy_pose.bl_idname, icon="DUPLICATE")
        box = layout.box()
        box.label(text="Missed object (box on this frame)")
        row = box.row(align=True)
        row.operator(LAPOSE_OT_place_box.bl_idname, icon="SELECT_SET")
        row.operator(LAPOSE_OT_add_missed_object.bl_idname, icon="ADD")
        layout.separator()
        layout.operator(LAPOSE_OT_render_preview.bl_idname, icon="RENDER_ANIMATION")
        layout.operator(LAPOSE_OT_export_poses.bl_idname, icon="EXPORT")
        layout.operator(LAPOSE_OT_export_training.bl_idname, icon="OUTLINER_COLLECTION")
        layout.operator(LAPOSE_OT_export_ar.bl_idname, icon="EXPORT")
        layout.separator()
        layout.operator(LAPOSE_OT_finetune.bl_idname, icon="FILE_REFRESH")
        if s.finetune_status:
            layout.label(text=s.finetune_status)


def menu_import(self, context):
    self.layout.operator(IMPORT_SCENE_OT_lapose_poses.bl_idname, text="LaPose poses (.jsonl)")


def menu_export(self, context):
    self.layout.operator(LAPOSE_OT_export_poses.bl_idname, text="LaPose poses (.jsonl)")
    self.layout.operator(LAPOSE_OT_export_ar.bl_idname, text="LaPose for AR viewers (.usdz/.glb)")


CLASSES = (
    LAPOSE_PG_review_item, LAPOSE_PG_scene, LAPOSE_AddonPreferences,
    IMPORT_SCENE_OT_lapose_poses, LAPOSE_OT_export_poses, LAPOSE_OT_export_ar, LAPOSE_OT_export_training,
    LAPOSE_OT_render_preview, LAPOSE_OT_next_uncertain, LAPOSE_OT_set_flag, LAPOSE_OT_nudge,
    LAPOSE_OT_key_pose, LAPOSE_OT_set_track_size, LAPOSE_OT_copy_pose, LAPOSE_OT_place_box,
    LAPOSE_OT_add_missed_object, LAPOSE_OT_finetune, LAPOSE_UL_review, LAPOSE_PT_review,
)

#: (operator, key, modifiers, properties): Alt+arrows nudge, Ctrl+Alt+arrows rotate, Shift = coarse.
HOTKEYS = []
for _coarse in (False, True):
    for _key, _axis, _dir in (("LEFT_ARROW", "X", -1), ("RIGHT_ARROW", "X", 1), ("UP_ARROW", "Y", -1),
                              ("DOWN_ARROW", "Y", 1), ("PAGE_UP", "Z", 1), ("PAGE_DOWN", "Z", -1)):
        HOTKEYS.append((LAPOSE_OT_nudge.bl_idname, _key, {"alt": True, "shift": _coarse},
                        {"mode": "TRANSLATE", "axis": _axis, "direction": _dir, "coarse": _coarse}))
        HOTKEYS.append((LAPOSE_OT_nudge.bl_idname, _key, {"alt": True, "ctrl": True, "shift": _coarse},
                        {"mode": "ROTATE", "axis": {"X": "Y", "Y": "X", "Z": "Z"}[_axis], "direction": _dir,
                         "coarse": _coarse}))
HOTKEYS.append((LAPOSE_OT_next_uncertain.bl_idname, "N", {"alt": True}, {}))
HOTKEYS.append((LAPOSE_OT_set_flag.bl_idname, "V", {"alt": True}, {"flag": "VERIFIED"}))
HOTKEYS.append((LAPOSE_OT_key_pose.bl_idname, "K", {"alt": True}, {}))

_keymap_items: list = []  # (keymap, item) pairs registered by this add-on, removed on unregister


def _register_keymaps() -> None:
    kc = bpy.context.window_manager.keyconfigs.addon if bpy.context.window_manager else None
    if kc is None:  # background mode has no add-on key configuration
        return
    km = kc.keymaps.new(name="3D View", space_type="VIEW_3D")
    for idname, key, mods, props in HOTKEYS:
        kmi = km.keymap_items.new(idname, key, "PRESS", **mods)
        for name, value in props.items():
            setattr(kmi.properties, name, value)
        _keymap_items.append((km, kmi))


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.lapose = PointerProperty(type=LAPOSE_PG_scene)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    bpy.types.TOPBAR_MT_file_export.append(menu_export)
    _register_keymaps()


def unregister():
    for km, kmi in _keymap_items:
        km.keymap_items.remove(kmi)
    _keymap_items.clear()
    bpy.types.TOPBAR_MT_file_export.remove(menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    del bpy.types.Scene.lapose
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
