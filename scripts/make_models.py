"""Models folder of the packaged checkpoint: the 7 built-in objects (ids 1-7) plus real-test-set meshes.

    python scripts/make_models.py --out data/models9 [--real ../shared/data/real] [--builtin all]

Adds ``lmo/models/obj_000005.ply`` as id 8 and ``tyol/models/obj_000019.ply`` as id 9 (with their
models_info entries); with ``--builtin all`` the built-in set includes the hard objects (label_can, id 8) and the
real meshes follow the last built-in id (9 and 10). Only the meshes are used, to render synthetic training images; the real test
images are never trained on. The checkpoint recognises the meshes by fingerprint, whatever their ids.
"""

import argparse
import json
import shutil
from pathlib import Path

from flose.geometry.mesh import compute_model_info
from flose.io.bop import model_info_to_json
from flose.io.mesh import save_ply
from flose.synth.objects import builtin_objects

EXTRA = (("lmo", 5), ("tyol", 19))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--real", type=Path, default=Path("../shared/data/real"))
    ap.add_argument("--builtin", default="default", help="built-in objects: default (1-7), all, or ids like 1,5,8")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    info = {}
    for model, sym in builtin_objects(a.builtin):
        oid = int(model.obj_id)
        save_ply(model, a.out / f"obj_{oid:06d}.ply")
        info[str(oid)] = model_info_to_json(compute_model_info(model, sym))
    for name, src_id in EXTRA:
        new_id = max(int(i) for i in info) + 1
        d = a.real / name / "models"
        if not d.is_dir():
            raise SystemExit(f"{d} not found: the real meshes come with ../shared (see the README)")
        shutil.copyfile(d / f"obj_{src_id:06d}.ply", a.out / f"obj_{new_id:06d}.ply")
        info[str(new_id)] = json.loads((d / "models_info.json").read_text())[str(src_id)]
    (a.out / "models_info.json").write_text(json.dumps(info, indent=1))
    print(f"{len(info)} models -> {a.out}")


if __name__ == "__main__":
    main()
