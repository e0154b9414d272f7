import json,sys,statistics as st
a,b,s=sys.argv[1],sys.argv[2],sys.argv[3]
L=lambda p:{r["case"]:r for r in map(json.loads,open(f"{p}/{s}.jsonl")) if "case" in r}
A,B=L(a),L(b)
d=[B[c]["mtre_mm"]-A[c]["mtre_mm"] for c in A if c in B]
print(s, "paired median diff %.3f mm, mean %.3f; better %d worse %d"%(st.median(d),st.mean(d),sum(x<0 for x in d),sum(x>0 for x in d)))
for c in sorted(A):
  if c in B and abs(B[c]["mtre_mm"]-A[c]["mtre_mm"])>0.3: print("  ",c,round(A[c]["mtre_mm"],2),"->",round(B[c]["mtre_mm"],2))
