"""PLY meshes with numpy only: the job folder's ``coarse.ply`` and stage-3 snapshots inside Blender.

Blender's Python has no trimesh, so the add-on reads and writes the job's PLY files with this module
(imported through addon/_core.py); the core's own mesh I/O (``mesh/io.py``) goes through trimesh.
It reads what trimesh (and most tools) write — ascii or binary, either byte order, any scalar vertex
properties, polygon lists (fan-triangulated) — and writes binary little-endian PLY with double
coordinates, which trimesh reads back. Meshes are in the normalised, Z-up frame (docs/conventions.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..job.errors import InputError
from ..job.folder import atomic_write_bytes

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def encode_ply(vertices: np.ndarray, faces: np.ndarray, scalars: dict[str, np.ndarray] | None = None) -> bytes:
    """(V, 3) vertices and (F, 3) triangles → binary little-endian PLY bytes (double coordinates);
    ``scalars`` adds float vertex properties (name → (V,), e.g. ``region``).

    Without ``scalars`` the header is the one the add-on has always written: the same mesh gives the
    same bytes, so the stage hashes of existing jobs (content hashes of coarse.ply) stay valid.
    """
    v = np.asarray(vertices, dtype="<f8").reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    names = list(scalars or {})
    vrec = np.zeros(len(v), dtype=[("p", "<f8", (3,))] + [(n, "<f4") for n in names])
    vrec["p"] = v
    for n in names:
        vrec[n] = np.asarray(scalars[n], dtype=np.float32).reshape(len(v))
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment MeshRefine (Blender add-on)\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        + "".join(f"property float {n}\n" for n in names)
        + f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    return header.encode("ascii") + vrec.tobytes() + rec.tobytes()


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write the mesh to ``path`` atomically (readers see the old file or the whole new one)."""
    atomic_write_bytes(Path(path), encode_ply(vertices, faces))


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """PLY file → ((V, 3) float64 vertices, (F, 3) int64 triangles)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read mesh {p}: {e.strerror or e}", "rerun the stage that writes it") from e
    try:
        return _parse(data)
    except (ValueError, IndexError, KeyError) as e:
        raise InputError(f"{p.name} is not a readable PLY mesh ({e})", "rerun the stage that writes it") from e


def read_ply_vertex_property(path: str | Path, name: str) -> np.ndarray | None:
    """The scalar vertex property ``name`` of a PLY file as (V,) float64, or None when it has none."""
    p = Path(path)
    try:
        verts = _elements(p.read_bytes()).get("vertex")
    except OSError as e:
        raise InputError(f"cannot read {p}: {e.strerror or e}", "check the path") from e
    except (ValueError, IndexError, KeyError) as e:
        raise InputError(f"{p.name} is not a readable PLY file ({e})", "export it again as PLY") from e
    if verts is None or name not in verts:
        return None
    return np.asarray(verts[name], dtype=np.float64)


def _parse(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    out = _elements(data)
    verts = out.get("vertex")
    if verts is None:
        raise ValueError("no vertex element")
    v = np.stack([verts["x"], verts["y"], verts["z"]], axis=1).astype(np.float64)
    face = out.get("face", {})
    polys = face.get("vertex_indices", face.get("vertex_index", []))
    return v, _triangulate(polys)


def _elements(data: bytes) -> dict:
    """Every element of a PLY file: element name → property name → values."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError("no PLY header")
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt = "ascii"
    elements: list[dict] = []
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
        elif tok[0] == "property":
            if tok[1] == "list":
                elements[-1]["props"].append((tok[4], "list", _TYPES[tok[2]], _TYPES[tok[3]]))
            else:
                elements[-1]["props"].append((tok[2], _TYPES[tok[1]], None, None))
    if fmt == "ascii":
        out = _parse_ascii(data[body_start:], elements)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        out = _parse_binary(data, body_start, elements, order)
    return out


def _parse_binary(data: bytes, pos: int, elements: list[dict], order: str) -> dict:
    out: dict = {}
    for el in elements:
        n = el["count"]
        if not any(kind == "list" for _, kind, _, _ in el["props"]):
            dt = np.dtype([(name, order + t) for name, t, _, _ in el["props"]])
            arr = np.frombuffer(data, dtype=dt, count=n, offset=pos)
            pos += dt.itemsize * n
            out[el["name"]] = {name: arr[name] for name, _, _, _ in el["props"]}
            continue
        # Lists: try a constant list length (the usual all-triangles case), else row by row.
        fields, lists = _fixed_list_dtype(data, pos, el, order)
        if fields is not None:
            arr = np.frombuffer(data, dtype=fields, count=n, offset=pos)
            if all((arr[f"{name}_n"] == k).all() for name, k in lists.items()):
                pos += fields.itemsize * n
                out[el["name"]] = {name: np.asarray(arr[name]) for name in lists}
                continue
        rows: dict[str, list] = {name: [] for name, kind, _, _ in el["props"] if kind == "list"}
        for _ in range(n):
            for name, kind, ct, it in el["props"]:
                if kind == "list":
                    cdt = np.dtype(order + ct)
                    k = int(np.frombuffer(data, cdt, 1, pos)[0])
                    pos += cdt.itemsize
                    idt = np.dtype(order + it)
                    rows[name].append(np.frombuffer(data, idt, k, pos))
                    pos += idt.itemsize * k
                else:
                    pos += np.dtype(kind).itemsize
        out[el["name"]] = rows
    return out


def _fixed_list_dtype(data: bytes, pos: int, el: dict, order: str):
    """Structured dtype for rows whose lists all have the length of the first row's."""
    fields, lists, p = [], {}, pos
    for name, kind, ct, it in el["props"]:
        if kind == "list":
            cdt = np.dtype(order + ct)
            if p + cdt.itemsize > len(data):
                return None, {}
            k = int(np.frombuffer(data, cdt, 1, p)[0])
            fields += [(f"{name}_n", order + ct), (name, order + it, (k,))]
            lists[name] = k
            p += cdt.itemsize + np.dtype(order + it).itemsize * k
        else:
            fields.append((name, order + kind))
            p += np.dtype(kind).itemsize
    dt = np.dtype(fields)
    if pos + dt.itemsize * el["count"] > len(data):
        return None, {}
    return dt, lists


def _parse_ascii(body: bytes, elements: list[dict]) -> dict:
    tokens = body.split()
    pos = 0
    out: dict = {}
    for el in elements:
        props = el["props"]
        if not any(kind == "list" for _, kind, _, _ in props):
            k = len(props)
            arr = np.array(tokens[pos : pos + k * el["count"]], dtype=np.float64).reshape(el["count"], k)
            pos += k * el["count"]
            out[el["name"]] = {name: arr[:, i] for i, (name, _, _, _) in enumerate(props)}
            continue
        rows: dict[str, list] = {name: [] for name, kind, _, _ in props if kind == "list"}
        for _ in range(el["count"]):
            for name, kind, _, _ in props:
                if kind == "list":
                    k = int(tokens[pos])
                    rows[name].append(np.array(tokens[pos + 1 : pos + 1 + k], dtype=np.int64))
                    pos += 1 + k
                else:
                    pos += 1
        out[el["name"]] = rows
    return out


def _triangulate(polys) -> np.ndarray:
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        if polys.shape[1] == 3:
            return polys.astype(np.int64)
        polys = list(polys)
    tris = []
    for poly in polys:
        poly = np.asarray(poly, dtype=np.int64)
        for i in range(1, len(poly) - 1):
            tris.append((poly[0], poly[i], poly[i + 1]))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)
