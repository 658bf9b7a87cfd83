"""Compare two fingerprint files of ``run_authors.py --fingerprint`` (patched and unpatched).

    python tools/authors_parity/check_patch.py PATCHED.json UNPATCHED.json

Exit 0 and 'identical' when every recorded number of every step is bit-for-bit the same.
"""

import json
import sys

a, b = (json.load(open(p)) for p in sys.argv[1:3])
if len(a) != len(b):
    sys.exit(f"different step counts: {len(a)} vs {len(b)}")
diff = [(ra["step"], k) for ra, rb in zip(a, b) for k in ra if ra[k] != rb.get(k)]
if diff:
    sys.exit(f"differ at {len(diff)} entries, first: step {diff[0][0]}, {diff[0][1]}")
print(f"identical: {len(a)} policy steps, V loss and every network's parameter sums bit for bit")
