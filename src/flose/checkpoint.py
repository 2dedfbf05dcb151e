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
    manifest.json          sha256 and size of each model file (written by ``train`` and ``export_checkpoint``;
                           verified by :func:`load_checkpoint` when present)

:func:`load_checkpoint` rebuilds the model from it; :func:`export_checkpoint` copies the inference part.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save
from torch import nn

from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.io.files import atomic_write_bytes, write_json
from flose.model import FloseModel

#: The training phases, in order; each writes ``RUN_DIR/<phase>.safetensors``.
PHASES = ("encoder", "flow")
#: The files whose content defines a trained model (what inference reads).
MODEL_FILES = ("config.json", "objects.json", "encoder.safetensors", "flow.safetensors", "pca.safetensors")
#: The manifest of a run directory: {"flose_manifest": 1, "files": {name: {"sha256": hex, "size": bytes}}}.
MANIFEST = "manifest.json"
_REEXPORT = "re-export it (`flose export --run RUN --out DIR`) or retrain; do not edit model files by hand"


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (library messages may span several), at most 200 characters."""
    msg = " ".join(str(exc).split()) or type(exc).__name__
    return msg[:200]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(run_dir: str | Path) -> dict:
    """Write ``RUN_DIR/manifest.json``: sha256 and size of each model file present (:data:`MODEL_FILES`).
    Called whenever a run's model files are complete (end of ``train``, ``export_checkpoint``). Returns it."""
    run_dir = Path(run_dir)
    files = {}
    for name in MODEL_FILES:
        p = run_dir / name
        if p.is_file():
            files[name] = {"sha256": _sha256(p), "size": p.stat().st_size}
    man = {"flose_manifest": 1, "files": files}
    atomic_write_bytes(run_dir / MANIFEST, (json.dumps(man, indent=2) + "\n").encode())
    return man


def verify_manifest(run_dir: str | Path) -> bool:
    """Check the model files against ``RUN_DIR/manifest.json`` (when there is one): each listed file must exist
    with the recorded size and sha256. Raises FloseInputError naming the first file that differs; returns whether
    a manifest was checked."""
    run_dir = Path(run_dir)
    mp = run_dir / MANIFEST
    if not mp.is_file():
        return False
    man = _read_json_file(mp, "checkpoint manifest")
    files = man.get("files") if isinstance(man, dict) else None
    if not isinstance(files, dict) or not all(isinstance(v, dict) for v in files.values()):
        raise FloseInputError(mp, "manifest is not {\"files\": {name: {sha256, size}}}", _REEXPORT)
    for name, rec in files.items():
        p = run_dir / str(name)
        if not p.is_file():
            raise FloseInputError(p, f"listed in {MANIFEST} but missing", _REEXPORT)
        size = p.stat().st_size
        if rec.get("size") is not None and rec.get("size") != size:
            raise FloseInputError(p, f"modified or corrupt: {size} bytes, {MANIFEST} says {rec.get('size')}", _REEXPORT)
        if rec.get("sha256") != _sha256(p):
            raise FloseInputError(p, f"modified or corrupt: sha256 differs from {MANIFEST}", _REEXPORT)
    return True


def _read_json_file(path: Path, what: str):
    """A checkpoint JSON file, or a one-line FloseInputError (missing, truncated, not UTF-8)."""
    if not path.is_file():
        raise FloseInputError(path, f"{what} missing: the checkpoint is incomplete", _REEXPORT)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FloseInputError(path, f"{what} is truncated or corrupt (malformed JSON at line {exc.lineno} col {exc.colno})",
                              _REEXPORT) from None
    except UnicodeDecodeError:
        raise FloseInputError(path, f"{what} is not UTF-8 text (corrupt)", _REEXPORT) from None


def read_objects(run_dir: str | Path) -> dict:
    """``RUN_DIR/objects.json`` (obj_ids, diameters, fingerprints), checked to be a JSON object."""
    p = Path(run_dir) / "objects.json"
    d = _read_json_file(p, "objects.json")
    if not isinstance(d, dict) or not isinstance(d.get("fingerprints", {}), dict):
        raise FloseInputError(p, "objects.json is not an object with a fingerprints map", _REEXPORT)
    return d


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
    try:
        return load_file(str(path))
    except Exception as exc:  # safetensors raises SafetensorError (and others) for truncated or corrupt files
        raise FloseInputError(path, f"weights file is truncated or corrupt ({_one_line(exc)})", _REEXPORT) from None


def load_safetensors_metadata(path: str | Path) -> dict[str, str]:
    """The string metadata of a safetensors file (its header only)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except Exception as exc:  # as in load_safetensors
        raise FloseInputError(path, f"weights file is truncated or corrupt ({_one_line(exc)})", _REEXPORT) from None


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
    """Rebuild the model of a run directory. The checkpoint must be complete: config.json, objects.json,
    encoder.safetensors, flow.safetensors (and pca.safetensors when the config uses appearance features), each
    readable, the weights matching the config, and the files matching ``manifest.json`` when there is one.
    Anything else is refused with a one-line FloseInputError naming the file."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FloseInputError(run_dir, "checkpoint folder not found", "pass the --out folder of `flose train` or `flose export`")
    p = run_dir / "config.json"
    if not p.is_file():
        raise FloseInputError(p, "not a Flose run directory (config.json missing)", "pass the --out folder of `flose train`")
    verify_manifest(run_dir)
    raw = _read_json_file(p, "config.json")
    try:
        if not isinstance(raw, dict):
            raise TypeError("not a JSON object")
        cfg = FloseConfig.from_dict(raw)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FloseInputError(p, f"config.json is not a Flose config ({type(exc).__name__}: {_one_line(exc)})",
                              _REEXPORT) from None
    read_objects(run_dir)
    need = [f"{name}.safetensors" for name in PHASES] + (["pca.safetensors"] if cfg.use_appearance else [])
    for name in need:
        if not (run_dir / name).is_file():
            fix = ("finish the training (`flose train --resume --out RUN`), then export it" if name in
                   ("encoder.safetensors", "flow.safetensors") else _REEXPORT)
            raise FloseInputError(run_dir / name, f"{name} missing: the checkpoint is incomplete", fix)
    try:
        model = FloseModel(cfg).to(device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise FloseInputError(p, f"config.json does not build a model ({_one_line(exc)})", _REEXPORT) from None
    for name in PHASES:
        w = run_dir / f"{name}.safetensors"
        load_weights(getattr(model, name if name == "encoder" else "flow"), load_safetensors(w), where=str(w))
    if cfg.use_appearance:
        _check_pca(run_dir / "pca.safetensors")
    model.eval()
    return model, cfg


def _check_pca(path: Path) -> None:
    """The PCA basis opens and holds mean, components and explained_variance."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="numpy") as f:
            for k in ("mean", "components", "explained_variance"):
                f.get_tensor(k)
    except Exception as exc:  # SafetensorError and friends for truncated / corrupt files
        raise FloseInputError(path, f"PCA basis is truncated or corrupt ({_one_line(exc)})", _REEXPORT) from None


def same_backend(trained: str, given: str, where) -> str:
    """``given`` when it names the backend the model was trained with (only where its weights live may differ, e.g.
    ``dinov2:/other/dir`` for ``dinov2:/old/dir``); otherwise a one-line error."""
    if given.split(",")[0].partition(":")[0].strip() != trained.split(",")[0].partition(":")[0].strip():
        raise FloseInputError(where, f"--appearance {given!r} is another backend than the one the model was trained "
                              f"with ({trained!r})", "pass the same backend with the new location of its weights")
    return given


def export_checkpoint(run_dir: str | Path, out_dir: str | Path, half: bool = True, appearance: str | None = None) -> dict:
    """Copy what inference needs from a run directory into ``out_dir``: ``config.json``, ``objects.json``,
    ``pca.safetensors`` and the (EMA) weights, stored as float16 when ``half`` (half the size; the model
    computes in float32 after loading). Query features are not copied: the estimator rebuilds them from
    the meshes on first use and caches them. ``appearance``: the same backend at another location (e.g. the
    DINOv2 weights' folder on the machine the checkpoint goes to), written into the exported config.json.
    Returns file sizes in bytes."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if not (run_dir / "config.json").is_file():
        raise FloseInputError(run_dir / "config.json", "not a Flose run directory (config.json missing)",
                              "pass the --out folder of `flose train`")
    verify_manifest(run_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FloseInputError(out_dir, "export folder is a file", "pass a folder for the checkpoint")
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes = {}
    for name in ("config.json", "objects.json", "pca.safetensors"):
        if (run_dir / name).is_file():
            shutil.copyfile(run_dir / name, out_dir / name)
            sizes[name] = (out_dir / name).stat().st_size
    if appearance is not None:
        cfg = json.loads((run_dir / "config.json").read_text())
        cfg["appearance"] = same_backend(cfg.get("appearance", ""), appearance, run_dir / "config.json")
        write_json(out_dir / "config.json", cfg)
        sizes["config.json"] = (out_dir / "config.json").stat().st_size
    for name in PHASES:
        w = load_safetensors(run_dir / f"{name}.safetensors")
        if half:
            w = {k: v.half() if v.is_floating_point() else v for k, v in w.items()}
        save_safetensors(out_dir / f"{name}.safetensors", w, {"phase": name, "dtype": "float16" if half else "float32"})
        sizes[f"{name}.safetensors"] = (out_dir / f"{name}.safetensors").stat().st_size
    write_manifest(out_dir)
    return sizes
