"""The training data pipeline: on-disk shards (memory-mapped, resumable, keyed) and DataLoader workers that give the
batches, and so the run, of the in-process path."""

import csv
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from flose.checkpoint import load_safetensors
from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.synth import SynthConfig, generate_dataset
from flose.training import TrainData, train
from flose.training import shards as sh
from flose.training.loader import StepBatchSampler, make_loader


@pytest.fixture(scope="module")
def prepared(data, tmp_path_factory):
    """A clean preparation, one image per shard (3 shards)."""
    run = tmp_path_factory.mktemp("clean")
    return TrainData(_cfg(), data, "train_pbr", run, progress=False, images_per_shard=1)


def _cfg(**train_kw):
    c = FloseConfig.preset_config("tiny")
    return replace(c, train=replace(c.train, **train_kw))


def _tensors(cache):
    return {p.name: load_safetensors(p) for p in sorted(cache.glob("*.safetensors"))}


def _equal(a, b):
    assert a.keys() == b.keys()
    for f in a:
        assert a[f].keys() == b[f].keys(), f
        for k in a[f]:
            assert torch.equal(a[f][k], b[f][k]), (f, k)


def test_workers_give_the_batches_of_the_in_process_path(prepared):
    sampler = StepBatchSampler("encoder", 3, 5, accum=2, micro_batch=2, world=2, rank=1)
    keys = list(sampler)
    assert len(keys) == len(sampler) == 4 and keys[1] == [("encoder", 3, i, False) for i in (6, 7)]
    ref = [prepared.batch("encoder", s, range(first, first + 2), "cpu") for s in (3, 4) for first in (2, 6)]
    got = list(make_loader(prepared, sampler, workers=2, prefetch_factor=2))
    assert len(got) == len(ref)
    for a, b in zip(ref, got):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_train_with_two_workers_equals_zero_workers_and_resumes(data, prepared, tmp_path):
    """Same losses and weights with --workers 0 and 2 (accumulation 2); a run stopped at step 2 and resumed
    with workers equals the uninterrupted one."""
    cfg = _cfg(steps_encoder=3, batch_size=4, micro_batch=2)
    runs = {}
    for name, workers, stop in (("w0", 0, None), ("w2", 2, None), ("cut", 2, 2)):
        run = runs[name] = tmp_path / name
        shutil.copytree(prepared.run_dir / "cache", run / "cache")  # the preparation is not what is compared here
        shutil.copytree(prepared.run_dir / "features", run / "features")
        shutil.copy(prepared.run_dir / "pca.safetensors", run / "pca.safetensors")
        # (TrainData in train() uses the default shard size: a new preparation, the same in all three runs)
        train(cfg, data, "train_pbr", run, phase="encoder", progress=False, workers=workers, stop_at_step=stop)
    train(cfg, data, "train_pbr", runs["cut"], phase="encoder", progress=False, workers=2, resume=True)
    loss = {k: [float(r["loss"]) for r in csv.DictReader(open(v / "metrics_encoder.csv"))] for k, v in runs.items()}
    assert len(loss["w0"]) == 3 and loss["w0"] == loss["w2"] == loss["cut"]
    w = {k: load_safetensors(v / "encoder.safetensors") for k, v in runs.items()}
    for k in w["w0"]:
        assert torch.equal(w["w0"][k], w["w2"][k]), k
        assert torch.allclose(w["w0"][k], w["cut"][k], atol=1e-6, rtol=0), k


def test_a_killed_preparation_resumes_from_its_finished_shards(data, prepared, tmp_path, monkeypatch):
    clean = prepared.cache
    run = tmp_path / "run"
    shutil.copytree(prepared.run_dir, run)
    cache = run / "cache" / clean.name
    # killed: no index yet, shard 1 written but not marked done, shard 2 only as a half-written temporary
    (cache / "index.safetensors").unlink()
    (cache / "shard-00001.done").unlink()
    (cache / "shard-00002.done").unlink()
    data2 = (cache / "shard-00002.safetensors").read_bytes()
    (cache / "shard-00002.safetensors").unlink()
    (cache / ".shard-00002.safetensors.x.tmp").write_bytes(data2[: len(data2) // 2])
    done = []
    real = TrainData._prepare_shard
    monkeypatch.setattr(TrainData, "_prepare_shard", lambda self, s, ims, b: (done.append(s), real(self, s, ims, b)))
    d = TrainData(_cfg(), data, "train_pbr", run, progress=False, images_per_shard=1)
    assert done == [1, 2]  # shard 0 is kept as it was
    assert not list(cache.glob("*.tmp"))  # the killed write's temporary is gone
    _equal(_tensors(clean), _tensors(cache))
    assert np.array_equal(d.loc, prepared.loc) and np.array_equal(d.ids, prepared.ids)
    s1, s2 = prepared.sample("encoder", 1, 3), d.sample("encoder", 1, 3)
    assert np.array_equal(s1.t, s2.t) and np.array_equal(s1.feat_t, s2.feat_t)
    done.clear()
    TrainData(_cfg(), data, "train_pbr", run, progress=False, images_per_shard=1)
    assert done == []  # prepared: read back, nothing redone


def test_a_cache_of_other_settings_is_refused_never_mixed(data, prepared, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(prepared.run_dir, run)
    other = replace(_cfg(), min_px=80)
    d = TrainData(other, data, "train_pbr", run, progress=False, images_per_shard=1)
    assert d.key != prepared.key and sorted(p.name for p in (run / "cache").iterdir()) == sorted(
        [prepared.cache.name, d.cache.name])  # other settings: another cache, side by side
    # a cache under the name of other settings (copied by hand, a hash collision) is refused, file by file
    shutil.rmtree(d.cache)
    shutil.copytree(prepared.cache, d.cache)
    with pytest.raises(FloseInputError, match="other settings"):
        TrainData(other, data, "train_pbr", run, progress=False, images_per_shard=1)
    (d.cache / "index.safetensors").unlink()
    with pytest.raises(FloseInputError, match="other settings"):  # the finished shards' markers too
        TrainData(other, data, "train_pbr", run, progress=False, images_per_shard=1)
    # and another shard size is another key
    assert TrainData(_cfg(), data, "train_pbr", run, progress=False, images_per_shard=2).key != prepared.key


def test_train_data_holds_an_index_not_the_clouds(prepared, monkeypatch):
    assert not hasattr(prepared, "clouds") and not hasattr(prepared, "instances")
    ram = sum(v.nbytes for v in vars(prepared).values() if isinstance(v, np.ndarray))
    assert ram <= 200 * prepared.n_instances  # ids, R, t, shard locations, train/val indices
    points = sum(int(n) for n in prepared.loc[:, 2])
    assert points > 1000 * prepared.n_instances  # the clouds are far larger, and on disk
    reads = []
    real = sh.ShardReader.read
    monkeypatch.setattr(sh.ShardReader, "read", lambda self, *a: (reads.append(a), real(self, *a))[1])
    prepared.sample("flow", 2, 0)
    assert len(reads) == 1  # one instance read from its shard per sample
    s, a, n = (int(v) for v in reads[0])
    tc = real(prepared.reader, s, a, n)
    assert tc.points.shape == (n, 3) and tc.features.dtype == np.float16
    with sh.safe_open(str(sh.shard_path(prepared.cache, s)), framework="np") as f:
        assert np.array_equal(tc.points, f.get_tensor("points")[a:a + n].astype(np.float64))
        assert np.array_equal(tc.features, f.get_tensor("features")[a:a + n])
    # no shard stays mapped after the reads (its pages would count in the RSS)
    for i in range(prepared.n_instances):
        prepared.instance(i)
    with open("/proc/self/maps") as f:
        assert str(prepared.cache) not in f.read()


def test_data_with_other_objects_is_projected_with_the_runs_pca_which_is_never_refitted(data, prepared, tmp_path):
    """`eval_model --dataset HELDOUT` prepares a split with fewer objects in the run's folder: the run's PCA (part of
    its model, in its manifest) must project it unchanged; refitting it on those objects overwrote the model."""
    other = tmp_path / "other"
    generate_dataset(other, scenes=1, images_per_scene=1, seed=5, splits=("test",), builtin="1,3",
                     config=SynthConfig(width=160, height=120), progress=False)
    run = tmp_path / "run"
    shutil.copytree(prepared.run_dir, run)
    before = (run / "pca.safetensors").read_bytes()
    d = TrainData(_cfg(), other, "test", run, progress=False, images_per_shard=1)
    assert d.obj_ids != prepared.obj_ids  # another object set: a fit on it would give another basis
    assert (run / "pca.safetensors").read_bytes() == before
    assert np.array_equal(d.pca.components_, prepared.pca.components_)
    assert np.array_equal(d.pca.mean_, prepared.pca.mean_)
    # a fresh training into that folder (fit_pca, what `flose train` passes without --resume) fits its own basis
    shutil.rmtree(d.cache)
    fresh = TrainData(_cfg(), other, "test", run, progress=False, images_per_shard=1, fit_pca=True)
    assert (run / "pca.safetensors").read_bytes() != before
    assert not np.array_equal(fresh.pca.components_, prepared.pca.components_)
