"""Training loop: data order, per-sample seeding, lr schedule, EMA, logging, exact resume, errors."""

import json
import math

import pytest
import torch

from pointuv.seeds import derive_seed, texture_seed
from pointuv.train import distributed
from pointuv.train.checkpoint import load_checkpoint
from pointuv.train.ema import EMA
from pointuv.train.loop import BatchPlan, TrainingError, read_log, sample_generators, train_stage
from pointuv.train.lr import CyclicCosineLR, cyclic_cosine_lr
from tests.method_checks import TinyMethod, check_overfits, check_resume_exact, tiny_method, write_synthetic_dataset


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("synth"), num_shapes=5, num_test=1)


# --------------------------------------------------------------------------- lr


def test_cyclic_cosine_golden_values():
    lr = lambda s: cyclic_cosine_lr(s, 2e-4, 0.0, cycle_steps=100)  # noqa: E731
    assert lr(0) == pytest.approx(2e-4)
    assert lr(50) == pytest.approx(1e-4)
    assert lr(25) == pytest.approx(1e-4 * (1 + math.cos(math.pi / 4)))
    assert lr(99) == pytest.approx(1e-4 * (1 + math.cos(math.pi * 0.99)))
    assert lr(100) == pytest.approx(2e-4)  # warm restart
    assert lr(175) == pytest.approx(lr(75))
    assert cyclic_cosine_lr(50, 1.0, 0.2, 100) == pytest.approx(0.6)


def test_warmup_then_cycles():
    vals = [cyclic_cosine_lr(s, 1.0, 0.0, 4, warmup_steps=2) for s in range(8)]
    assert vals == pytest.approx(
        [0.5, 1.0, 1.0, 0.5 * (1 + math.cos(math.pi / 4)), 0.5, 0.5 * (1 + math.cos(3 * math.pi / 4)), 1.0, vals[3]]
    )


def test_scheduler_is_stepped_and_matches_the_formula():
    opt = torch.optim.AdamW(torch.nn.Linear(2, 2).parameters(), lr=3e-4)
    sched = CyclicCosineLR(opt, cycle_steps=5, min_lr=1e-5)
    seen = []
    for _ in range(12):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx([cyclic_cosine_lr(s, 3e-4, 1e-5, 5) for s in range(12)])


def test_lr_schedule_errors():
    with pytest.raises(ValueError, match="cosine_cycle_steps=0 must be >= 1"):
        cyclic_cosine_lr(0, 1.0, 0.0, 0)
    with pytest.raises(ValueError, match="warmup_steps=-1"):
        cyclic_cosine_lr(0, 1.0, 0.0, 4, warmup_steps=-1)


# --------------------------------------------------------------------------- EMA


def test_ema_golden_update():
    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(0.0)
    ema = EMA(net, decay=0.9)
    for value in (1.0, 1.0):
        with torch.no_grad():
            net.weight.fill_(value)
        ema.update(net)
    # 0 -> 0.1 -> 0.19
    assert ema.module.weight.item() == pytest.approx(0.19)
    assert not ema.module.weight.requires_grad
    assert set(ema.state_dict()) == set(net.state_dict())


def test_ema_copies_integer_buffers():
    net = torch.nn.BatchNorm1d(2)
    ema = EMA(net, 0.99)
    net.num_batches_tracked += 7
    ema.update(net)
    assert int(ema.module.num_batches_tracked) == 7


def test_ema_decay_range():
    with pytest.raises(ValueError, match=r"ema_decay=1.0 must be in \[0, 1\)"):
        EMA(torch.nn.Linear(1, 1), 1.0)


# --------------------------------------------------------------------------- data order and seeds


def test_batch_plan_is_a_pure_function_of_step_and_covers_epochs():
    plan = BatchPlan(5, 3, seed=0)
    seq = sum((plan.indices(s) for s in range(10)), [])
    assert sorted(seq[:5]) == list(range(5)) and sorted(seq[5:10]) == list(range(5))
    fresh = BatchPlan(5, 3, seed=0)
    assert fresh.indices(7) == plan.indices(7) == seq[21:24]
    assert BatchPlan(5, 3, seed=1).indices(0) + BatchPlan(5, 3, seed=1).indices(1) != seq[:6]


def test_sample_generators_depend_on_global_index_only():
    a = [torch.rand(2, generator=g) for g in sample_generators(0, 3, range(4))]
    b = [torch.rand(2, generator=g) for g in sample_generators(0, 3, [2, 3])]
    assert torch.equal(a[2], b[0]) and torch.equal(a[3], b[1])
    assert not torch.equal(a[0], a[1])


def test_seed_derivation_is_stable():
    assert derive_seed(1, 2, 3) == derive_seed(1, 2, 3) != derive_seed(1, 2, 4)
    assert 0 <= derive_seed(7) < 2**63
    assert texture_seed(0, "chair/a", 1) != texture_seed(0, "chair/a", 0)
    with pytest.raises(ValueError, match="non-negative"):
        derive_seed(-1)


# --------------------------------------------------------------------------- the loop


def test_train_stage_logs_lr_and_loss_and_saves(synth, tmp_path):
    m = tiny_method()
    path = train_stage(m, "main", synth, tmp_path, steps=10, progress=False)
    assert path == tmp_path / m.stage_key("main") / "checkpoint.pt"
    log = read_log(path.parent)
    assert [e["step"] for e in log] == list(range(1, 11))
    # the lr logged at step s is the one optimiser step s - 1 used
    assert [e["lr"] for e in log] == pytest.approx([cyclic_cosine_lr(s, 1e-2, 0.0, 8) for s in range(10)])
    assert all(set(e) >= {"loss", "mse", "grad_norm", "sec_per_step"} for e in log)
    state = load_checkpoint(path)
    assert state["step"] == 10 and state["lr_scheduler"]["last_epoch"] == 10
    assert state["dataset"]["num_shapes"] == 4 and state["variant"] == "tiny"
    meta = json.loads((path.parent / "stage_config.json").read_text())
    assert meta["stage"] == "main" and meta["stage_key"] == m.stage_key("main")
    assert (path.parent / "config.yaml").is_file()


def test_ema_in_checkpoint_lags_the_weights(synth, tmp_path):
    state = load_checkpoint(train_stage(tiny_method(), "main", synth, tmp_path, steps=6, progress=False))
    diff = max(float((state["model"][k] - state["ema"][k]).abs().max()) for k in state["model"])
    assert diff > 0


def test_resume_is_exact(synth, tmp_path):
    check_resume_exact(tiny_method(), "main", synth, tmp_path, steps=8)


def test_resume_is_exact_with_dropout_and_warmup(synth, tmp_path):
    m = tiny_method(warmup_steps=2)
    m.options.dropout = 0.3
    check_resume_exact(m, "main", synth, tmp_path, steps=6)


def test_finished_stage_is_returned_untouched(synth, tmp_path):
    m = tiny_method()
    path = train_stage(m, "main", synth, tmp_path, steps=4, progress=False)
    mtime = path.stat().st_mtime_ns
    assert train_stage(m, "main", synth, tmp_path, steps=3, progress=False) == path
    assert path.stat().st_mtime_ns == mtime and load_checkpoint(path)["step"] == 4


def test_run_length_is_not_part_of_the_stage_key():
    assert tiny_method(steps=5).stage_key("main") == tiny_method(steps=500, log_every=3, device="cpu").stage_key("main")
    assert tiny_method(lr=1e-3).stage_key("main") != tiny_method().stage_key("main")


def test_result_does_not_depend_on_split_file_order(tmp_path):
    a = write_synthetic_dataset(tmp_path / "a", num_shapes=4)
    b = write_synthetic_dataset(tmp_path / "b", num_shapes=4)
    splits = json.loads((b.root / "splits.json").read_text())
    splits["train"].reverse()
    (b.root / "splits.json").write_text(json.dumps(splits))
    from pointuv.data.shape import PreparedDataset

    m = tiny_method()
    sa = load_checkpoint(train_stage(m, "main", a, tmp_path / "ra", steps=3, progress=False))
    sb = load_checkpoint(train_stage(m, "main", PreparedDataset(b.root), tmp_path / "rb", steps=3, progress=False))
    assert all(torch.equal(sa["model"][k], sb["model"][k]) for k in sa["model"])


def test_tiny_method_overfits_one_shape(synth, tmp_path):
    m = tiny_method(lr=3e-3, cosine_cycle_steps=1000, batch_size=8, log_every=50, checkpoint_every=1000)
    m.options.hidden = 64
    before, after = check_overfits(m, "main", synth, tmp_path, steps=300)
    assert after < before / 10


class _NaNMethod(TinyMethod):
    def training_loss(self, stage, model, batch, generators):
        terms = super().training_loss(stage, model, batch, generators)
        return {"loss": terms["loss"] * float("nan")}


class _BadTerms(TinyMethod):
    def training_loss(self, stage, model, batch, generators):
        return {"loss": super().training_loss(stage, model, batch, generators)["loss"].repeat(2)}


def test_non_finite_loss_names_the_step(synth, tmp_path):
    m = _NaNMethod(tiny_method().cfg)
    with pytest.raises(TrainingError, match=r"non-finite loss at step 0 \(loss=nan\)"):
        train_stage(m, "main", synth, tmp_path, steps=2, progress=False)


def test_malformed_loss_terms_are_refused(synth, tmp_path):
    with pytest.raises(TrainingError, match=r"loss term 'loss' has shape \(8,\); expected a scalar or \(4,\)"):
        train_stage(_BadTerms(tiny_method().cfg), "main", synth, tmp_path, steps=1, progress=False)


def test_unknown_stage_and_empty_split(synth, tmp_path):
    with pytest.raises(ValueError, match="method 'tiny' has no stage 'fine' \\(stages: main\\)"):
        train_stage(tiny_method(), "fine", synth, tmp_path, progress=False)
    with pytest.raises(ValueError, match="no split 'val'"):
        train_stage(tiny_method(), "main", synth, tmp_path, split="val", progress=False)


def test_global_batch_must_split_evenly(synth, tmp_path, monkeypatch):
    monkeypatch.setattr(distributed, "current", lambda: distributed.DistInfo(rank=0, world_size=3))
    with pytest.raises(ValueError, match="batch_size=4 is not divisible by the 3 processes"):
        train_stage(tiny_method(), "main", synth, tmp_path, progress=False)


def test_resuming_on_other_shapes_is_refused(synth, tmp_path):
    m = tiny_method()
    train_stage(m, "main", synth, tmp_path / "run", steps=2, progress=False)
    other = write_synthetic_dataset(tmp_path / "other", num_shapes=3, num_test=1)
    with pytest.raises(
        ValueError,
        match=r"trained on other shapes \(4 in split 'train' of .*\) than .*other split 'train' \(2 shapes\)",
    ):
        train_stage(m, "main", other, tmp_path / "run", steps=4, progress=False)
    assert (
        load_checkpoint(train_stage(m, "main", other, tmp_path / "run", steps=2, resume=False, progress=False))["step"]
        == 2
    )
