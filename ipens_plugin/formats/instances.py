"""Instance export files (docs/formats.md §4): write and read labelled point clouds.

`OUT/instances.ply` keeps the radiance-field colours of every point (it is the
plant as captured, with an `instance` and a `score` field per point); the
per-target files `OUT/instances/<id>_<label>.ply` and the `color` entries of
`OUT/instances.json` carry each target's own instance colour from
`ipens_plugin.formats.palette.instance_color` (the viewer's colours too), so
that loading the folder in a viewer shows the organs apart.

All coordinates are in the dataset frame and units. PLY I/O is plyfile's: binary
little-endian output, and input in ASCII or binary (either endianness) as written by
Open3D, trimesh, CloudCompare and this module; its errors become `PlyError`s naming the file.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
from plyfile import PlyData, PlyElement, PlyElementParseError, PlyHeaderParseError, PlyListProperty

from ipens_plugin.formats.atomic import atomic_directory, atomic_write_bytes
from ipens_plugin.formats.palette import instance_colour
from ipens_plugin.geometry.units import DEFAULT_UNITS

UNKNOWN_LABEL = "unknown"
"""Label of an instance whose label no file names (e.g. a bare CloudCompare scalar field)."""

INSTANCE_FIELD_NAMES = (
    "instance",
    "scalar_instance",
    "instance_id",
    "scalar_instance_id",
    "label",
    "scalar_label",
    "class",
    "scalar_class",
)
"""Accepted names of the per-point instance field, in order of preference (compared case-insensitively)."""
SCORE_FIELD_NAMES = ("score", "scalar_score")


class PlyError(ValueError):
    """A PLY file or folder that cannot be read as a labelled point cloud; the message names the file."""


class LabelledCloud(NamedTuple):
    """A labelled point cloud in dataset frame and units, with what instances.json says of its targets."""

    points: np.ndarray
    """[N, 3] float64 positions."""
    colours: np.ndarray
    """[N, 3] uint8 colours."""
    instance: np.ndarray
    """[N] int32 instance id, 0 = none."""
    score: np.ndarray
    """[N] float32 score (1 where the file has none)."""
    labels_by_id: Dict[int, str]
    """Label of each instance id present (or listed in instances.json)."""
    units: str
    notes_by_id: Dict[int, str]
    """The instances.json `note` of each target that has one (why it has no or few points)."""


def safe_label(label: str) -> str:
    """The label as it appears in a file name: runs of anything but letters, digits, '-' become '-'."""
    cleaned = re.sub(r"[^A-Za-z0-9\-]+", "-", str(label)).strip("-")
    return cleaned or UNKNOWN_LABEL


# ---------------------------------------------------------------------------------------------
# Generic vertex-only PLY
# ---------------------------------------------------------------------------------------------


def write_ply_vertices(path: Path, fields: Sequence[Tuple[str, np.ndarray]]) -> None:
    """Write a binary little-endian PLY with one `vertex` element; each field is (name, [N] array).

    The array dtypes decide the PLY types (float32 -> float, uint8 -> uchar, int32 -> int, ...).
    Written atomically.
    """
    if not fields:
        raise ValueError("write_ply_vertices needs at least one field")
    n = len(fields[0][1])
    arrays = [(name, np.asarray(arr)) for name, arr in fields]
    for name, arr in arrays:
        if arr.ndim != 1 or len(arr) != n:
            raise ValueError(f"field {name!r} has shape {arr.shape}, expected ({n},)")
    record = np.empty(n, dtype=[(name, arr.dtype.newbyteorder("<")) for name, arr in arrays])
    for name, arr in arrays:
        record[name] = arr
    ply = PlyData([PlyElement.describe(record, "vertex")], text=False, byte_order="<",
                  comments=["written by ipens_plugin.formats.instances"])
    buffer = io.BytesIO()
    ply.write(buffer)
    atomic_write_bytes(Path(path), buffer.getvalue())


def read_ply_vertices(path: Path) -> Dict[str, np.ndarray]:
    """Read the `vertex` element of a PLY file (ASCII or binary, either endianness) as
    {property name: [N] array in native byte order}.

    Other elements (faces, edges) are skipped. List properties on the vertex element are refused.
    """
    path = Path(path)
    try:
        # Memory-mapped: plyfile's other binary path reads row by row. The fields are copied out.
        ply = PlyData.read(path, mmap="c")
    except OSError as err:
        raise PlyError(f"{path}: cannot read ({err.strerror})") from err
    except UnicodeDecodeError as err:  # e.g. an image renamed .ply: PLY headers are ASCII
        raise PlyError(f"{path}: not a PLY file (non-ASCII bytes where PLY has text)") from err
    except PlyHeaderParseError as err:
        if err.message == "expected 'ply'":
            raise PlyError(f"{path}: not a PLY file") from err
        raise PlyError(f"{path}: bad PLY header ({err})") from err
    except PlyElementParseError as err:
        if err.message == "early end-of-file":
            raise PlyError(f"{path}: truncated PLY ({err})") from err
        raise PlyError(f"{path}: bad PLY data ({err})") from err
    if "vertex" not in ply:
        raise PlyError(f"{path}: PLY has no vertex element")
    vertex = ply["vertex"]
    if any(isinstance(p, PlyListProperty) for p in vertex.properties):
        raise PlyError(f"{path}: vertex element has list properties")
    return {p.name: vertex[p.name].astype(vertex[p.name].dtype.newbyteorder("=")) for p in vertex.properties}


# ---------------------------------------------------------------------------------------------
# Instance export (docs/formats.md §4)
# ---------------------------------------------------------------------------------------------


def _labelled_fields(points: np.ndarray, colours: np.ndarray, instance: np.ndarray, score: np.ndarray
                     ) -> List[Tuple[str, np.ndarray]]:
    return [("x", points[:, 0].astype(np.float32)), ("y", points[:, 1].astype(np.float32)),
            ("z", points[:, 2].astype(np.float32)), ("red", colours[:, 0].astype(np.uint8)),
            ("green", colours[:, 1].astype(np.uint8)), ("blue", colours[:, 2].astype(np.uint8)),
            ("instance", instance.astype(np.int32)), ("score", score.astype(np.float32))]


def write_instances(out_dir: Path, points_xyz: np.ndarray, colours_rgb: np.ndarray, instance: np.ndarray,
                    score: np.ndarray, targets: Sequence[Dict], units: str, overwrite: bool = False) -> Path:
    """Write an instance export (docs/formats.md §4) into `out_dir`, atomically, and return `out_dir`.

    points_xyz: [N, 3] dataset frame and units; colors_rgb: [N, 3] uint8 radiance colours (kept
    in instances.ply); instance: [N] int32, 0 = none; score: [N] float32; targets: [{"id", "label"}, optionally
    "note"], the note saying why a target has no or few points.
    Everything is written to a temporary folder beside `out_dir` and renamed into place. An existing
    non-empty `out_dir` is refused unless `overwrite`, in which case it is replaced whole.
    """
    out_dir = Path(out_dir)
    points = np.asarray(points_xyz, dtype=np.float64)
    colours = np.asarray(colours_rgb)
    inst = np.asarray(instance)
    sc = np.asarray(score, dtype=np.float32)
    n = len(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_xyz has shape {points.shape}, expected (N, 3)")
    if colours.shape != (n, 3):
        raise ValueError(f"colours_rgb has shape {colours.shape}, expected ({n}, 3)")
    if inst.shape != (n,) or sc.shape != (n,):
        raise ValueError(f"instance {inst.shape} and score {sc.shape} must both have shape ({n},)")
    if not np.all(np.isfinite(points)):
        raise ValueError("points_xyz contains NaN or infinite values")
    if colours.dtype != np.uint8 and (colours.min(initial=0) < 0 or colours.max(initial=0) > 255):
        raise ValueError("colors_rgb must be uint8 (0..255)")
    inst = inst.astype(np.int32)
    ids: List[int] = []
    labels: List[str] = []
    notes: Dict[int, str] = {int(t["id"]): str(t["note"]) for t in targets if t.get("note")}
    for t in targets:
        tid, label = int(t["id"]), str(t["label"])
        if tid <= 0:
            raise ValueError(f"target id {tid} must be a positive integer")
        if tid in ids:
            raise ValueError(f"duplicate target id {tid}")
        ids.append(tid)
        labels.append(label)
    stray = np.setdiff1d(np.unique(inst), np.array([0] + ids, dtype=np.int32))
    if len(stray):
        raise ValueError(f"instance ids {stray.tolist()} are not among the targets {ids}")
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise FileExistsError(f"{out_dir} exists and is not empty; pass overwrite=True to replace it")

    with atomic_directory(out_dir) as tmp:
        write_ply_vertices(tmp / "instances.ply", _labelled_fields(points, colours, inst, sc))
        (tmp / "instances").mkdir()
        entries = []
        for tid, label in zip(ids, labels):
            sel = inst == tid
            k = int(sel.sum())
            colour = instance_colour(tid)
            write_ply_vertices(tmp / "instances" / f"{tid}_{safe_label(label)}.ply",
                               _labelled_fields(points[sel], np.tile(np.array(colour, np.uint8), (k, 1)),
                                                inst[sel], sc[sel]))
            entries.append({"id": tid, "label": label, "n_points": k, "color": list(colour),
                            **({"note": notes[tid]} if tid in notes else {})})
        (tmp / "instances.json").write_text(json.dumps({"units": str(units), "targets": entries}, indent=2) + "\n")
    return out_dir


def _find_field(fields: Dict[str, np.ndarray], candidates: Sequence[str]) -> Optional[str]:
    lower = {k.lower(): k for k in fields}
    for c in candidates:
        if c in lower:
            return lower[c]
    return None


def _fields_to_arrays(path: Path, fields: Dict[str, np.ndarray]
                      ) -> Tuple[np.ndarray, Optional[np.ndarray], Optional[np.ndarray], Optional[np.ndarray]]:
    """(points, colours or None, instance or None, score or None) from a vertex field dict."""
    for axis in "xyz":
        if axis not in fields:
            raise PlyError(f"{path}: vertex element has no {axis!r} property")
    points = np.stack([fields["x"], fields["y"], fields["z"]], axis=1).astype(np.float64)
    colours = None
    for names in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(n in fields for n in names):
            rgb = np.stack([fields[n] for n in names], axis=1)
            if np.issubdtype(rgb.dtype, np.floating) and rgb.size and rgb.max() <= 1.0:
                rgb = rgb * 255.0
            colours = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
            break
    inst_name = _find_field(fields, INSTANCE_FIELD_NAMES)
    instance = None
    if inst_name is not None:
        raw = fields[inst_name].astype(np.float64)
        if not np.all(np.isfinite(raw)):
            raise PlyError(f"{path}: instance field {inst_name!r} has NaN values")
        instance = np.round(raw).astype(np.int32)
        if instance.size and instance.min() < 0:
            raise PlyError(f"{path}: instance field {inst_name!r} has negative ids")
    score_name = _find_field(fields, SCORE_FIELD_NAMES)
    score = fields[score_name].astype(np.float32) if score_name is not None else None
    return points, colours, instance, score


def _read_json_meta(path: Path) -> Tuple[Dict[int, str], Optional[str], Dict[int, str]]:
    """(labels, units, notes) of an instances.json."""
    try:
        meta = json.loads(path.read_text())
        labels = {int(t["id"]): str(t["label"]) for t in meta.get("targets", [])}
        notes = {int(t["id"]): str(t["note"]) for t in meta.get("targets", []) if t.get("note")}
        units = meta.get("units")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise PlyError(f"{path}: not an instances.json ({err})") from err
    return labels, (str(units) if units is not None else None), notes


_PER_INSTANCE_NAME = re.compile(r"^(\d+)_(.+)\.ply$", re.IGNORECASE)


def read_labelled_cloud(path: Path) -> LabelledCloud:
    """Read a labelled cloud: an instances.ply (with instances.json beside it, if any), an export
    folder holding instances.ply, a folder of per-instance `<id>_<label>.ply` files, or a
    CloudCompare-style PLY whose scalar field (`scalar_instance`, `instance`, `label`, ...; float or
    int, rounded) holds instance ids. Labels and units come from instances.json where present.
    """
    path = Path(path)
    if not path.exists():
        raise PlyError(f"{path}: no such file or folder")
    if path.is_dir():
        if (path / "instances.ply").is_file():
            return read_labelled_cloud(path / "instances.ply")
        return _read_instance_folder(path)
    fields = read_ply_vertices(path)
    points, colours, instance, score = _fields_to_arrays(path, fields)
    if instance is None:
        raise PlyError(f"{path}: no instance field (looked for {', '.join(INSTANCE_FIELD_NAMES)}, any case)")
    n = len(points)
    labels: Dict[int, str] = {}
    notes: Dict[int, str] = {}
    units: Optional[str] = None
    for meta in (path.with_suffix(".json"), path.parent / "instances.json"):
        if meta.is_file():
            labels, units, notes = _read_json_meta(meta)
            break
    name_match = _PER_INSTANCE_NAME.match(path.name)
    for i in np.unique(instance):
        if i > 0 and int(i) not in labels:
            own_file = name_match is not None and int(name_match.group(1)) == int(i)
            labels[int(i)] = name_match.group(2) if own_file else UNKNOWN_LABEL
    return LabelledCloud(points, colours if colours is not None else np.full((n, 3), 160, np.uint8), instance,
                         score if score is not None else np.ones(n, np.float32), labels, units or DEFAULT_UNITS, notes)


def _read_instance_folder(folder: Path) -> LabelledCloud:
    files = sorted(p for p in folder.iterdir() if p.is_file() and _PER_INSTANCE_NAME.match(p.name))
    if not files:
        raise PlyError(f"{folder}: no instances.ply and no <id>_<label>.ply files")
    json_labels: Dict[int, str] = {}
    notes: Dict[int, str] = {}
    units: Optional[str] = None
    for meta in (folder / "instances.json", folder.parent / "instances.json"):
        if meta.is_file():
            json_labels, units, notes = _read_json_meta(meta)
            break
    parts_p, parts_c, parts_i, parts_s = [], [], [], []
    labels: Dict[int, str] = {}
    for f in files:
        m = _PER_INSTANCE_NAME.match(f.name)
        assert m is not None
        tid = int(m.group(1))
        if tid <= 0:
            raise PlyError(f"{f}: instance id must be positive")
        if tid in labels:
            raise PlyError(f"{f}: instance id {tid} appears in more than one file")
        labels[tid] = json_labels.get(tid, m.group(2))
        points, colours, _, score = _fields_to_arrays(f, read_ply_vertices(f))
        k = len(points)
        parts_p.append(points)
        parts_c.append(colours if colours is not None else np.tile(np.array(instance_colour(tid), np.uint8), (k, 1)))
        parts_i.append(np.full(k, tid, np.int32))
        parts_s.append(score if score is not None else np.ones(k, np.float32))
    return LabelledCloud(np.concatenate(parts_p), np.concatenate(parts_c), np.concatenate(parts_i),
                         np.concatenate(parts_s), labels, units or DEFAULT_UNITS, notes)
