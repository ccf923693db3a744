#!/usr/bin/env python3
"""Recompute a limbrig report's Table 1 and Table 2 with trimesh, independently, and compare.

    python check_report.py MODEL_DIR SCAN_DIR REPORT_DIR [--tol-mm 0.02]

Table 1: Open3D's RaycastingScene.compute_signed_distance of every scan point to model.glb as
trimesh loads it (Open3D signs by ray parity, negative inside; limbrig's deviation is its
negative: positive where the model is outside the scan). trimesh's own signed_distance needed
15 GB and minutes for 141k points, so Open3D answers the 3D query.
Table 2: for each section plane report.json names (origin, normal), the model's cut from
trimesh.intersections.mesh_plane, chained into loops here; the loop around the plane's origin;
the scan points within +-1 mm of the plane whose nearest loop is that one (and within 15 mm);
their distance to it, positive inside. Prints both and exits 1 if any figure differs by more
than the tolerance. Only numpy, trimesh and Open3D are used; no limbrig code.
"""
import argparse
import json
import struct
import sys

import numpy as np
import open3d as o3d
import trimesh


def read_ply_points(path):
    """x y z of a binary little-endian or ascii PLY vertex element (other properties skipped)."""
    data = open(path, "rb").read()
    end = data.index(b"end_header") + len(b"end_header")
    while data[end:end + 1] in (b"\r", b"\n"):
        end += 1
        if data[end - 1:end] == b"\n":
            break
    header = data[:end].decode("ascii").splitlines()
    fmt = [l for l in header if l.startswith("format")][0].split()[1]
    sizes = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
             "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
             "double": 8, "float64": 8}
    codes = {"char": "b", "uchar": "B", "int8": "b", "uint8": "B", "short": "h", "ushort": "H",
             "int16": "h", "uint16": "H", "int": "i", "uint": "I", "int32": "i", "uint32": "I",
             "float": "f", "float32": "f", "double": "d", "float64": "d"}
    props, n, in_vertex = [], 0, False
    for l in header:
        w = l.split()
        if w[0] == "element":
            in_vertex = w[1] == "vertex"
            if in_vertex:
                n = int(w[2])
        elif w[0] == "property" and in_vertex:
            props.append((w[-1], w[1]))
    names = [p[0] for p in props]
    if fmt == "ascii":
        rows = data[end:].decode("ascii").split("\n")[:n]
        arr = np.array([[float(x) for x in r.split()[:len(props)]] for r in rows])
        return arr[:, [names.index(c) for c in "xyz"]]
    dt = np.dtype([(name, "<" + codes[t]) for name, t in props])
    v = np.frombuffer(data, dtype=dt, count=n, offset=end)
    return np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)


def stats(d):
    d = np.asarray(d, float)
    pos, neg = d[d > 0], d[d < 0]
    a = np.sort(np.abs(d))
    rank = max(1, int(np.ceil(0.95 * len(a)))) - 1
    return {
        "count": len(d),
        "mean_mm": d.mean(),
        "mean_abs_mm": np.abs(d).mean(),
        "mean_positive_mm": pos.mean() if len(pos) else 0.0,
        "mean_negative_mm": neg.mean() if len(neg) else 0.0,
        "std_mm": d.std(),
        "rms_mm": np.sqrt((d * d).mean()),
        "p95_abs_mm": a[rank],
    }


def loops_of(segments):
    """Group cut segments (n, 2, 2) into connected loops by shared (rounded) endpoints."""
    keys = np.round(segments.reshape(-1, 2) * 1e7).astype(np.int64)
    _, ids = np.unique(keys, axis=0, return_inverse=True)
    ids = ids.reshape(-1, 2)
    parent = list(range(ids.max() + 1))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in ids:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
    root = np.array([find(a) for a, _ in ids])
    return [segments[root == r] for r in np.unique(root)]


def seg_distance(q, seg):
    """Distance from each point q (m, 2) to the nearest of the segments (n, 2, 2)."""
    a, b = seg[:, 0], seg[:, 1]
    ab = b - a
    out = np.full(len(q), np.inf)
    for i in range(0, len(q), 256):
        p = q[i:i + 256, None, :]
        t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-30), 0, 1)
        c = a + ab * t[..., None]
        out[i:i + 256] = np.sqrt(((p - c) ** 2).sum(-1)).min(1)
    return out


def inside(q, seg):
    """Crossing-number test of points q (m, 2) against a closed loop given as segments."""
    a, b = seg[:, 0], seg[:, 1]
    res = np.zeros(len(q), bool)
    for i in range(0, len(q), 256):
        p = q[i:i + 256, None, :]
        cond = (a[:, 1] > p[..., 1]) != (b[:, 1] > p[..., 1])
        x = a[:, 0] + (p[..., 1] - a[:, 1]) / np.where(b[:, 1] - a[:, 1] == 0, 1e-30, b[:, 1] - a[:, 1]) * (b[:, 0] - a[:, 0])
        res[i:i + 256] = ((cond & (p[..., 0] < x)).sum(1) % 2) == 1
    return res


def loop_area(seg):
    """Area of a closed loop from its segments (each oriented or not: |sum of cross| / 2 works
    only for oriented ones, so use the shoelace over the chained polygon)."""
    a, b = seg[:, 0], seg[:, 1]
    # Segments from mesh_plane are consistently oriented for a consistently oriented mesh.
    return abs(np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])) / 2


def section(mesh, points, sec):
    o = np.array(sec["origin_mm"]) / 1e3
    n = np.array(sec["normal"])
    e1, e2 = np.array(sec["e1"]), np.array(sec["e2"])
    segs3 = trimesh.intersections.mesh_plane(mesh, n, o)
    segs = np.stack([(segs3 - o) @ e1, (segs3 - o) @ e2], -1)
    loops = loops_of(segs)
    centre = np.zeros((1, 2))
    around = [l for l in loops if inside(centre, l)[0]]
    if around:
        sel = min(around, key=loop_area)
    else:
        sel = min(loops, key=lambda l: seg_distance(centre, l)[0])
    h = (points - o) @ n
    near = points[np.abs(h) <= 0.001]
    q = np.stack([(near - o) @ e1, (near - o) @ e2], 1)
    d_sel = seg_distance(q, sel)
    keep = d_sel <= 0.015
    for l in loops:
        if l is not sel:
            keep &= ~(seg_distance(q, l) < d_sel)
    q, d = q[keep], d_sel[keep]
    signed = np.where(inside(q, sel), d, -d) * 1e3
    return stats(signed)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("scan")
    ap.add_argument("report")
    ap.add_argument("--tol-mm", type=float, default=0.02)
    a = ap.parse_args()
    rep = json.load(open(f"{a.report}/report.json"))
    mesh = trimesh.load(f"{a.model}/model.glb", force="mesh", process=True)
    points = read_ply_points(f"{a.scan}/scan.ply")
    # The report leaves out the scan beyond the model's proximal end (its flat cap): the plane
    # square to the model's elbow -> arm start axis through its farthest vertex along it.
    kp = {k["name"]: k["position_mm"] for k in rep["model"]["keypoints"]}
    if kp.get("elbow") and kp.get("arm_start"):
        e = np.array(kp["elbow"], float) / 1e3
        up = np.array(kp["arm_start"], float) / 1e3 - e
        up /= np.linalg.norm(up)
        limit = float(np.max((np.asarray(mesh.vertices, float) - e) @ up))
        before = len(points)
        points = points[(points - e) @ up <= limit]
        print(f"{before - len(points)} scan points beyond the model's proximal end left out "
              f"(report: {rep['deviation'].get('points_beyond_model_end')})")
    worst = 0.0
    rows = []
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, float)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))))
    sd = scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    d = -sd.astype(np.float64) * 1e3
    ours = stats(d)
    theirs = rep["deviation"]["whole"]
    rows.append(("Table 1 whole", theirs, ours))
    for sec in rep["deviation"]["sections"]:
        rows.append((f"Table 2 {sec['section']}", sec["stats"], section(mesh, points, sec)))
    keys = ["count", "mean_mm", "mean_positive_mm", "mean_negative_mm", "std_mm", "mean_abs_mm", "rms_mm", "p95_abs_mm"]
    print(f"{'figure':<22}" + "".join(f"{k[:-3] if k.endswith('_mm') else k:>22}" for k in keys))
    for name, lim, tri in rows:
        cells = []
        for k in keys:
            if k == "count":
                cells.append(f"{lim[k]:>10d} / {tri[k]:<9d}")
                continue
            diff = abs(lim[k] - tri[k])
            worst = max(worst, diff)
            cells.append(f"{lim[k]:>9.3f} / {tri[k]:<8.3f}{'!' if diff > a.tol_mm else ' '}")
        print(f"{name:<22}" + "".join(f"{c:>22}" for c in cells))
    print(f"limbrig / peer (Open3D 3D, trimesh cuts); largest difference {worst:.4f} mm (tolerance {a.tol_mm} mm)")
    sys.exit(0 if worst <= a.tol_mm else 1)


if __name__ == "__main__":
    main()
