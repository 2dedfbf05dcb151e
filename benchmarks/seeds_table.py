"""One table of AR over estimator seeds from ``bench_presets`` JSON files: mean and range per model, setting and split.

    python -m benchmarks.seeds_table packaged=A.json packaged=B.json new=C.json [--markdown] [--out T.json]

Each argument is ``LABEL=FILE`` (a label may repeat: its files are pooled). A row is (label, setting), the setting
being the run's inference settings without the seed (named by its preset when it is one); a cell is the mean AR
over the seeds found, with the lowest and highest and how many seeds (a seed found twice for the same row and split
must give the same AR, or the table refuses: two runs of different code). Seconds are the mean per object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections import defaultdict
from pathlib import Path

from flose.inference.config import InferenceConfig
from flose.io.files import write_json
from flose.registration.types import SolverParams


def setting_name(config: dict) -> str:
    """The preset name of a stored config with its seed dropped, else its differences from ``accurate``."""
    c = dict(config)
    missing = {f.name for f in dataclasses.fields(InferenceConfig)} - set(c)
    missing |= {f.name for f in dataclasses.fields(SolverParams)} - set(c.get("solver_params", {}))
    if missing:  # an older run: the defaults of today would be read as its settings
        raise SystemExit(f"a stored config lacks {sorted(missing)}: written by older code, rerun it")
    c["solver_params"] = SolverParams(**c["solver_params"])
    cfg = InferenceConfig(**c).replace(seed=0)
    named = cfg.matching_preset()
    if named:
        return named
    base = InferenceConfig.preset("accurate", device=cfg.device, threads=cfg.threads)
    diff = [f"{k}={v}" for k, v in cfg.to_dict().items() if k != "solver_params" and base.to_dict()[k] != v]
    diff += [f"solver.{k}={v}" for k, v in cfg.to_dict()["solver_params"].items()
             if base.to_dict()["solver_params"][k] != v]
    return ",".join(diff)


def collect(pairs: list[tuple[str, Path]]) -> dict:
    """{(label, setting, proposals): {split: {seed: (ar, seconds per object)}}}."""
    table: dict = defaultdict(lambda: defaultdict(dict))
    for label, path in pairs:
        for s in json.loads(Path(path).read_text())["settings"]:
            key = (label, setting_name(s["config"]), s.get("proposals", "flow"))
            for split, r in s["datasets"].items():
                seed = s["config"]["seed"]
                sec = (r.get("seconds_per_object") or {}).get("total")
                old = table[key][split].get(seed)
                if old is not None and abs(old[0] - r["ar"]) > 1e-9:
                    raise SystemExit(f"{path}: {key} {split} seed {seed} has AR {r['ar']:.4f} here and {old[0]:.4f} "
                                     "in another file: runs of different code or data")
                table[key][split][seed] = (r["ar"], sec)
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", help="LABEL=bench_presets.json")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    pairs = [(f.split("=", 1)[0], Path(f.split("=", 1)[1])) for f in a.files]
    table = collect(pairs)
    splits = sorted({sp for v in table.values() for sp in v})
    rows = []
    print("| model | setting | proposals | " + " | ".join(splits) + " |")
    print("|---" * (3 + len(splits)) + "|")
    for (label, setting, prop), by_split in table.items():
        cells, row = [], {"model": label, "setting": setting, "proposals": prop, "splits": {}}
        for sp in splits:
            seeds = by_split.get(sp, {})
            if not seeds:
                cells.append("")
                continue
            ars = [v[0] for v in seeds.values()]
            mean = sum(ars) / len(ars)
            cells.append(f"{mean:.3f} ({min(ars):.3f}-{max(ars):.3f}, {len(ars)} seeds)")
            row["splits"][sp] = {"mean": mean, "min": min(ars), "max": max(ars), "seeds": sorted(seeds),
                                 "ar": [seeds[k][0] for k in sorted(seeds)]}
        rows.append(row)
        print(f"| {label} | {setting} | {prop} | " + " | ".join(cells) + " |")
    if a.out:
        write_json(a.out, {"files": [f"{l}={p}" for l, p in pairs], "rows": rows})


if __name__ == "__main__":
    main()
