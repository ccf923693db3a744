#!/usr/bin/env python3
"""Tabulate the thumb's MCP/IP angles per demo: scan keypoints (register), model keypoints
(fit), truth keypoints, and the report's figures. Usage: thumb_table.py DEMO_DIR..."""
import json
import sys

import numpy as np

CMC, MCP, IP, TIP = 1, 2, 3, 4


def load_kp(path, key="keypoints"):
    d = json.load(open(path))
    out = []
    for k in d[key]:
        p = k.get("position") if isinstance(k, dict) else k
        out.append(None if p is None else np.array(p, float))
    return out, d


def ang(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return np.degrees(np.arccos(np.clip(a @ b, -1, 1)))


def angles(k):
    def seg(i, j):
        if k[i] is None or k[j] is None:
            return None
        return k[j] - k[i]

    s = [seg(CMC, MCP), seg(MCP, IP), seg(IP, TIP)]
    mcp = ang(s[0], s[1]) if s[0] is not None and s[1] is not None else float("nan")
    ip = ang(s[1], s[2]) if s[1] is not None and s[2] is not None else float("nan")
    return mcp, ip


def dmm(a, b):
    if a is None or b is None:
        return float("nan")
    return np.linalg.norm(a - b) * 1e3


def report_fig(r, name):
    for m in r["truth"]["measurements"]:
        if m["name"] == name:
            return m
    return None


def main():
    rows = []
    hdr = (
        "demo | truth MCP/IP | scan kp MCP/IP (err) | model kp MCP/IP (err) | report err MCP/IP | "
        "scan-truth mm CMC/MCP/IP/TIP | model-truth mm CMC/MCP/IP/TIP | model-scan mm MCP/IP/TIP"
    )
    print(hdr)
    for d in sys.argv[1:]:
        t, _ = load_kp(f"{d}/truth/truth.json", "keypoints_scan")
        s, _ = load_kp(f"{d}/scan/keypoints.json")
        m, _ = load_kp(f"{d}/model/keypoints.json")
        r = json.load(open(f"{d}/report/report.json"))
        ta, sa, ma = angles(t), angles(s), angles(m)
        rm = [report_fig(r, "thumb_mcp_flexion"), report_fig(r, "thumb_ip_flexion")]
        name = d.rstrip("/").split("/")[-1]
        rows.append((ta, sa, ma, rm, [dmm(s[i], t[i]) for i in (1, 2, 3, 4)],
                     [dmm(m[i], t[i]) for i in (1, 2, 3, 4)]))
        print(
            f"{name} | {ta[0]:.1f}/{ta[1]:.1f} | {sa[0]:.1f}/{sa[1]:.1f} ({sa[0]-ta[0]:+.1f}/{sa[1]-ta[1]:+.1f}) | "
            f"{ma[0]:.1f}/{ma[1]:.1f} ({ma[0]-ta[0]:+.1f}/{ma[1]-ta[1]:+.1f}) | "
            f"{rm[0]['difference']:+.1f}/{rm[1]['difference']:+.1f} | "
            + "/".join(f"{dmm(s[i], t[i]):.1f}" for i in (1, 2, 3, 4)) + " | "
            + "/".join(f"{dmm(m[i], t[i]):.1f}" for i in (1, 2, 3, 4)) + " | "
            + "/".join(f"{dmm(m[i], s[i]):.1f}" for i in (2, 3, 4))
        )
    e = np.array([[r[2][0] - r[0][0], r[2][1] - r[0][1], r[1][0] - r[0][0], r[1][1] - r[0][1]] for r in rows])
    print("mean |err| model MCP/IP %.2f/%.2f  scan-kp MCP/IP %.2f/%.2f" % tuple(np.nanmean(np.abs(e), 0)))
    print("mean err  model MCP/IP %+.2f/%+.2f  scan-kp MCP/IP %+.2f/%+.2f" % tuple(np.nanmean(e, 0)))
    print("max |err| model MCP/IP %.2f/%.2f" % tuple(np.nanmax(np.abs(e[:, :2]), 0)))


main()
