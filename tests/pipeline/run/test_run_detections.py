"""Detections files of a run: COCO and NOCS pkls matched to frames, and malformed input (RLE: tests/formats/test_coco.py)."""
import json
import pickle

import numpy as np
import pytest

from lapose.formats.coco import rle_encode
from lapose.formats.detections import DetectionsFormatError
from pipeline.run.detections import load_detections
from pipeline.run.inputs import list_frames


def _frames(tmp_path, names=("0000_color.png", "0001_color.png")):
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    for n in names:
        cv2.imwrite(str(folder / n), np.zeros((20, 30, 3), np.uint8))
    return list_frames(folder)


def test_coco_dataset_by_file_name_and_categories(tmp_path):
    frames = _frames(tmp_path)
    mask = np.zeros((20, 30), bool)
    mask[5:10, 3:12] = True
    data = {"images": [{"id": 7, "file_name": "x/0001_color.png", "width": 30, "height": 20}],
            "categories": [{"id": 1, "name": "person"}, {"id": 2, "name": "Mug"}],
            "annotations": [
                {"image_id": 7, "category_id": 2, "segmentation": rle_encode(mask), "score": 0.7},
                {"image_id": 7, "category_id": 2, "segmentation": [[3, 5, 11, 5, 11, 9, 3, 9]]},
                {"image_id": 7, "category_id": 1, "segmentation": rle_encode(mask)}]}
    path = tmp_path / "d.json"
    path.write_text(json.dumps(data))
    dets = load_detections(str(path), frames)
    assert dets.skipped == 1 and dets.for_frame(frames[0]) == []
    got = dets.for_frame(frames[1])
    assert [d.class_id for d in got] == [6, 6] and got[0].score == pytest.approx(0.7) and got[1].score == 1.0
    assert got[0].bbox.tolist() == [5, 3, 10, 12]
    assert got[1].mask[5:10, 3:12].all()


def test_coco_results_list_uses_frame_numbers(tmp_path):
    frames = _frames(tmp_path)
    mask = np.zeros((20, 30), bool)
    mask[1:4, 1:4] = True
    path = tmp_path / "r.json"
    path.write_text(json.dumps([{"image_id": 1, "category_id": 3, "segmentation": rle_encode(mask), "score": 0.5}]))
    dets = load_detections(str(path), frames)
    assert [d.class_id for d in dets.for_frame(frames[1])] == [3]  # 0001_color → image id 1


@pytest.mark.parametrize("payload, message", [
    ({"annotations": [{"image_id": 0, "category_id": 9, "segmentation": {"size": [20, 30], "counts": [600]}}]},
     "not a NOCS class id"),
    ({"annotations": [{"image_id": 0, "category_id": 1}]}, "has no mask"),
    ({"annotations": [{"image_id": 0, "category_id": 1, "segmentation": {"size": [20, 30], "counts": [5]}}]},
     "bad RLE"),
    ({"annotations": [{"category_id": 1}]}, "needs 'image_id'"),
    ({"images": [{"id": 1, "file_name": "zzz.png"}], "annotations": []}, "matches an input frame"),
    ({"foo": 1}, "'annotations' list"),
])
def test_malformed_coco_is_rejected(tmp_path, payload, message):
    frames = _frames(tmp_path)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(payload))
    with pytest.raises(DetectionsFormatError, match=message):
        load_detections(str(path), frames)


def test_not_json_and_missing(tmp_path):
    frames = _frames(tmp_path)
    (tmp_path / "x.json").write_text("{")
    with pytest.raises(DetectionsFormatError, match="not valid JSON"):
        load_detections(str(tmp_path / "x.json"), frames)
    with pytest.raises(FileNotFoundError):
        load_detections(str(tmp_path / "none.json"), frames)


def _nocs_result(n, image_path, h=20, w=30):
    masks = np.zeros((h, w, n), bool)
    for i in range(n):
        masks[2 + i:8 + i, 3:9, i] = True
    return {"pred_class_ids": np.arange(1, n + 1), "pred_bboxes": np.tile([2, 3, 8, 9], (n, 1)),
            "pred_scores": np.full(n, 0.8), "pred_masks": masks, "image_path": image_path,
            "gt_class_ids": np.array([1]), "gt_RTs": np.eye(4)[None], "gt_scales": np.ones((1, 3)) / np.sqrt(3)}


def test_nocs_folder_and_list(tmp_path):
    frames = _frames(tmp_path)
    folder = tmp_path / "seg"
    folder.mkdir()
    for i, n in enumerate((2, 1)):
        with open(folder / f"results_test_scene_1_{i:04d}.pkl", "wb") as fh:
            pickle.dump(_nocs_result(n, f"data/real/test/scene_1/{i:04d}"), fh)
    dets = load_detections(str(folder), frames)
    assert [d.class_id for d in dets.for_frame(frames[0])] == [1, 2]
    assert len(dets.for_frame(frames[1])) == 1 and "gt_RTs" in dets.extras_for(frames[1])
    assert dets.frame_size == (30, 20)
    single = tmp_path / "all.pkl"
    with open(single, "wb") as fh:
        pickle.dump([_nocs_result(1, "a/0000"), _nocs_result(3, "a/0001")], fh)
    assert len(load_detections(str(single), frames).for_frame(frames[1])) == 3


def test_malformed_nocs(tmp_path):
    frames = _frames(tmp_path)
    bad = _nocs_result(2, "a/0000")
    bad["pred_scores"] = np.ones(3)
    path = tmp_path / "b.pkl"
    with open(path, "wb") as fh:
        pickle.dump(bad, fh)
    with pytest.raises(DetectionsFormatError, match="pred_scores has 3 entries for 2"):
        load_detections(str(path), frames)
    del bad["pred_masks"]
    with open(path, "wb") as fh:
        pickle.dump(bad, fh)
    with pytest.raises(DetectionsFormatError, match="missing NOCS field"):
        load_detections(str(path), frames)
    path.write_bytes(b"garbage")
    with pytest.raises(DetectionsFormatError):
        load_detections(str(path), frames)


def test_gt_masks_from_sequence_layout(tmp_path):
    import cv2

    from lapose.formats import nocs_dataset as nd
    from pipeline.run.detections import load_gt_detections

    (tmp_path / "frames").mkdir()
    (tmp_path / "nocs").mkdir()
    mask = np.full((20, 30), nd.BACKGROUND_ID, np.uint8)
    mask[2:9, 4:12] = 1
    mask[10:18, 15:25] = 2
    for i in range(2):
        cv2.imwrite(str(tmp_path / "frames" / f"{i:06d}.png"), np.zeros((20, 30, 3), np.uint8))
    nd.write_mask(str(tmp_path / "nocs" / "000001_mask.png"), mask)
    nd.write_meta(str(tmp_path / "nocs" / "000001_meta.txt"), [nd.MetaRow(1, 6, "m"), nd.MetaRow(2, 0, "distractor")])
    label = nd.make_label([6], [1], ["m"], np.array([[2, 4, 9, 12]]), np.array([0.2]), np.eye(3)[None],
                          np.array([[0, 0, 1.0]]), sizes=np.array([[0.6, 0.6, 0.52]]))
    nd.write_label(str(tmp_path / "nocs" / "000001_label.pkl"), label)
    frames = list_frames(tmp_path)
    dets = load_gt_detections(frames)
    assert dets.for_frame(frames[0]) == []
    (inst,) = dets.for_frame(frames[1])
    assert inst.class_id == 6 and inst.bbox.tolist() == [2, 4, 9, 12] and inst.score == 1.0
    extras = dets.extras_for(frames[1])
    assert np.allclose(extras["gt_RTs"][0][:3, :3], 0.2 * np.eye(3)) and extras["gt_class_ids"].tolist() == [6]
    with pytest.raises(ValueError, match="--gt-masks"):
        (tmp_path / "other").mkdir()
        load_gt_detections(_frames(tmp_path / "other"))
