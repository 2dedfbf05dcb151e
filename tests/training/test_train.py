"""Training loop: end to end on a tiny synthetic dataset, resume == uninterrupted, DDP (2 x gloo) == 1 process."""

import os
import shutil
import socket
import time
from dataclasses import replace

import pytest
import torch
import torch.multiprocessing as mp

from flose.config import FloseConfig
from flose.checkpoint import load_checkpoint, load_safetensors
from flose.training import train


def _cfg(**train_kw):
    c = FloseConfig.preset_config("tiny")
    return replace(c, train=replace(c.train, **train_kw))


def _same(a, b, tol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=tol, rtol=0), k


def test_train_writes_a_usable_run_dir(data, tmp_path):
    run = tmp_path / "run"
    rep = train(_cfg(), data, "train_pbr", run, progress=False)
    for f in ("config.json", "encoder.safetensors", "flow.safetensors", "pca.safetensors", "objects.json",
              "metrics_encoder.csv", "metrics_flow.csv", "train_state/encoder.safetensors"):
        assert (run / f).is_file(), f
    assert rep["encoder"]["steps"] == 4 and rep["flow"]["steps"] == 4
    model, cfg = load_checkpoint(run)
    assert cfg == _cfg()
    enc = load_safetensors(run / "encoder.safetensors")
    _same({k: v for k, v in model.encoder.state_dict().items()}, enc)


def test_encoder_correspondence_term_is_trained_and_logged(data, tmp_path):
    """--match-weight adds the InfoNCE term to phase 1: loss = BCE + w * match, both logged (the held-out
    match10 column is in the log's header; this tiny set has no held-out images to fill it)."""
    import csv

    from flose.model import FloseModel

    base = _cfg()
    cfg = replace(base, encoder=replace(base.encoder, match_weight=0.5))
    run = tmp_path / "run"
    train(cfg, data, "train_pbr", run, phase="encoder", progress=False)
    rows = list(csv.DictReader(open(run / "metrics_encoder.csv")))
    r = rows[-1]
    assert abs(float(r["loss"]) - (float(r["loss_bce"]) + 0.5 * float(r["loss_match"]))) < 1e-4 * float(r["loss"])
    assert "val_match10" in rows[0] and "val_loss_match" in rows[0]
    # without the term the loss is the BCE alone (the paper)
    from flose.training import TrainData

    b = TrainData(cfg, data, "train_pbr", run, progress=False).batch("encoder", 0, range(2), "cpu")
    m = FloseModel(base).eval()
    loss, parts = m.overlap_loss(b)
    assert "loss_match" not in parts and loss.item() == parts["loss_bce"]


def test_resume_gives_the_same_weights(data, tmp_path):
    cfg = _cfg(steps_encoder=4, steps_flow=4)
    a, b = tmp_path / "a", tmp_path / "b"
    train(cfg, data, "train_pbr", a, phase="encoder", progress=False)
    shutil.copytree(a / "cache", b / "cache")  # skip the data preparation (identical by construction)
    shutil.copytree(a / "features", b / "features")
    train(cfg, data, "train_pbr", b, phase="encoder", progress=False, stop_at_step=2)
    half = load_safetensors(b / "encoder.safetensors")
    # a log written by another version (other column order): the resumed rows must follow its header
    import csv

    log = b / "metrics_encoder.csv"
    old_rows = list(csv.DictReader(open(log)))
    cols = list(reversed(list(old_rows[0])))
    with open(log, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(old_rows)
    train(cfg, data, "train_pbr", b, phase="encoder", progress=False, resume=True)
    wa, wb = load_safetensors(a / "encoder.safetensors"), load_safetensors(b / "encoder.safetensors")
    _same(wa, wb, tol=1e-6)
    with pytest.raises(AssertionError):
        _same(wa, half, tol=1e-6)  # the interrupted state really was different
    rows = list(csv.DictReader(open(log)))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4] and all(0 < float(r["lr"]) < 1 for r in rows)


def test_resume_with_longer_schedule_continues_a_finished_run(data, tmp_path):
    import json

    cfg = _cfg(steps_encoder=2, steps_flow=2)
    run = tmp_path / "run"
    train(cfg, data, "train_pbr", run, progress=False)
    done = load_safetensors(run / "flow.safetensors")
    # without new lengths a finished run stays finished
    rep = train(cfg, data, "train_pbr", run, progress=False, resume=True)
    assert rep["flow"] == {"phase": "flow", "skipped": "already complete"}
    rep = train(cfg, data, "train_pbr", run, phase="flow", progress=False, resume=True, resume_steps={"steps_flow": 4})
    assert rep["flow"]["steps"] == 4 and rep["flow"]["total_steps"] == 4
    assert json.loads((run / "config.json").read_text())["train"]["steps_flow"] == 4
    with pytest.raises(AssertionError):
        _same(done, load_safetensors(run / "flow.safetensors"), tol=1e-7)  # training went on
    with pytest.raises(ValueError, match="steps_flow"):
        train(cfg, data, "train_pbr", run, phase="flow", progress=False, resume=True, resume_steps={"lr_flow": 1.0})


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, data, run, cfg, max_minutes=None, workers=0):
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    train(cfg, data, "train_pbr", run, phase="flow", progress=False, device="cpu", max_minutes=max_minutes,
          workers=workers)
    torch.distributed.destroy_process_group()


@pytest.mark.slow  # 73 s here (2 processes x 2 workers on 2 busy cores)
def test_ddp_two_processes_match_one(data, tmp_path):
    """2 gloo processes, each with 2 DataLoader workers building its samples, train the weights of 1 process."""
    torch.set_num_threads(1)
    one, two = tmp_path / "one", tmp_path / "two"
    cfg1 = _cfg(batch_size=4, micro_batch=4, steps_flow=3)
    train(cfg1, data, "train_pbr", one, phase="flow", progress=False)
    shutil.copytree(one / "cache", two / "cache")
    shutil.copytree(one / "features", two / "features")
    cfg2 = _cfg(batch_size=4, micro_batch=2, steps_flow=3)  # 2 processes x 2 samples = the same global batch
    mp.spawn(_ddp_worker, args=(2, _free_port(), data, two, cfg2, None, 2), nprocs=2, join=True)
    w1, w2 = load_safetensors(one / "flow.safetensors"), load_safetensors(two / "flow.safetensors")
    _same(w1, w2, tol=2e-5)
    # and training really moved the weights (the comparison is not between two untouched inits)
    torch.manual_seed(cfg1.train.seed)
    from flose.model import FloseModel

    init = FloseModel(cfg1).flow.state_dict()
    assert max(float((w1[k] - init[k]).abs().max()) for k in w1) > 1e-4


def test_flow_phase_uses_the_runs_encoder_and_the_command_lines_flow(data, tmp_path):
    import json

    cfg = _cfg()
    run = tmp_path / "run"
    train(cfg, data, "train_pbr", run, phase="encoder", progress=False)
    cfg2 = replace(cfg, flow=replace(cfg.flow, param="edm"), train=replace(cfg.train, lr_flow=1e-4),
                   encoder=replace(cfg.encoder, grid_size=0.5))  # a different encoder must be ignored
    train(cfg2, data, "train_pbr", run, phase="flow", progress=False)
    saved = json.loads((run / "config.json").read_text())
    assert saved["flow"]["param"] == "edm" and saved["train"]["lr_flow"] == 1e-4
    assert FloseConfig.from_dict(saved).encoder == cfg.encoder
    model, c = load_checkpoint(run)
    assert c.flow.param == "edm"


def test_lr_schedule_follows_the_progress_of_a_time_budget():
    from flose.training.trainer import lr_factor

    total, warm = 1000, 10
    assert lr_factor(500, total, warm, "cosine") == pytest.approx(lr_factor(500, total, warm, "cosine", progress=0.0))
    assert lr_factor(100, total, warm, "cosine", progress=1.0) == pytest.approx(0.01)  # the tail, 100 steps in
    assert lr_factor(100, total, warm, "cosine", progress=0.5) < lr_factor(100, total, warm, "cosine")
    assert lr_factor(5, total, warm, "cosine", progress=0.9) == pytest.approx(0.6)  # warm-up stays step-based


def test_max_minutes_anneals_a_long_schedule_and_the_stop_is_final(data, tmp_path):
    import csv

    first = tmp_path / "first"
    train(_cfg(steps_encoder=1, steps_flow=1), data, "train_pbr", first, progress=False)
    run = tmp_path / "run"
    shutil.copytree(first / "cache", run / "cache")  # skip the data preparation
    shutil.copytree(first / "features", run / "features")
    cfg = _cfg(steps_encoder=100000, steps_flow=100000, warmup_steps=2)
    rep = train(cfg, data, "train_pbr", run, phase="encoder", progress=False, max_minutes=0.15)
    r = rep["encoder"]
    assert r["stopped_by_budget"] and r["progress"] == 1.0 and 1 <= r["steps"] < 100000
    rows = list(csv.DictReader(open(run / "metrics_encoder.csv")))
    lrs = [float(x["lr"]) for x in rows]
    assert lrs[-1] < 0.05 * cfg.train.lr_encoder  # annealed to the schedule's tail, not stopped at its start
    assert max(lrs) > 0.5 * cfg.train.lr_encoder
    assert all(b <= a + 1e-12 for a, b in zip(lrs[2:], lrs[3:]))  # after warm-up it only goes down
    again = train(cfg, data, "train_pbr", run, phase="encoder", progress=False, resume=True)
    assert again["encoder"] == {"phase": "encoder", "skipped": "already complete"}


def test_ddp_with_a_time_budget_stops_every_process_at_the_same_step(data, tmp_path):
    import json

    first = tmp_path / "first"
    train(_cfg(steps_encoder=1, steps_flow=1), data, "train_pbr", first, progress=False)
    run = tmp_path / "run"
    shutil.copytree(first / "cache", run / "cache")
    shutil.copytree(first / "features", run / "features")
    cfg = _cfg(batch_size=4, micro_batch=2, steps_flow=100000, warmup_steps=1)
    # processes that disagreed on when the budget ends would hang in the next all-reduce (the timeout fails it)
    ctx = mp.spawn(_ddp_worker, args=(2, _free_port(), data, run, cfg, 0.1), nprocs=2, join=False)
    deadline = time.time() + 120
    while not ctx.join(timeout=1):
        if time.time() > deadline:
            for proc in ctx.processes:
                proc.terminate()
            pytest.fail("DDP run with --max-minutes did not finish (the processes disagreed on when to stop)")
    st = json.loads((run / "train_state" / "flow.json").read_text())
    assert st["progress"] == 1.0 and 1 <= st["step"] < 100000  # both stopped by the budget (no step count: that is the clock)


def _prep_worker(rank, world, port, data, run, cfg):
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from flose.training.data import TrainData

    from flose.training import data as data_module

    real_fit = data_module.PCAProjector.fit

    def fit(self, x):  # leaves a mark per process that fits a PCA
        (run / f"fitted-by-rank-{rank}").touch()
        return real_fit(self, x)

    real_shard = TrainData._prepare_shard

    def prepare_shard(self, s, images, backend):  # and one per shard a process prepares
        (run / f"shard-{s}-by-rank-{rank}").touch()
        return real_shard(self, s, images, backend)

    data_module.PCAProjector.fit = fit
    TrainData._prepare_shard = prepare_shard
    torch.distributed.init_process_group("gloo")
    TrainData(cfg, data, "train_pbr", run, progress=False, images_per_shard=1)
    torch.distributed.destroy_process_group()


def test_ddp_data_preparation_is_split_and_gives_the_one_process_cache(data, tmp_path):
    """Two processes prepare from scratch (rank 0: query features + PCA; rank r the shards r, r + 2, ...): the
    shards, the index and the PCA basis they leave are bit-identical to one process's."""
    from flose.training.data import TrainData

    torch.set_num_threads(1)
    cfg = _cfg()
    one, two = tmp_path / "one", tmp_path / "two"
    TrainData(cfg, data, "train_pbr", one, progress=False, images_per_shard=1)
    mp.spawn(_prep_worker, args=(2, _free_port(), data, two, cfg), nprocs=2, join=True)
    d1, d2 = list((one / "cache").iterdir()), list((two / "cache").iterdir())
    assert len(d1) == 1 and [p.name for p in d1] == [p.name for p in d2]
    f1, f2 = sorted(p.name for p in d1[0].iterdir()), sorted(p.name for p in d2[0].iterdir())
    assert f1 == f2 and "index.safetensors" in f1 and sum(n.endswith(".done") for n in f1) == 3
    for name in f1:
        if name.endswith(".safetensors"):
            a, b = load_safetensors(d1[0] / name), load_safetensors(d2[0] / name)
            assert a.keys() == b.keys()
            for k in a:
                assert torch.equal(a[k], b[k]), (name, k)
    # (the files' bytes differ: safetensors orders the metadata keys of its header at random)
    p1, p2 = load_safetensors(one / "pca.safetensors"), load_safetensors(two / "pca.safetensors")
    assert p1.keys() == p2.keys() and all(torch.equal(p1[k], p2[k]) for k in p1)
    assert sorted(p.name for p in two.glob("fitted-by-rank-*")) == ["fitted-by-rank-0"]  # only rank 0 fitted the PCA
    # each shard prepared once, by its rank (3 images, 1 per shard: rank 0 shards 0 and 2, rank 1 shard 1)
    assert sorted(p.name for p in two.glob("shard-*-by-rank-*")) == ["shard-0-by-rank-0", "shard-1-by-rank-1",
                                                                       "shard-2-by-rank-0"]
