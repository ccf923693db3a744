#!/usr/bin/env python3
"""Blame the thumb's MCP/IP angle error on each keypoint: the model's angle error, and how much
of it goes when one keypoint at a time is set to the truth's; and each keypoint's error in the
truth thumb's frame (along the distal phalanx, in the bend plane toward palmar, out of it).
Usage: thumb_blame.py DEMO_DIR..."""
import json
import sys

import numpy as np

CMC, MCP, IP, TIP = 1, 2, 3, 4


def load(path, key="keypoints"):
    d = json.load(open(path))
    return [None if (p := (k.get("position") if isinstance(k, dict) else k)) is None
            else np.array(p, float) for k in d[key]]


def ang(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return np.degrees(np.arccos(np.clip(a @ b, -1, 1)))


def angles(k):
    return (ang(k[MCP] - k[CMC], k[IP] - k[MCP]), ang(k[IP] - k[MCP], k[TIP] - k[IP]))


def unit(v):
    return v / np.linalg.norm(v)


print("demo | err MCP/IP | MCP err fixed by CMC/MCP/IP | IP err fixed by MCP/IP/TIP | "
      "IP kp err (along, bend-in, out) mm | TIP err | MCP err | seg mm cmc-mcp/mcp-ip/ip-tip model-truth")
acc = []
for d in sys.argv[1:]:
    t = load(f"{d}/truth/truth.json", "keypoints_scan")
    m = load(f"{d}/model/keypoints.json")
    if any(m[i] is None for i in (1, 2, 3, 4)):
        continue
    ta, ma = angles(t), angles(m)
    e = (ma[0] - ta[0], ma[1] - ta[1])
    fixed = {}
    for i in (CMC, MCP, IP, TIP):
        k = list(m)
        k[i] = t[i]
        a = angles(k)
        fixed[i] = (e[0] - (a[0] - ta[0]), e[1] - (a[1] - ta[1]))
    # frame at IP from truth: along = MCP->IP, n = bend normal, inward = toward where tip bends
    along = unit(t[IP] - t[MCP])
    n = unit(np.cross(t[IP] - t[MCP], t[TIP] - t[IP]))
    inward = np.cross(n, along)  # toward the bend (tip side)
    def comp(i):
        v = (m[i] - t[i]) * 1e3
        return (v @ along, v @ inward, v @ n)
    segs = [np.linalg.norm(m[b] - m[a]) * 1e3 - np.linalg.norm(t[b] - t[a]) * 1e3
            for a, b in ((CMC, MCP), (MCP, IP), (IP, TIP))]
    name = d.rstrip("/").split("/")[-1]
    c_ip, c_tip, c_mcp = comp(IP), comp(TIP), comp(MCP)
    acc.append([*e, fixed[CMC][0], fixed[MCP][0], fixed[IP][0], fixed[MCP][1], fixed[IP][1], fixed[TIP][1], *c_ip, *c_tip, *c_mcp])
    print(f"{name} | {e[0]:+.1f}/{e[1]:+.1f} | {fixed[CMC][0]:+.1f}/{fixed[MCP][0]:+.1f}/{fixed[IP][0]:+.1f} | "
          f"{fixed[MCP][1]:+.1f}/{fixed[IP][1]:+.1f}/{fixed[TIP][1]:+.1f} | "
          + "%+.1f,%+.1f,%+.1f" % c_ip + " | " + "%+.1f,%+.1f,%+.1f" % c_tip + " | " + "%+.1f,%+.1f,%+.1f" % c_mcp
          + " | " + "/".join(f"{s:+.1f}" for s in segs))
a = np.array(acc)
print("mean:", " ".join(f"{x:+.2f}" for x in a.mean(0)))
print("mean|.|:", " ".join(f"{x:.2f}" for x in np.abs(a).mean(0)))
