"""Compare two equivalence output folders: poses (scene, image, obj, R, t as written), scores, evaluator scores,
training losses (loss, grad_norm, lr per step). Prints sha256 digests and whether they match."""
import csv, hashlib, json, sys
from pathlib import Path
A, B = Path(sys.argv[1]), Path(sys.argv[2])
def h(x): return hashlib.sha256(json.dumps(x, sort_keys=True).encode()).hexdigest()[:16]
ok = True
for f in ("synth_paper.csv", "synth_acc.csv", "lmo_paper.csv", "lmo_acc.csv"):
    rows = []
    for d in (A, B):
        r = list(csv.reader(open(d / f)))[1:]
        rows.append(([(x[0], x[1], x[2], x[4], x[5]) for x in r], [x[3] for x in r]))
    same_pose, same_score = rows[0][0] == rows[1][0], rows[0][1] == rows[1][1]
    ok &= same_pose
    print(f"{f}: {len(rows[0][0])} rows; poses {h(rows[0][0])} vs {h(rows[1][0])} {'SAME' if same_pose else 'DIFFERENT'}; "
          f"score column {'same' if same_score else 'differs'}")
for d in (A, B):
    pass
sa, sb = (json.load(open(d / "scores_vec.json")) for d in (A, B))
for s in (sa, sb): s.pop("eval_seconds", None)
print(f"evaluator on the test vectors: {h(sa)} vs {h(sb)} {'SAME' if sa == sb else 'DIFFERENT'}"); ok &= sa == sb
for ph in ("encoder", "flow"):
    vals = []
    for d in (A, B):
        r = list(csv.DictReader(open(d / "tiny_run" / f"metrics_{ph}.csv")))
        vals.append([(x["step"], x["loss"], x["grad_norm"], x["lr"]) for x in r])
    same = vals[0] == vals[1]; ok &= same
    print(f"tiny training {ph}: {len(vals[0])} steps; losses {h(vals[0])} vs {h(vals[1])} {'SAME' if same else 'DIFFERENT'}")
print("ALL EQUIVALENT" if ok else "NOT EQUIVALENT")
