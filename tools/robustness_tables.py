"""Rewrites the tables of docs/robustness.md from the sweeps' CSVs, in the page's order.

    python3 tools/robustness_tables.py docs/robustness.md FINE_CSV

FINE_CSV is the `sweep.csv` of the fine sweep (the page's last command with `--out DIR`); the
other seven are the committed `docs/robustness/*/sweep.csv`. Each cell is the CSV's figure
rounded to 0.1: terminal RMSE distance and the chattering index after the first second. On
stderr: every cell whose whole-run chattering differs from its after-first-second one (the
page names them), and any cell that did not run."""
import csv, sys
CTRL = ["dfontsm_sta", "fontsm_sta", "fontsm"]
def load(p):
    rows = list(csv.DictReader(open(p)))
    by = {}
    for r in rows:
        by.setdefault(float(r["delay_periods"]), {})[r["controller"]] = r
    return by
def g(x): return ("%.10g" % x)
def full(p):
    by = load(p)
    out = ["| delay (periods) | RMSE (mm) DFONTSM-STA | FONTSM-STA | FONTSM | chattering (N·m) DFONTSM-STA | FONTSM-STA | FONTSM |",
           "|---:|---:|---:|---:|---:|---:|---:|"]
    for d in sorted(by):
        rs = by[d]
        for c in CTRL:
            r = rs[c]
            if r["status"] != "ran": print(p, d, c, "STATUS", r["status"], r["reason"], file=sys.stderr)
            a, w = float(r["chattering_after_1s_max_nm"]), float(r["chattering_max_nm"])
            if abs(a - w) > 1e-9: print(p, d, c, "whole-run %.2f vs after-1s %.2f" % (w, a), file=sys.stderr)
        out.append("| %s | %s |" % (g(d), " | ".join(
            ["%.1f" % float(rs[c]["terminal_rmse_distance_mm"]) for c in CTRL] +
            ["%.1f" % float(rs[c]["chattering_after_1s_max_nm"]) for c in CTRL])))
    return out
def fine(p):
    by = load(p)
    out = ["| delay (periods) | DFONTSM-STA | FONTSM-STA | FONTSM |", "|---:|---:|---:|---:|"]
    for d in sorted(by):
        out.append("| %s | %s |" % (g(d), " | ".join("%.1f" % float(by[d][c]["terminal_rmse_distance_mm"]) for c in CTRL)))
    return out
ORDER = [
    "paper-arm-hall-paper-sim", "paper-arm-hall-paper-experiment", "paper-arm-hall-tuned",
    "paper-arm-geared-hall-paper-sim", "paper-arm-geared-hall-paper-experiment",
    "paper-arm-geared-drive-paper-sim", "paper-arm-geared-drive-paper-experiment",
]
if len(sys.argv) != 3:
    sys.exit(__doc__)
doc = sys.argv[1]
base = doc[: -len(".md")]
csvs = ["%s/%s/sweep.csv" % (base, d) for d in ORDER] + [sys.argv[2]]
tables = [full(p) for p in csvs[:-1]] + [fine(csvs[-1])]
lines = open(doc).read().split("\n")
res, i, t = [], 0, 0
while i < len(lines):
    l = lines[i]
    if l.strip().startswith("| delay (periods)"):
        indent = l[:len(l) - len(l.lstrip())]
        j = i
        while j < len(lines) and lines[j].strip().startswith("|"): j += 1
        res += [indent + x for x in tables[t]]; t += 1; i = j
    else:
        res.append(l); i += 1
assert t == len(tables), (t, len(tables))
open(doc, "w").write("\n".join(res))
