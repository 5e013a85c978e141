"""Sequence fusion on a generated sequence: camera path against the truth, fused vs per-frame objects.

    python bench/bench_fusion.py                                   # the bundled sample
    python bench/bench_fusion.py --sequence data/seq_orbit --out /tmp/bench_orbit

One ``lapose run SEQ --gt-masks --fuse off`` (the per-frame poses), then the same OUT with
``--resume --fuse on`` once per fusion variant (:data:`VARIANTS`; only the post stage reruns:
the first one solves the SfM, the others reuse it), so every variant sees exactly the same
per-frame estimates.  Prints JSON:

* camera: share of frames registered; after a similarity alignment (Umeyama on the camera
  centres) to the true ``T_world_cam`` of ``sequence.json``, median rotation error (deg) and
  median position error as a share of the true path length; the alignment's scale (1 = the
  metric scale of world.json is right);
* objects (``pipeline.run.accuracy``): share within 10° and 0.2·d, median rotation error, for
  ``--fuse off`` and ``--fuse on``, and the world objects' own errors against ``sequence.json``;
* seconds: SfM and fusion stages of each fused run, and the machine's load around it.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lapose.fusion import FusionConfig  # noqa: E402
from lapose.formats.poses import read_poses  # noqa: E402
from lapose.formats.world import read_world  # noqa: E402
from lapose.geometry import geodesic_angle_deg, y_axis_angle_deg  # noqa: E402
from lapose.categories import is_symmetric  # noqa: E402
from pipeline.run.accuracy import pose_errors, summarise  # noqa: E402
from pipeline.run.inputs import list_frames  # noqa: E402
from pipeline.run.runner import RunConfig, run_pipeline  # noqa: E402
from pipeline.synth.prepare import umeyama  # noqa: E402


def camera_errors(world, truth: dict) -> dict:
    """Registered share and, after a similarity alignment, median rotation/position errors."""
    T_true = {k: np.asarray(T) for k, T in enumerate(truth["T_world_cam"])}
    est = {f.frame: f.T_world_cam for f in world.frames if f.T_world_cam is not None}
    common = sorted(set(est) & set(T_true))
    out = {"frames": len(T_true), "registered": len(est), "registered_share": len(est) / max(1, len(T_true))}
    if len(common) < 3:
        return out
    c_est = np.stack([est[k][:3, 3] for k in common])
    c_true = np.stack([T_true[k][:3, 3] for k in common])
    s, R, t = umeyama(c_est, c_true)
    path = float(np.sum(np.linalg.norm(np.diff(np.stack([T_true[k][:3, 3] for k in sorted(T_true)]), axis=0), axis=1)))
    pos = np.linalg.norm(s * c_est @ R.T + t - c_true, axis=1)
    rot = np.array([float(geodesic_angle_deg(R @ est[k][:3, :3], T_true[k][:3, :3])) for k in common])
    out.update(median_rotation_error_deg=float(np.median(rot)), max_rotation_error_deg=float(rot.max()),
               median_position_error_share=float(np.median(pos) / path), path_length_m=path,
               similarity_scale=float(s), alignment=(s, R, t))
    return out


def world_object_errors(world, truth: dict, alignment) -> list[dict]:
    """Each fused object against the truth's nearest same-category object, in the truth frame."""
    s, R, t = alignment
    rows = []
    for obj in world.objects:
        cands = [o for o in truth["objects"] if o["category"] == obj.category]
        if not cands:
            continue
        centre = s * R @ obj.T_world_obj[:3, 3] + t
        gt = min(cands, key=lambda o: np.linalg.norm(np.asarray(o["T_world_obj"])[:3, 3] - centre))
        T_gt = np.asarray(gt["T_world_obj"])
        R_obj = R @ obj.T_world_obj[:3, :3]
        sym = is_symmetric(obj.category)
        rot = float(y_axis_angle_deg(R_obj, T_gt[:3, :3]) if sym else geodesic_angle_deg(R_obj, T_gt[:3, :3]))
        rows.append({"track_id": obj.track_id, "category": obj.category, "rot_deg": round(rot, 2),
                     "centre_error_d": round(float(np.linalg.norm(centre - T_gt[:3, 3]) / gt["scale"]), 4),
                     "d_rel_error": round(float(obj.d * s / gt["scale"] - 1.0), 4)})
    return rows


#: Fusion variants compared side by side on the same cached model outputs; "default" is `lapose run`'s.
VARIANTS = {
    "default": FusionConfig(),
    "no_plane": FusionConfig(upright_deg=0.0, size_from_contact=False),
    "plane_contact_size": FusionConfig(size_from_contact=True),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sequence", default=str(ROOT / "examples" / "sample_sequence"))
    p.add_argument("--out", default="/tmp/lapose_bench_fusion")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the model stage")
    p.add_argument("--reuse", action="store_true", help="keep an existing run in --out (skip inference)")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    logging.getLogger("lapose").setLevel(logging.WARNING)
    out, seq = Path(args.out), Path(args.sequence)
    base = RunConfig(input=str(seq), out=str(out), gt_masks=True, overlays=False, video=False, progress="none")
    reuse = args.reuse and (out / "manifest.json").exists()
    run_pipeline(replace(base, fuse="off", resume=reuse, overwrite=not reuse))
    refs = list_frames(str(seq))
    per_frame = summarise(pose_errors(read_poses(out / "poses.jsonl"), refs))
    truth = json.loads((seq / "sequence.json").read_text())
    report = {"sequence": str(seq), "frames": len(refs), "per_frame": per_frame, "variants": {}}
    sfm_dir = out / "cache" / "sfm"
    if sfm_dir.exists() and not reuse:
        shutil.rmtree(sfm_dir)
    for name, config in VARIANTS.items():
        load_before = os.getloadavg()
        t0 = time.perf_counter()
        summary = run_pipeline(replace(base, fuse="on", resume=True, fusion=config))
        wall = time.perf_counter() - t0
        frames = read_poses(out / "poses.jsonl")
        fused = summarise(pose_errors(frames, refs))
        row = {"fused": fused, "fused_instances": sum(i.source == "fused" for f in frames for i in f.instances),
               "instances": sum(len(f.instances) for f in frames),
               "ratio_share_10deg_0.2d": (fused["frac_10deg_0.2d"] / per_frame["frac_10deg_0.2d"]
                                          if per_frame["frac_10deg_0.2d"] > 0 else None),
               "ratio_median_rot": fused["median_rot_deg"] / per_frame["median_rot_deg"],
               "fusion": {k: summary.fusion.get(k) for k in ("scale_source", "scale_spread", "support_plane",
                                                              "per_frame_tracks", "sfm_reused", "messages")}}
        world_path = out / "world.json"
        if world_path.exists():
            world = read_world(world_path)
            cam = camera_errors(world, truth)
            alignment = cam.pop("alignment", None)
            row["camera"] = cam
            if alignment is not None:
                row["world_objects"] = world_object_errors(world, truth, alignment)
        stages = summary.stage_seconds
        row["seconds"] = {"sfm": stages.get("sfm"), "fusion": stages.get("fusion"),
                          "sfm_plus_fusion": round(stages.get("sfm", 0) + stages.get("fusion", 0), 2),
                          "post_run_wall": round(wall, 2), "sfm_detail": summary.fusion.get("sfm"),
                          "cpu_count": os.cpu_count(), "load_before": [round(v, 2) for v in load_before],
                          "load_after": [round(v, 2) for v in os.getloadavg()]}
        report["variants"][name] = row
    print(json.dumps(report, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
