"""Data parallelism: 2 gloo processes on the CPU give the weights of 1 process on the same global batch."""

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from pointuv.data.shape import PreparedDataset
from pointuv.train import distributed
from pointuv.train.checkpoint import load_checkpoint
from pointuv.train.loop import train_stage
from tests.method_checks import tiny_method, write_synthetic_dataset

STEPS = 6


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, data_root: str, out_dir: str) -> None:
    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    info = distributed.init_distributed()
    assert info.world_size == world and info.rank == rank
    try:
        train_stage(
            tiny_method(batch_size=4, device="cpu"),
            "main",
            PreparedDataset(data_root),
            out_dir,
            steps=STEPS,
            progress=False,
        )
    finally:
        distributed.shutdown()


def test_two_processes_equal_one(tmp_path):
    data = write_synthetic_dataset(tmp_path / "data", num_shapes=5, num_test=1)
    single = load_checkpoint(
        train_stage(tiny_method(batch_size=4), "main", data, tmp_path / "one", steps=STEPS, progress=False)
    )

    mp.spawn(_worker, args=(2, _free_port(), str(data.root), str(tmp_path / "two")), nprocs=2, join=True)
    m = tiny_method()
    double = load_checkpoint(tmp_path / "two" / m.stage_key("main") / "checkpoint.pt")
    assert double["world_size"] == 2 and double["step"] == single["step"] == STEPS
    for k in single["model"]:
        torch.testing.assert_close(double["model"][k], single["model"][k], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(double["ema"][k], single["ema"][k], rtol=1e-5, atol=1e-6)
    # the logged loss is the mean over the global batch on both
    from pointuv.train.loop import read_log

    l1 = read_log(tmp_path / "one" / m.stage_key("main"))
    l2 = read_log(tmp_path / "two" / m.stage_key("main"))
    assert [e["loss"] for e in l1] == pytest.approx([e["loss"] for e in l2], rel=1e-5)


def test_single_process_helpers_are_no_ops():
    info = distributed.current()
    assert (info.rank, info.world_size, info.is_main, info.distributed) == (0, 1, True, False)
    net = torch.nn.Linear(1, 1)
    assert distributed.wrap_ddp(net, torch.device("cpu")) is net and distributed.unwrap(net) is net
    x = torch.tensor([1.0, 2.0])
    assert distributed.all_reduce_mean(x) is x
    assert distributed.resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            distributed.resolve_device("cuda")
