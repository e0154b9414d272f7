#!/usr/bin/env python3
"""Where each registered view's error lies: along the beam (depth) or across it. For each view
of a register_eval run, the point on the true camera's optical axis at the depth of the CT
world's origin is mapped by the found pose and by the true one; their difference in the camera
frame is split into its z part (depth, + away from the source) and its x-y part (lateral).
Prints, per run, the medians of mTRE, |depth| and lateral error, then mTRE/depth/lateral (mm)
per view.
Usage: depth_errors.py DATASET_DIR RUN.jsonl [RUN.jsonl ...]"""
import json, sys, statistics as st
def mm(A,B): return [[sum(A[i][k]*B[k][j] for k in range(4)) for j in range(4)] for i in range(4)]
def mv(A,x): return [sum(A[i][k]*x[k] for k in range(4)) for i in range(4)]
def inv(T):
    R=[r[:3] for r in T[:3]]; t=[r[3] for r in T[:3]]
    Rt=[[R[j][i] for j in range(3)] for i in range(3)]
    ti=[-sum(Rt[i][k]*t[k] for k in range(3)) for i in range(3)]
    return [Rt[0]+[ti[0]],Rt[1]+[ti[1]],Rt[2]+[ti[2]],[0,0,0,1]]
ds=sys.argv[1]
for f in sys.argv[2:]:
    out=[]
    for d in map(json.loads,open(f)):
        if 'pose' not in d: continue
        c=json.load(open(f"{ds}/{d['case']}/case.json"))
        T=c['world_to_camera']; P=d['pose']
        zc=mv(T,[0,0,0,1])[2]
        Xw=mv(inv(T),[0,0,zc,1])
        a=mv(P,Xw); b=mv(T,Xw)
        e=[a[i]-b[i] for i in range(3)]
        out.append((d['case'],d['mtre_mm'],e[2],(e[0]**2+e[1]**2)**.5))
    print(f.split('/')[-2:], 'median mtre', round(st.median(r[1] for r in out),2),'median |dz|', round(st.median(abs(r[2]) for r in out),2), 'median lat', round(st.median(r[3] for r in out),2))
    print('  '+' '.join(f"{r[1]:.1f}/{r[2]:+.1f}/{r[3]:.1f}" for r in out))
