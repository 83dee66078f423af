"""Instance export (docs/formats.md §4): round trips, atomic replacement, foreign readers, CloudCompare fields."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ipens_plugin.formats.instances import (
    PlyError,
    instance_colour,
    read_labelled_cloud,
    read_ply_vertices,
    write_instances,
    write_ply_vertices,
)

TARGETS = [{"id": 1, "label": "leaf"}, {"id": 2, "label": "grain"}, {"id": 7, "label": "main stem"}]


def _cloud(n: int = 500, seed: int = 0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)) * 10.0
    colours = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    instance = rng.choice(np.array([0, 1, 2, 7], np.int32), size=n)
    score = rng.random(n).astype(np.float32)
    return points, colours, instance, score


def test_round_trip_keeps_every_field(tmp_path: Path) -> None:
    points, colours, instance, score = _cloud()
    out = write_instances(tmp_path / "out", points, colours, instance, score, TARGETS, "cm")
    cloud = read_labelled_cloud(out / "instances.ply")
    np.testing.assert_allclose(cloud.points, points.astype(np.float32), rtol=0, atol=0)
    np.testing.assert_array_equal(cloud.colours, colours)  # radiance colours are kept in instances.ply
    np.testing.assert_array_equal(cloud.instance, instance)
    np.testing.assert_array_equal(cloud.score, score)
    assert cloud.labels_by_id == {1: "leaf", 2: "grain", 7: "main stem"}
    assert cloud.units == "cm"
    # the export folder itself is accepted too
    assert read_labelled_cloud(out).units == "cm"


def test_target_notes_are_written_and_read_back(tmp_path: Path) -> None:
    points, colours, instance, score = _cloud()
    instance[instance == 2] = 0  # the grain ends with no points
    targets = [dict(t) for t in TARGETS]
    targets[1]["note"] = "no points: lifting gave it no voxel"
    out = write_instances(tmp_path / "out", points, colours, instance, score, targets, "cm")
    entries = {t["id"]: t for t in json.loads((out / "instances.json").read_text())["targets"]}
    assert entries[2]["n_points"] == 0 and entries[2]["note"] == targets[1]["note"]
    assert "note" not in entries[1] and "note" not in entries[7]
    for source in (out / "instances.ply", out / "instances"):
        assert read_labelled_cloud(source).notes_by_id == {2: targets[1]["note"]}


def test_header_types_and_json(tmp_path: Path) -> None:
    points, colours, instance, score = _cloud()
    out = write_instances(tmp_path / "out", points, colours, instance, score, TARGETS, "cm")
    raw = (out / "instances.ply").read_bytes()
    header = raw[: raw.index(b"end_header")].decode()
    assert "format binary_little_endian 1.0" in header
    for line in ("property float x", "property float y", "property float z", "property uchar red",
                 "property uchar green", "property uchar blue", "property int instance", "property float score"):
        assert line in header
    meta = json.loads((out / "instances.json").read_text())
    assert meta["units"] == "cm"
    assert [t["id"] for t in meta["targets"]] == [1, 2, 7]
    for t in meta["targets"]:
        assert t["n_points"] == int((instance == t["id"]).sum())
        assert t["color"] == list(instance_colour(t["id"]))
    files = sorted(p.name for p in (out / "instances").iterdir())
    assert files == ["1_leaf.ply", "2_grain.ply", "7_main-stem.ply"]
    per = read_ply_vertices(out / "instances" / "2_grain.ply")
    assert len(per["x"]) == int((instance == 2).sum())
    assert set(zip(per["red"], per["green"], per["blue"])) == {instance_colour(2)}


def test_instance_colours_are_distinct() -> None:
    colours = {instance_colour(i) for i in range(1, 201)}
    assert len(colours) == 200
    assert instance_colour(0) == (128, 128, 128)


def test_per_instance_folder_reads_back(tmp_path: Path) -> None:
    points, colours, instance, score = _cloud()
    out = write_instances(tmp_path / "out", points, colours, instance, score, TARGETS, "mm")
    cloud = read_labelled_cloud(out / "instances")
    assert cloud.units == "mm"  # from instances.json one level up
    assert cloud.labels_by_id == {1: "leaf", 2: "grain", 7: "main stem"}
    keep = instance > 0
    assert len(cloud.points) == int(keep.sum())
    for tid in (1, 2, 7):
        got = np.sort(cloud.points[cloud.instance == tid], axis=0)
        want = np.sort(points[instance == tid].astype(np.float32), axis=0)
        np.testing.assert_array_equal(got, want)
    # a bare folder without json: labels from the file names, default units
    bare = tmp_path / "bare"
    bare.mkdir()
    for f in (out / "instances").iterdir():
        (bare / f.name).write_bytes(f.read_bytes())
    cloud = read_labelled_cloud(bare)
    assert cloud.labels_by_id == {1: "leaf", 2: "grain", 7: "main-stem"}
    assert cloud.units == "unit"


def test_existing_output_refused_then_replaced_whole(tmp_path: Path) -> None:
    points, colours, instance, score = _cloud()
    out = tmp_path / "out"
    write_instances(out, points, colours, instance, score, TARGETS, "cm")
    with pytest.raises(FileExistsError):
        write_instances(out, points, colours, instance, score, TARGETS, "cm")
    (out / "stray.txt").write_text("from an older run")
    points2, colors2, instance2, score2 = _cloud(50, seed=1)
    instance2[:] = np.where(instance2 == 7, 0, instance2)
    write_instances(out, points2, colors2, instance2, score2, TARGETS[:2], "m", overwrite=True)
    assert not (out / "stray.txt").exists()
    assert sorted(p.name for p in (out / "instances").iterdir()) == ["1_leaf.ply", "2_grain.ply"]
    assert read_labelled_cloud(out).units == "m"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folders left behind


def test_bad_input_writes_nothing(tmp_path: Path) -> None:
    points, colours, instance, score = _cloud()
    instance[0] = 99
    with pytest.raises(ValueError, match="99"):
        write_instances(tmp_path / "out", points, colours, instance, score, TARGETS, "cm")
    points[1, 0] = np.nan
    instance[0] = 0
    with pytest.raises(ValueError, match="NaN"):
        write_instances(tmp_path / "out", points, colours, instance, score, TARGETS, "cm")
    with pytest.raises(ValueError, match="duplicate"):
        write_instances(tmp_path / "out", points[2:], colours[2:], instance[2:], score[2:],
                        TARGETS + [{"id": 1, "label": "x"}], "cm")
    assert list(tmp_path.iterdir()) == []


def test_open3d_and_trimesh_read_what_we_write(tmp_path: Path) -> None:
    open3d = pytest.importorskip("open3d")
    trimesh = pytest.importorskip("trimesh")
    points, colours, instance, score = _cloud()
    out = write_instances(tmp_path / "out", points, colours, instance, score, TARGETS, "cm")
    pcd = open3d.io.read_point_cloud(str(out / "instances.ply"))
    np.testing.assert_allclose(np.asarray(pcd.points), points.astype(np.float32), atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.colors) * 255.0, colours, atol=0.5)
    tpc = trimesh.load(str(out / "instances.ply"))
    np.testing.assert_allclose(np.asarray(tpc.vertices), points.astype(np.float32), atol=1e-6)
    attrs = tpc.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    assert attrs is not None and np.array_equal(attrs["instance"], instance)
    grain = open3d.io.read_point_cloud(str(out / "instances" / "2_grain.ply"))
    assert len(grain.points) == int((instance == 2).sum())


def test_reads_foreign_writers_and_cloudcompare_fields(tmp_path: Path) -> None:
    open3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(3)
    pts = rng.random((40, 3))
    # Open3D writes double x y z and, with colours, uchar red green blue; no instance field
    pcd = open3d.geometry.PointCloud(open3d.utility.Vector3dVector(pts))
    open3d.io.write_point_cloud(str(tmp_path / "o3d.ply"), pcd, write_ascii=True)
    fields = read_ply_vertices(tmp_path / "o3d.ply")
    np.testing.assert_allclose(np.stack([fields["x"], fields["y"], fields["z"]], 1), pts, atol=1e-6)
    with pytest.raises(PlyError, match="no instance field"):
        read_labelled_cloud(tmp_path / "o3d.ply")
    # CloudCompare: float scalar field named scalar_Instance, big-endian works too
    ids = rng.integers(0, 4, size=40).astype(np.float32)
    header = ("ply\nformat binary_big_endian 1.0\nelement vertex 40\nproperty float x\nproperty float y\n"
              "property float z\nproperty float scalar_Instance\nend_header\n")
    body = np.empty(40, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("s", ">f4")])
    body["x"], body["y"], body["z"], body["s"] = pts[:, 0], pts[:, 1], pts[:, 2], ids
    (tmp_path / "cc.ply").write_bytes(header.encode() + body.tobytes())
    cloud = read_labelled_cloud(tmp_path / "cc.ply")
    np.testing.assert_array_equal(cloud.instance, ids.astype(np.int32))
    assert set(cloud.labels_by_id) == set(int(i) for i in np.unique(ids) if i > 0)
    assert cloud.units == "unit"
    # an int field named `label`
    write_ply_vertices(tmp_path / "lab.ply", [("x", pts[:, 0].astype(np.float32)), ("y", pts[:, 1].astype(np.float32)),
                                              ("z", pts[:, 2].astype(np.float32)), ("label", ids.astype(np.int32))])
    assert np.array_equal(read_labelled_cloud(tmp_path / "lab.ply").instance, ids.astype(np.int32))


def test_truncated_and_garbage_files_fail_clearly(tmp_path: Path) -> None:
    points, colours, instance, score = _cloud()
    out = write_instances(tmp_path / "out", points, colours, instance, score, TARGETS, "cm")
    raw = (out / "instances.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[:-10])
    with pytest.raises(PlyError, match="truncated"):
        read_labelled_cloud(tmp_path / "cut.ply")
    (tmp_path / "junk.ply").write_text("hello")
    with pytest.raises(PlyError, match="not a PLY"):
        read_labelled_cloud(tmp_path / "junk.ply")
    (tmp_path / "photo.ply").write_bytes(b"\xff\xd8\xff\xe0 a JPEG renamed\n\x00\x01")
    with pytest.raises(PlyError, match="not a PLY"):
        read_labelled_cloud(tmp_path / "photo.ply")
    with pytest.raises(PlyError, match="no such"):
        read_labelled_cloud(tmp_path / "missing.ply")
