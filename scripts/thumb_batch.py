#!/usr/bin/env python3
"""Compare two batch-fit result dirs (`limbrig fit ... --out A` / `--out B`) on the thumb: the
scan's thumb MCP/IP/tip keypoints against the truth (along / across their phalanx: the IP's and
the MCP's along the proximal phalanx MCP->IP, the tip's along IP->tip), the report's thumb MCP/IP
flexion errors, every measurement's goal misses, and the model's hand / thumb deviation RMS.
Usage: thumb_batch.py A B [-v]"""
import glob
import json
import os
import sys

import numpy as np

GOAL = {"circumference": 2.0, "length": 3.0, "angle": 3.0}
MCP, IP, TIP = 2, 3, 4


def pt(k):
    p = k.get("position") if isinstance(k, dict) else k
    return None if p is None else np.array(p, float)


def load(root):
    out = {}
    for s in glob.glob(root + "/*/summary.json"):
        d = os.path.dirname(s)
        j = json.load(open(s))
        name = j["input"].split("/")[-2]
        r = json.load(open(d + "/report/report.json"))
        kinds = {m["name"]: m["kind"] for m in r["measurements"]}
        meas = {m["name"]: (kinds.get(m["name"]), m["difference"]) for m in r["truth"]["measurements"]}
        k = [pt(x) for x in json.load(open(d + "/scan/keypoints.json"))["keypoints"]]
        t = [pt(x) for x in json.load(open(r["truth"]["dir"] + "/truth.json"))["keypoints_scan"]]
        err = {}
        for i, (a, b) in ((MCP, (MCP, IP)), (IP, (MCP, IP)), (TIP, (IP, TIP))):
            if k[i] is None:
                err[i] = (np.nan, np.nan)
                continue
            u = (t[b] - t[a]) / np.linalg.norm(t[b] - t[a])
            e = (k[i] - t[i]) * 1e3
            al = e @ u
            err[i] = (al, np.linalg.norm(e - u * al))
        reg = {g["region"]: g["stats"]["rms_mm"] for g in r["truth"]["deviation"]["regions"]}
        out[name] = dict(meas=meas, err=err, hand=reg.get("hand"), thumb=reg.get("thumb"))
    return out


def main():
    A, B = load(sys.argv[1]), load(sys.argv[2])
    verbose = "-v" in sys.argv
    names = sorted(n for n in A if n in B)
    print(f"{'demo':34} {'IP along/across A':>18} {'B':>12}  {'MCPflex A->B':>13} {'IPflex A->B':>13}  other misses changed")
    tot = {}
    rows = []
    for n in names:
        a, b = A[n], B[n]
        ch = []
        for m, (kind, da) in a["meas"].items():
            if m not in b["meas"] or kind not in GOAL:
                continue
            db = b["meas"][m][1]
            g = GOAL[kind]
            t = tot.setdefault(kind, [0, 0, 0])
            t[0] += abs(da) <= g
            t[1] += abs(db) <= g
            t[2] += 1
            if not m.startswith("thumb_") and abs(abs(db) - abs(da)) > 0.3 and (abs(da) > g or abs(db) > g):
                ch.append(f"{m} {da:+.1f}->{db:+.1f}")
        fa, fb = a["meas"], b["meas"]
        rows.append((a["err"], b["err"], fa["thumb_mcp_flexion"][1], fb["thumb_mcp_flexion"][1],
                     fa["thumb_ip_flexion"][1], fb["thumb_ip_flexion"][1], a["hand"], b["hand"],
                     a["thumb"], b["thumb"], fa["thumb_length"][1], fb["thumb_length"][1]))
        ea, eb = a["err"][IP], b["err"][IP]
        print(f"{n:34} {ea[0]:+6.2f}/{ea[1]:5.2f}      {eb[0]:+6.2f}/{eb[1]:5.2f}  "
              f"{rows[-1][2]:+5.1f}->{rows[-1][3]:+5.1f} {rows[-1][4]:+5.1f}->{rows[-1][5]:+5.1f}  "
              + "; ".join(ch))
        if verbose:
            for i, nm in ((MCP, "MCP"), (TIP, "tip")):
                print(f"{'':34} {nm} {a['err'][i][0]:+6.2f}/{a['err'][i][1]:5.2f} -> "
                      f"{b['err'][i][0]:+6.2f}/{b['err'][i][1]:5.2f}  hand rms {a['hand']:.3f}->{b['hand']:.3f}")

    def stat(v):
        v = np.array(v, float)
        v = v[~np.isnan(v)]
        return f"mean {v.mean():+.2f} |.| {np.abs(v).mean():.2f} median|.| {np.median(np.abs(v)):.2f} max {np.abs(v).max():.2f} (n {len(v)})"

    for i, nm in ((IP, "IP"), (MCP, "MCP"), (TIP, "tip")):
        for side, si in (("A", 0), ("B", 1)):
            print(f"{nm} along {side}: {stat([r[si][i][0] for r in rows])}")
            print(f"{nm} across {side}: {stat([r[si][i][1] for r in rows])}")
    for nm, ia, ib in (("thumb MCP flexion", 2, 3), ("thumb IP flexion", 4, 5), ("thumb length", 10, 11)):
        va = np.array([r[ia] for r in rows])
        vb = np.array([r[ib] for r in rows])
        g = 3.0
        print(f"{nm}: A {stat(va)} misses {(np.abs(va) > g).sum()}")
        print(f"{' ' * len(nm)}  B {stat(vb)} misses {(np.abs(vb) > g).sum()}")
    for nm, ia, ib in (("hand rms", 6, 7), ("thumb rms", 8, 9)):
        va = np.array([r[ia] for r in rows])
        vb = np.array([r[ib] for r in rows])
        print(f"{nm}: A mean {va.mean():.4f} B mean {vb.mean():.4f}; B worse by > 0.005 on "
              f"{(vb - va > 0.005).sum()}, better on {(va - vb > 0.005).sum()}, max change {np.abs(vb - va).max():.4f}")
    for kind, (ia, ib, n) in tot.items():
        print(f"{kind}: within goal {ia}/{n} -> {ib}/{n}")


if __name__ == "__main__":
    main()
