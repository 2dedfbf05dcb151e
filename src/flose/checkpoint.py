"""The run directory: what ``flose train`` writes and what inference loads, in one place.

Layout of ``RUN_DIR`` (every weight file is safetensors: tensors and string metadata only, no pickle)::

    config.json            FloseConfig (model, data and training settings)
    objects.json           obj_ids, diameters (mm) and mesh fingerprints of the objects it was trained on
    encoder.safetensors    overlap encoder Phi (EMA weights of phase 1)
    flow.safetensors       flow model Psi (EMA weights of phase 2)
    pca.safetensors        appearance PCA basis (G -> F), when the model uses appearance features
    features/              cached per-object query features S^Q (rebuilt from the meshes when absent)
    train_state/           optimiser state per phase, for ``--resume`` (training only)
    metrics_<phase>.csv    training log

:func:`load_checkpoint` rebuilds the model from it; :func:`export_checkpoint` copies the inference part.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save
from torch import nn

from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.io.files import atomic_write_bytes
from flose.model import FloseModel

#: The training phases, in order; each writes ``RUN_DIR/<phase>.safetensors``.
PHASES = ("encoder", "flow")
#: The files whose content defines a trained model (what inference reads).
MODEL_FILES = ("config.json", "objects.json", "encoder.safetensors", "flow.safetensors", "pca.safetensors")


def checkpoint_digest(run_dir: str | Path) -> str:
    """A short sha256 over the model files of a run directory: equal digests, equal model."""
    h = hashlib.sha256()
    for name in MODEL_FILES:
        p = Path(run_dir) / name
        h.update(name.encode())
        h.update(p.read_bytes() if p.is_file() else b"-")
    return h.hexdigest()[:16]


def save_safetensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict | None = None) -> None:
    """Atomic safetensors write (contiguous CPU copies)."""
    data = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()},
                metadata={k: str(v) for k, v in (metadata or {}).items()})
    atomic_write_bytes(path, data)


def load_safetensors(path: str | Path) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file (no pickle: the format holds only tensors and string metadata)."""
    if not Path(path).is_file():
        raise FloseInputError(path, "weights file not found", "train first, or pass the run directory of a finished training")
    return load_file(str(path))


def load_weights(module: nn.Module, tensors: dict[str, torch.Tensor], strict: bool = True, where: str = "") -> dict:
    """Load by name; shapes must match. Returns {"missing": [...], "unexpected": [...], "mismatched": [...]}."""
    own = module.state_dict()
    ok, mismatched = {}, []
    for k, v in tensors.items():
        if k in own:
            if own[k].shape == v.shape:
                ok[k] = v
            else:
                mismatched.append(f"{k}: {tuple(v.shape)} vs {tuple(own[k].shape)}")
    missing = [k for k in own if k not in ok]
    unexpected = [k for k in tensors if k not in own]
    if strict and (missing or unexpected or mismatched):
        raise FloseInputError(where or None, f"weights do not match the model ({len(missing)} missing, "
                              f"{len(unexpected)} unexpected, {len(mismatched)} with other shapes)",
                              "use the checkpoint's own config.json / the same preset")
    module.load_state_dict(ok, strict=False)
    return {"missing": missing, "unexpected": unexpected, "mismatched": mismatched}


def load_checkpoint(run_dir: str | Path, device="cpu") -> tuple[FloseModel, FloseConfig]:
    """Rebuild the model of a run directory (config.json + encoder/flow safetensors)."""
    run_dir = Path(run_dir)
    p = run_dir / "config.json"
    if not p.is_file():
        raise FloseInputError(p, "not a Flose run directory (config.json missing)", "pass the --out folder of `flose train`")
    cfg = FloseConfig.from_dict(json.loads(p.read_text()))
    model = FloseModel(cfg).to(device)
    for name in PHASES:
        w = run_dir / f"{name}.safetensors"
        if w.is_file():
            load_weights(getattr(model, name if name == "encoder" else "flow"), load_safetensors(w), where=str(w))
    model.eval()
    return model, cfg


def export_checkpoint(run_dir: str | Path, out_dir: str | Path, half: bool = True) -> dict:
    """Copy what inference needs from a run directory into ``out_dir``: ``config.json``, ``objects.json``,
    ``pca.safetensors`` and the (EMA) weights, stored as float16 when ``half`` (half the size; the model
    computes in float32 after loading). Query features are not copied: the estimator rebuilds them from
    the meshes on first use and caches them. Returns file sizes in bytes."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes = {}
    for name in ("config.json", "objects.json", "pca.safetensors"):
        if (run_dir / name).is_file():
            shutil.copyfile(run_dir / name, out_dir / name)
            sizes[name] = (out_dir / name).stat().st_size
    for name in PHASES:
        w = load_safetensors(run_dir / f"{name}.safetensors")
        if half:
            w = {k: v.half() if v.is_floating_point() else v for k, v in w.items()}
        save_safetensors(out_dir / f"{name}.safetensors", w, {"phase": name, "dtype": "float16" if half else "float32"})
        sizes[f"{name}.safetensors"] = (out_dir / f"{name}.safetensors").stat().st_size
    return sizes
