#!/usr/bin/env python3
"""Before/after per demo from two report.json sets (model vs truth): thumb MCP/IP flexion
error, the worst other angle and length error, hand RMS. Usage:
thumb_compare.py BEFORE_ROOT BEFORE_REPORT AFTER_ROOT AFTER_REPORT DEMO..."""
import json
import sys

bro, brep, aro, arep = sys.argv[1:5]


def figs(path):
    r = json.load(open(path))
    m = {x["name"]: x for x in r["truth"]["measurements"]}
    hand = None
    for reg in r["truth"]["deviation"].get("regions", []) or []:
        if reg.get("region") == "hand" or reg.get("name") == "hand":
            hand = reg.get("rms_mm") or reg.get("stats", {}).get("rms_mm")
    return m, hand


def diff(m, n):
    d = m.get(n, {}).get("difference")
    return float("nan") if d is None else d


rows = []
print("demo | thumb MCP err before -> after | thumb IP err before -> after | worst other angle | worst length | thumb_length | hand RMS")
for d in sys.argv[5:]:
    b, hb = figs(f"{bro}/{d}/{brep}/report.json")
    a, ha = figs(f"{aro}/{d}/{arep}/report.json")
    ang = [n for n in b if n.endswith("flexion") and not n.startswith("thumb") or n.endswith("deviation")]
    lens = [n for n in b if n.endswith("_length")]
    wo = lambda m, ns: max(abs(diff(m, n)) for n in ns)
    rows.append((diff(b, "thumb_mcp_flexion"), diff(a, "thumb_mcp_flexion"), diff(b, "thumb_ip_flexion"), diff(a, "thumb_ip_flexion"), wo(b, ang), wo(a, ang), wo(b, lens), wo(a, lens), diff(b, "thumb_length"), diff(a, "thumb_length"), hb, ha))
    r = rows[-1]
    print(f"{d} | {r[0]:+.2f} -> {r[1]:+.2f} | {r[2]:+.2f} -> {r[3]:+.2f} | {r[4]:.2f} -> {r[5]:.2f} | {r[6]:.2f} -> {r[7]:.2f} | {r[8]:+.2f} -> {r[9]:+.2f} | {r[10]} -> {r[11]}")
import statistics as s
col = lambda i: [abs(r[i]) for r in rows]
print("mean |MCP| %.2f -> %.2f, max %.2f -> %.2f; misses >3: %d -> %d" % (s.mean(col(0)), s.mean(col(1)), max(col(0)), max(col(1)), sum(x > 3 for x in col(0)), sum(x > 3 for x in col(1))))
print("mean |IP|  %.2f -> %.2f, max %.2f -> %.2f; misses >3: %d -> %d" % (s.mean(col(2)), s.mean(col(3)), max(col(2)), max(col(3)), sum(x > 3 for x in col(2)), sum(x > 3 for x in col(3))))
print("mean worst other angle %.2f -> %.2f; worst length %.2f -> %.2f; |thumb_length| %.2f -> %.2f" % (s.mean(col(4)), s.mean(col(5)), s.mean(col(6)), s.mean(col(7)), s.mean(col(8)), s.mean(col(9))))
