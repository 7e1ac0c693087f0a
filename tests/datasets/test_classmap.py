"""Class map: the default tables, YAML overrides and the errors of a bad file."""

from __future__ import annotations

import pytest

from dqi.datasets.classmap import COCO_CATEGORIES, VOCABULARY, ClassMap
from dqi.errors import ConfigError


def test_default_maps_each_source_to_the_vocabulary():
    cm = ClassMap.default()
    assert cm.map("kitti", "Car") == "car"
    assert cm.map("kitti", "Person_sitting") == "pedestrian"
    assert cm.map("kitti", "Tram") == "train"
    assert cm.map("kitti", "Misc") is None
    assert cm.map("bdd100k", "rider") == "cyclist"
    assert cm.map("bdd100k", "traffic sign") == "traffic sign"
    assert cm.map("nuscenes", "human.pedestrian.adult") == "pedestrian"
    assert cm.map("nuimages", "vehicle.bus.rigid") == "bus"
    assert cm.map("nuscenes", "movable_object.barrier") is None
    assert cm.map("coco", "person") == "pedestrian"
    assert cm.map("coco", "stop sign") == "traffic sign"
    assert cm.map("coco", "giraffe") is None


def test_every_default_target_is_in_the_vocabulary():
    for source, table in ClassMap.default().tables.items():
        for name, target in table.items():
            assert target is None or target in VOCABULARY, (source, name, target)


def test_coco_categories_are_the_80_classes():
    assert len(COCO_CATEGORIES) == 80
    assert COCO_CATEGORIES[1] == "person" and COCO_CATEGORIES[90] == "toothbrush" and 12 not in COCO_CATEGORIES


def test_vocabulary_names_map_to_themselves_in_any_source():
    cm = ClassMap.default()
    assert cm.map("kitti", "traffic_light") == "traffic light"
    assert cm.map("coco", "Cyclist") == "cyclist"
    assert cm.map("bdd100k", "unknown thing") is None


def test_unknown_source_raises_with_close_match():
    with pytest.raises(ConfigError, match="did you mean kitti"):
        ClassMap.default().map("kiti", "Car")


def test_yaml_overrides_entries_over_the_defaults(tmp_path):
    path = tmp_path / "map.yaml"
    path.write_text("kitti:\n  Misc: van\n  Tram: null\ncoco:\n  giraffe: Traffic Sign\n")
    cm = ClassMap.from_yaml(path)
    assert cm.map("kitti", "Misc") == "van"
    assert cm.map("kitti", "Tram") is None
    assert cm.map("kitti", "Car") == "car"
    assert cm.map("coco", "giraffe") == "traffic sign"


def test_yaml_base_empty_starts_from_nothing(tmp_path):
    path = tmp_path / "map.yaml"
    path.write_text("base: empty\nkitti:\n  Misc: car\n")
    cm = ClassMap.from_yaml(path)
    assert cm.map("kitti", "Misc") == "car"
    assert cm.map("kitti", "Tram") is None  # no default entry; not a vocabulary name either
    assert cm.map("coco", "person") is None


@pytest.mark.parametrize("text, message", [
    ("kiti:\n  Car: car\n", "unknown key 'kiti' \\(did you mean kitti"),
    ("kitti:\n  Car: carr\n", "'carr' is not a vocabulary class \\(did you mean car"),
    ("kitti: [Car]\n", "kitti must map names"),
    ("- kitti\n", "a class map is a mapping"),
    ("base: full\n", "base must be"),
    ("kitti: {Car: [car]}\n", "is not a vocabulary class"),
    ("kitti: {Car: car\n", "not valid YAML"),
])
def test_bad_yaml_raises_config_error_naming_the_file(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        ClassMap.from_yaml(path)
    assert str(path) in str(info.value)


def test_missing_yaml_raises(tmp_path):
    with pytest.raises(ConfigError, match="cannot read class map"):
        ClassMap.from_yaml(tmp_path / "none.yaml")
