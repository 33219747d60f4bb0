#!/usr/bin/env python3
"""Priority-map sanity figure: how often the top-1 PAQI peak (from `gaze-detr detect`'s frames.json)
lies within 40 px (x and y) of a ground-truth centre. Usage: python priority_hits.py frames.json [GT.json]"""
import json,sys
fr=json.load(open(sys.argv[1]))['frames']; gt=json.load(open(sys.argv[2] if len(sys.argv) > 2 else 'target/gaze-synth/test.json'))
by={}
for a in gt['annotations']: by.setdefault(a['image_id'],[]).append(a['bbox'])
hit=n=0; ent=[]
for f in fr:
    g=by.get(f['image_id'],[]); ent.append(f['gate']['entropy'])
    if not g: continue
    n+=1; p=f['peaks'][0]
    if any(abs(p['x']*640-(b[0]+b[2]/2))<=40 and abs(p['y']*512-(b[1]+b[3]/2))<=40 for b in g): hit+=1
print('top-1 peak within 40px of a GT centre: %d/%d; mean entropy %.3f'%(hit,n,sum(ent)/len(ent)))
