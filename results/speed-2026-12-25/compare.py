import json, sys, statistics as st
a, b = sys.argv[1], sys.argv[2]
sets = ["diffdrr-dev","diffdrr-vhf","diffdrr-abd","phys-dev","phys-abd","phys-vhf","zero-shot-phys-vhf"]
def load(p):
    try:
        return {r["case"]: r for r in map(json.loads, open(p)) if "case" in r}
    except FileNotFoundError:
        return None
for s in sets:
    A, B = load(f"{a}/{s}.jsonl"), load(f"{b}/{s}.jsonl")
    if not A or not B or len(B) < len(A):
        continue
    def summ(R):
        m = [r["mtre_mm"] for r in R.values()]
        m.sort()
        p95 = m[min(len(m)-1, int(round(0.95*(len(m)-1))))]
        return f"{st.median(m):.2f}/{p95:.2f} mm, GFR {100*sum(x>10 for x in m)/len(m):.0f} %, <2mm {100*sum(x<2 for x in m)/len(m):.0f} %"
    same = sum(A[c]["pose"] == B[c]["pose"] for c in A)
    cross = [(c, round(A[c]["mtre_mm"],2), round(B[c]["mtre_mm"],2)) for c in A if (A[c]["mtre_mm"]<2) != (B[c]["mtre_mm"]<2)]
    ms = lambda R, k: st.median([r[k] for r in R.values()])
    # refine_ms: medians of runs that shared the machine with other work; compare times elsewhere.
    print(f"{s:20s} {summ(A)}  ->  {summ(B)}  same pose {same}/{len(A)}  refine_ms {ms(A,'refine_ms'):.0f} -> {ms(B,'refine_ms'):.0f}  cross2mm {cross}")
