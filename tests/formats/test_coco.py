"""lapose.formats.coco: RLE and polygon masks, categories, images and annotations (no frames, no Blender)."""
import numpy as np
import pytest

from lapose.formats import coco
from lapose.formats.coco import _rle_counts_from_string, rle_decode, rle_encode
from lapose.formats.detections import DetectionsFormatError


def _uncompressed_counts(mask):
    flat = mask.T.reshape(-1)
    counts, current, run = [], False, 0
    for v in flat:
        if v == current:
            run += 1
        else:
            counts.append(run)
            current, run = v, 1
    counts.append(run)
    return counts


def test_rle_round_trip_and_uncompressed_counts():
    rng = np.random.default_rng(1)
    for _ in range(30):
        mask = rng.random((17, 23)) < rng.uniform(0.05, 0.95)
        rle = rle_encode(mask)
        assert np.array_equal(rle_decode(rle), mask)
        # the compressed string decodes to the plain column-major run lengths
        assert _rle_counts_from_string(rle["counts"]) == _uncompressed_counts(mask)
        assert np.array_equal(rle_decode({"size": [17, 23], "counts": _uncompressed_counts(mask)}), mask)
    with pytest.raises(ValueError, match="sum"):
        rle_decode({"size": [4, 4], "counts": [3, 2]})


def test_polygons_rasterise_in_pixel_coordinates():
    mask = coco.polygons_to_mask([[2, 1, 6, 1, 6, 4, 2, 4]], 8, 10)
    assert mask.shape == (8, 10) and mask[1:5, 2:7].all() and mask.sum() == 20
    with pytest.raises(ValueError, match="even count"):
        coco.polygons_to_mask([[1, 2, 3]], 8, 10)
    with pytest.raises(ValueError, match="at least 3"):
        coco.polygons_to_mask([[1, 2, 3, 4]], 8, 10)


def _dataset():
    mask = np.zeros((6, 8), bool)
    mask[1:4, 2:5] = True
    return {"images": [{"id": 1, "file_name": "a/0001.png", "width": 8, "height": 6},
                       {"id": 2, "file_name": "0002.png"}],
            "categories": [{"id": 10, "name": "Mug"}, {"id": 11, "name": "person"}],
            "annotations": [{"image_id": 1, "category_id": 10, "segmentation": rle_encode(mask), "score": 0.75},
                            {"image_id": 2, "category_id": 11, "segmentation": [[0, 0, 1, 0, 1, 1]]},
                            {"image_id": 2, "category_id": 10, "segmentation": [[0, 0, 4, 0, 4, 3, 0, 3]]}]}


def test_dataset_categories_map_by_name_and_others_are_skipped():
    parsed = coco.read_coco("d.json", _dataset())
    assert parsed.class_of == {10: 6, 11: None}  # mug is NOCS class 6
    assert [(i.id, i.file_name) for i in parsed.images] == [(1, "a/0001.png"), (2, "0002.png")]
    assert coco.image_size(parsed.images[0], "d.json") == (8, 6) and coco.image_size(parsed.images[1], "d.json") is None
    skipped = [0]
    anns = list(coco.annotations(parsed, skipped))
    assert [(a.image_id, a.class_id, a.index) for a in anns] == [(1, 6, 0), (2, 6, 2)] and skipped == [1]
    mask = coco.decode_segmentation(anns[0].entry["segmentation"], None, None, anns[0].where)
    assert mask.sum() == 9 and coco.annotation_score(anns[0].entry, anns[0].where) == 0.75
    assert coco.annotation_score(anns[1].entry, anns[1].where) == 1.0  # ground truth carries no score
    with pytest.raises(DetectionsFormatError, match="annotation 2: polygon masks need the image 'width'"):
        coco.decode_segmentation(anns[1].entry["segmentation"], None, None, anns[1].where)


def test_results_list_uses_nocs_class_ids():
    parsed = coco.read_coco("r.json", [{"image_id": 3, "category_id": 2, "segmentation": {"size": [2, 2], "counts": [4]}}])
    assert parsed.images is None and parsed.class_of is None
    (ann,) = coco.annotations(parsed)
    assert (ann.image_id, ann.class_id) == (3, 2)


@pytest.mark.parametrize("data, message", [
    ({"images": []}, "needs an 'annotations' list"),
    ({"annotations": {}}, "'annotations' must be a list"),
    ({"annotations": [], "categories": [{"id": 1}]}, "every category needs 'id' and 'name'"),
    ({"annotations": [], "images": [{"id": 1}]}, "every image needs 'id' and 'file_name'"),
    ({"annotations": [], "images": [{"id": 1, "file_name": ""}]}, "'file_name' must be a non-empty string"),
    ({"annotations": [], "images": [{"id": 1.5, "file_name": "a.png"}]}, "'id' must be an integer"),
])
def test_bad_layouts_name_the_entry(data, message):
    with pytest.raises(DetectionsFormatError, match=message):
        coco.read_coco("bad.json", data)


@pytest.mark.parametrize("ann, message", [
    ({"image_id": 1}, "annotation 0 needs 'image_id' and 'category_id'"),
    ({"image_id": 1, "category_id": 99}, "category_id 99 is not in 'categories'"),
    ({"image_id": "one", "category_id": 10}, "'image_id' must be an integer"),
])
def test_bad_annotations_name_the_field(ann, message):
    parsed = coco.read_coco("bad.json", {"annotations": [ann], "categories": [{"id": 10, "name": "can"}]})
    with pytest.raises(DetectionsFormatError, match=message):
        list(coco.annotations(parsed))


def test_bad_scores_sizes_and_masks():
    with pytest.raises(DetectionsFormatError, match="outside"):
        coco.annotation_score({"score": 1.5}, "x")
    with pytest.raises(DetectionsFormatError, match="finite number"):
        coco.annotation_score({"score": "high"}, "x")
    image = coco.CocoImage(1, "a.png", {"id": 1, "file_name": "a.png", "width": 0, "height": 4})
    with pytest.raises(DetectionsFormatError, match="must be positive"):
        coco.image_size(image, "bad.json")
    with pytest.raises(DetectionsFormatError, match="needs 'size' and 'counts'"):
        coco.decode_segmentation({"counts": [1]}, None, None, "x")
    with pytest.raises(DetectionsFormatError, match="bad RLE mask"):
        coco.decode_segmentation({"size": [2, 2], "counts": [1]}, None, None, "x")
    with pytest.raises(DetectionsFormatError, match="has no mask"):
        coco.decode_segmentation(None, None, None, "x")
