"""The descriptive records of metrics.json (`harness.records`): what each says of a run."""

from eval.protocol import get_protocol
from eval.schema import LPIPS_RANDOM_NOTE, Artifacts, FeatureFile
from harness import records
from harness.dataset_view import BenchData, CategoryDataset, dataset_checksum
from harness.plan import SAMPLE_RULE
from pointuv.config import Config, apply_overrides, config_hash
from tests.method_checks import write_synthetic_dataset


def _data(tmp_path, kind: str) -> BenchData:
    write_synthetic_dataset(tmp_path / "data", num_shapes=4, num_test=2)
    return BenchData(CategoryDataset(tmp_path / "data"), kind)


def test_dataset_record_is_paper_comparable_only_for_one_shapenet_category_of_the_paper(tmp_path):
    data = _data(tmp_path, "shapenet")
    test = sorted(data.dataset.ids("test"))
    cat = data.dataset.category_of(test[0])
    rec = records.dataset_record(data, {cat: test})
    assert rec.checksum == dataset_checksum(data.dataset, test) and rec.test_ids == {cat: test}
    assert rec.num_train == len(data.dataset.ids("train")) == 2 and rec.categories == [cat]
    assert rec.paper_comparable is False  # the synthetic category is none of the paper's
    assert records.dataset_record(data, {"chair": test}).paper_comparable is True
    assert records.dataset_record(data, {"chair": test[:1], "table": test[1:]}).paper_comparable is False
    assert records.dataset_record(BenchData(data.dataset, "toy"), {"chair": test}).paper_comparable is False


def test_weights_record_names_the_trunk_measured_else_the_configured_one():
    cfg = Config()
    assert records.weights_record(cfg, "abc", None).lpips_calibrated is True  # alexnet default
    rnd = records.weights_record(apply_overrides(cfg, ["eval.lpips_trunk=random"]), "abc", None)
    assert (rnd.lpips_trunk, rnd.lpips_calibrated, rnd.lpips_sha1) == ("random", False, None)
    measured = records.weights_record(cfg, "abc", ("alexnet", True, "f00d"))
    assert (measured.inception_sha1, measured.lpips_sha1) == ("abc", "f00d")


def test_metrics_file_carries_the_run_config_seeds_and_notes(tmp_path):
    cfg = apply_overrides(Config(), ["eval.bootstrap_seed=7", "seed=3"])
    protocol = get_protocol("pointuv-v1")
    data = _data(tmp_path, "toy")
    test = sorted(data.dataset.ids("test"))
    weights = records.weights_record(cfg, protocol.weights_sha1, ("random", False, None))
    mf = records.metrics_file(
        cfg,
        protocol,
        data,
        {},
        {"chair": test},
        None,
        Artifacts(),
        weights,
        FeatureFile("features/real.npz", "0" * 40),
        {"b warning", "a warning"},
    )
    assert mf.config_hash == config_hash(cfg) and mf.protocol.checksum == protocol.checksum
    assert (mf.seeds.run, mf.seeds.bootstrap, mf.seeds.sample_rule) == (3, 7, SAMPLE_RULE)
    assert mf.seeds.camera_rule == protocol.camera_rule and mf.timings == {}
    assert mf.notes == records.run_notes(data) + [LPIPS_RANDOM_NOTE, "a warning", "b warning"]
    assert len(records.run_notes(data)) == 1 and records.run_notes(BenchData(data.dataset, "meshes")) == []
