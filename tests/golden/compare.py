"""The golden files of a commit (default HEAD) against the working tree's, after
``python -m tests.golden.regenerate``:

    python -m tests.golden.compare [REF]

prints per file the max relative difference per float column (and relative to the
column's largest |value|, for columns near 0 such as centred local scores); composite
cells (space-separated floats, JSON objects) are compared element-wise. Every non-float
cell (alarms, exceedances, skip reasons, names, counts) must be identical: exit 1 if not."""
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

REPO = str(Path(__file__).resolve().parents[2])
REF = sys.argv[1] if len(sys.argv) > 1 else "HEAD"
files = ["calibration-summary.csv", "cycles-history.csv", "cycles-table.csv", "demo-coverage.csv",
                         "demo-records.csv.gz", "demo-transitions.csv", "evaluation-metrics.csv"]
bad = False


def relab(x, y):
    return abs(x - y) / max(abs(x), abs(y), 1e-300)


def compare_composite(a, b):
    """Max relative difference of two composite cells whose non-float parts are identical, else None."""
    import json
    try:
        ja, jb = json.loads(a), json.loads(b)
    except ValueError:
        ja = jb = None
    if isinstance(ja, dict) and isinstance(jb, dict):
        if ja.keys() != jb.keys():
            return None
        m = 0.0
        for k in ja:
            u, v = ja[k], jb[k]
            if isinstance(u, float) and isinstance(v, float):
                m = max(m, relab(u, v))
            elif u != v or type(u) is not type(v):
                return None
        return m
    pa, pb = a.split(), b.split()
    if len(pa) != len(pb):
        return None
    try:
        return max((relab(float(u), float(v)) for u, v in zip(pa, pb)), default=0.0)
    except ValueError:
        return None
for f in files:
    old_bytes = subprocess.run(["git", "-C", REPO, "show", f"{REF}:tests/golden/data/{f}"], capture_output=True, check=True).stdout
    comp = "gzip" if f.endswith(".gz") else None
    old = pd.read_csv(io.BytesIO(old_bytes), dtype=str, keep_default_na=False, compression=comp)
    new = pd.read_csv(f"{REPO}/tests/golden/data/{f}", dtype=str, keep_default_na=False, compression=comp)
    if list(old.columns) != list(new.columns) or old.shape != new.shape:
        print(f"{f}: SHAPE/COLUMNS differ {old.shape} {new.shape}"); bad = True; continue
    worst, cols = 0.0, {}
    for c in old.columns:
        a, b = old[c], new[c]
        same = a == b
        if same.all():
            continue
        fa, fb = pd.to_numeric(a, errors="coerce"), pd.to_numeric(b, errors="coerce")
        numeric = fa.notna() & fb.notna() & a.str.contains(r"[.eE]|nan|inf", regex=True)
        nonnum_diff = (~same) & ~numeric
        for i in np.flatnonzero(nonnum_diff):  # composite cells: space-separated floats or JSON objects
            sub = compare_composite(a[i], b[i])
            if sub is not None:
                nonnum_diff[nonnum_diff.index[i]] = False
                cols.setdefault(c + " (composite)", [0, 0.0])
                cols[c + " (composite)"][0] += 1
                cols[c + " (composite)"][1] = max(cols[c + " (composite)"][1], sub)
                worst = max(worst, sub)
        if nonnum_diff.any():
            i = int(np.flatnonzero(nonnum_diff)[0])
            print(f"{f}: column {c}: NON-FLOAT cell differs at row {i}: {a[i]!r} -> {b[i]!r}"); bad = True
        d = (~same) & numeric
        if d.any():
            x, y = fa[d].to_numpy(float), fb[d].to_numpy(float)
            rel = np.abs(x - y) / np.maximum(np.maximum(np.abs(x), np.abs(y)), 1e-300)
            scale = np.nanmax(np.abs(fa.to_numpy(float)))
            cols[c] = (int(d.sum()), float(rel.max()), float(np.abs(x - y).max() / scale) if scale > 0 else 0.0)
            worst = max(worst, float(rel.max()))
    if not cols and not bad:
        print(f"{f}: identical")
    else:
        print(f"{f}: max relative change {worst:.2g}; columns: " +
              ", ".join(f"{c} ({v[0]} cells, {v[1]:.2g}" + (f"; {v[2]:.2g} of the column's max |value|" if len(v) > 2 else "") + ")"
                        for c, v in sorted(cols.items(), key=lambda kv: -kv[1][1])))
print("NON-FLOAT DIFFERENCES" if bad else "only float cells differ")
sys.exit(1 if bad else 0)
