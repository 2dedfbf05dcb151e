"""A checkpoint is complete or refused: missing, truncated, corrupt, modified or mismatched model files give one
line naming the file and the fix (never a traceback); the manifest is written by export and verified on load."""

import json
import shutil

import pytest

from flose.checkpoint import MANIFEST, export_checkpoint, load_checkpoint, verify_manifest, write_manifest
from flose.cli import main
from flose.errors import FloseInputError
from flose.inference.estimator import DEFAULT_CHECKPOINT


@pytest.fixture()
def ckpt(tmp_path):
    d = tmp_path / "ckpt"
    shutil.copytree(DEFAULT_CHECKPOINT, d, ignore=shutil.ignore_patterns("features"))
    return d


def _refused(d, *words):
    with pytest.raises(FloseInputError) as ei:
        load_checkpoint(d)
    msg = str(ei.value)
    assert "\n" not in msg and "(fix: " in msg, msg
    for w in words:
        assert w in msg, (w, msg)
    return msg


def test_packaged_checkpoint_has_a_manifest_that_verifies():
    assert (DEFAULT_CHECKPOINT / MANIFEST).is_file()
    assert verify_manifest(DEFAULT_CHECKPOINT)
    files = json.loads((DEFAULT_CHECKPOINT / MANIFEST).read_text())["files"]
    assert set(files) == {"config.json", "objects.json", "encoder.safetensors", "flow.safetensors", "pca.safetensors"}


@pytest.mark.parametrize("name", ["objects.json", "encoder.safetensors", "flow.safetensors", "pca.safetensors"])
def test_a_missing_model_file_is_named(ckpt, name):
    (ckpt / MANIFEST).unlink()
    (ckpt / name).unlink()
    _refused(ckpt, name, "missing")


def test_missing_file_listed_in_the_manifest(ckpt):
    (ckpt / "flow.safetensors").unlink()
    _refused(ckpt, "flow.safetensors", "missing")


def test_missing_config_and_folder(ckpt, tmp_path):
    _refused(tmp_path / "nope", "not found")
    (ckpt / "config.json").unlink()
    _refused(ckpt, "config.json")


@pytest.mark.parametrize("name", ["config.json", "objects.json", "encoder.safetensors", "flow.safetensors",
                                  "pca.safetensors"])
@pytest.mark.parametrize("manifest", [True, False])
def test_truncated_files_are_refused_in_one_line(ckpt, name, manifest):
    if not manifest:
        (ckpt / MANIFEST).unlink()
    p = ckpt / name
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    msg = _refused(ckpt, name)
    if manifest:
        assert "modified or corrupt" in msg and "re-export" in msg
    else:
        assert "corrupt" in msg or "truncated" in msg


def test_a_bit_flip_is_caught_by_the_manifest(ckpt):
    p = ckpt / "flow.safetensors"
    data = bytearray(p.read_bytes())
    data[-100] ^= 0xFF  # same size, one weight changed: only the hash sees it
    p.write_bytes(bytes(data))
    _refused(ckpt, "flow.safetensors", "modified or corrupt", "sha256")


def test_garbage_safetensors_without_manifest(ckpt):
    (ckpt / MANIFEST).unlink()
    (ckpt / "encoder.safetensors").write_bytes(b"\xff" * 64)
    _refused(ckpt, "encoder.safetensors", "corrupt")


def test_config_that_does_not_match_the_weights(ckpt):
    (ckpt / MANIFEST).unlink()
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["flow"]["depth"] = cfg["flow"].get("depth", 4) + 2
    (ckpt / "config.json").write_text(json.dumps(cfg))
    _refused(ckpt, "do not match")


def test_config_that_is_not_a_config(ckpt):
    (ckpt / MANIFEST).unlink()
    (ckpt / "config.json").write_text("[1, 2, 3]")
    _refused(ckpt, "config.json", "not a Flose config")
    (ckpt / "config.json").write_text('{"preset": "cpu"}')
    _refused(ckpt, "config.json", "not a Flose config")


def test_corrupt_manifest_is_refused(ckpt):
    (ckpt / MANIFEST).write_text('{"files": ')
    _refused(ckpt, MANIFEST)


def test_export_writes_a_manifest_that_load_verifies(ckpt, tmp_path):
    out = tmp_path / "exported"
    export_checkpoint(ckpt, out, half=True)
    assert verify_manifest(out)
    load_checkpoint(out)
    (out / "objects.json").write_text((out / "objects.json").read_text() + " ")
    _refused(out, "objects.json", "modified or corrupt")
    write_manifest(out)  # re-made: accepted again
    load_checkpoint(out)


def test_cli_refuses_a_corrupt_checkpoint_in_one_line(ckpt, tmp_path, capsys):
    p = ckpt / "encoder.safetensors"
    p.write_bytes(p.read_bytes()[:1000])
    rc = main(["predict", "--input", "lmo_can", "--out", str(tmp_path / "o"), "--checkpoint", str(ckpt),
               "--preset", "paper"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and "encoder.safetensors" in lines[0]
