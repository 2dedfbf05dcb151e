"""Sharded inference: `flose predict --shard I/N` (or torchrun's RANK/WORLD_SIZE) and `flose merge-results`.

The flow is replaced by the oracle (ground truth + outliers) so every image has rows: the merged shards must give
the one-process CSV row for row (all columns but the per-image time)."""

import json

import pytest

from tests.helpers.oracles import OracleProposer
from flose.cli import main
from flose.errors import FloseInputError
from flose.inference.config import InferenceConfig
from flose.inference.estimator import PoseEstimator
from flose.inference.dataset import merge_results, parse_shard, predict_dataset, shard_csv_path, shard_from_env
from flose.io.bop import BopDataset
from flose.io.results import read_results_csv


def _est(run, data, **kw):
    ds = BopDataset(data)
    gt = {(sc, im, g.obj_id, g.gt_id): (g.R, g.t) for sc in ds.scene_ids("test")
          for im, gts in ds.scene_gt("test", sc).items() for g in gts}
    return PoseEstimator(run, InferenceConfig.preset("paper", steps=2, **kw), proposer=OracleProposer(gt, 0.3))


def _rows(path):
    return [(e.scene_id, e.im_id, e.obj_id, e.score, tuple(e.R.reshape(9)), tuple(e.t)) for e in read_results_csv(path)]


@pytest.fixture(scope="module")
def shards(tiny_run, tmp_path_factory):
    data, run = tiny_run
    d = tmp_path_factory.mktemp("shards")
    est = _est(run, data)
    one = d / "one.csv"
    predict_dataset(est, data, "test", one, progress=False)
    parts = [shard_csv_path(d / "res.csv", (i, 2)) for i in range(2)]
    for i, p in enumerate(parts):
        predict_dataset(est, data, "test", p, progress=False, shard=(i, 2))
    return data, run, d, one, parts


def test_two_shards_merged_give_the_one_process_csv(shards, capsys):
    data, run, d, one, parts = shards
    assert [p.name for p in parts] == ["res.shard-0-of-2.csv", "res.shard-1-of-2.csv"]
    s0 = json.loads(parts[0].with_name(parts[0].name + ".summary.json").read_text())
    s1 = json.loads(parts[1].with_name(parts[1].name + ".summary.json").read_text())
    assert s0["shard"] == [0, 2] and s0["images"] + s1["images"] == s0["images_total"] == 2
    assert not set(map(tuple, s0["image_keys"])) & set(map(tuple, s1["image_keys"]))
    merged = d / "merged.csv"
    assert main(["merge-results", "--out", str(merged), str(parts[1]), str(parts[0])]) == 0  # any order
    ref = _rows(one)
    assert ref and _rows(merged) == ref
    summ = json.loads((d / "merged.csv.summary.json").read_text())
    assert summ["images"] == 2 and summ["estimates"] == len(ref)
    assert summ["inference_config"] == s0["inference_config"]


def test_merge_refuses_overlaps_gaps_and_other_settings(shards, tiny_run):
    data, run, d, one, parts = shards
    out = d / "bad.csv"
    with pytest.raises(FloseInputError, match="given twice"):
        merge_results(out, [parts[0], parts[0]])
    with pytest.raises(FloseInputError, match="missing"):
        merge_results(out, [parts[0]])
    with pytest.raises(FloseInputError, match="not the summary of a sharded run"):
        merge_results(out, [one, parts[1]])
    # a shard run with other inference settings
    other = shard_csv_path(d / "other.csv", (1, 2))
    predict_dataset(_est(run, data, seed=7), data, "test", other, progress=False, shard=(1, 2))
    with pytest.raises(FloseInputError, match="inference settings differ.*seed"):
        merge_results(out, [parts[0], other])
    # an image in two shards (a hand-edited summary: the image lists overlap)
    fake = d / "fake.shard-1-of-2.csv"
    fake.write_bytes(parts[1].read_bytes())
    s = json.loads(parts[1].with_name(parts[1].name + ".summary.json").read_text())
    s["image_keys"] += json.loads(parts[0].with_name(parts[0].name + ".summary.json").read_text())["image_keys"]
    fake.with_name(fake.name + ".summary.json").write_text(json.dumps(s))
    with pytest.raises(FloseInputError, match="also in"):
        merge_results(out, [parts[0], fake])
    assert not out.exists()


@pytest.mark.parametrize("spec, msg", [("2/2", "not in 0..1"), ("0/0", "below 1"), ("a/b", "is not I/N"),
                                       ("-1/2", "not in 0..1"), ("1", "is not I/N")])
def test_bad_shard_is_a_one_line_error(tiny_run, tmp_path, capsys, spec, msg):
    data, run = tiny_run
    rc = main(["predict", "--dataset", str(data), "--checkpoint", str(run), "--out", str(tmp_path / "x.csv"),
               "--shard", spec])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--shard" in err and msg in err, err
    with pytest.raises(FloseInputError):
        parse_shard(spec)


def test_torchrun_environment_shards_automatically(tiny_run, tmp_path, monkeypatch):
    data, run = tiny_run
    assert shard_from_env() is None
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert shard_from_env() == (1, 2)
    out = tmp_path / "res.csv"
    rc = main(["--quiet", "predict", "--dataset", str(data), "--checkpoint", str(run), "--out", str(out),
               "--preset", "paper", "--steps", "1", "--threads", "1"])
    assert rc in (0, 5)  # 5: the 4-step tiny flow fails some poses (recorded as skips)
    p = tmp_path / "res.shard-1-of-2.csv"
    assert p.is_file() and not out.exists()
    assert json.loads(p.with_name(p.name + ".summary.json").read_text())["shard"] == [1, 2]
