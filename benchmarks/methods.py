"""Method benchmarks: training-step time per stage and sampling seconds per shape, every method.

Every registered method (Point-UV, its ablation variants, the baselines) is trained through the
real training loop (`pointuv.train.loop.train_stage`: AdamW, EMA, clipping, checkpoints) for a
few steps on prepared toy shapes at the chosen config, and its textures are sampled with the
config's sampling steps. One table, with each number's ratio to the Point-UV row beside it.

    .venv/bin/python benchmarks/methods.py                          # toy config, every method, CPU
    .venv/bin/python benchmarks/methods.py --methods pvd-tex texture-fields --device cuda
    .venv/bin/python benchmarks/methods.py --data runs/toy/data      # an existing prepared dataset

Step time is the fastest of the loop's own per-step timings after `--warmup` steps (the first
steps build per-shape caches: PVCNN2 point structures, rendering-loss G-buffers, condition
maps); sampling time is the fastest of `--repeats` calls on `--sample-shapes` test shapes,
divided by their number. The minimum is the estimate least disturbed by other load on a
shared machine; the median step time is in the note.
Without `--data`, a small toy set is generated and prepared at the config's data settings.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harness.registry import get_method, method_names  # noqa: E402
from pointuv.config import Config, load_config  # noqa: E402
from pointuv.data.shape import PreparedDataset  # noqa: E402
from pointuv.methods.base import apply_overrides  # noqa: E402
from pointuv.train.checkpoint import load_models  # noqa: E402
from pointuv.train.loop import read_log, train_stage  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = "pointuv"


@dataclass
class Row:
    method: str
    stage: str  # a stage name, or "sample" for the sampling row
    params: int | None  # trainable parameters of the stage
    seconds: float  # per training step, or per sampled shape
    note: str = ""


def prepared_toyset(cfg: Config, out: Path, per_category: int) -> PreparedDataset:
    """A small toy set generated and prepared with `cfg`'s data settings."""
    from pointuv.data.prepare import prepare
    from pointuv.data.toyset import generate_toyset

    cfg = apply_overrides(
        cfg, {"toyset.shapes_per_category": per_category, "category": "all", "data.test_fraction": 0.5}
    )
    generate_toyset(cfg.toyset, out / "src", progress=False)
    summary = prepare(cfg, "meshes", out / "src", out / "prepared", category="all", progress=False)
    if summary.failed:
        raise RuntimeError(f"toy preparation failed: {summary.failed}")
    return PreparedDataset(out / "prepared")


def bench_method(name: str, cfg: Config, data: PreparedDataset, run: Path, args) -> list[Row]:
    method = get_method(name, cfg)
    rows = []
    for stage in method.stages():
        steps = args.warmup + args.steps
        start = time.perf_counter()
        path = train_stage(method, stage, data, run, steps=steps, resume=False, progress=False)
        wall = time.perf_counter() - start
        log = read_log(path.parent)
        timed = [e["sec_per_step"] for e in log if e["step"] > args.warmup]
        state = torch.load(path, map_location="cpu", weights_only=True)
        first = log[0]["sec_per_step"] if log else float("nan")
        rows.append(
            Row(
                name,
                stage,
                int(state["num_parameters"]),
                min(timed),
                f"median {statistics.median(timed):.3f} s, first step {first:.2f} s; {steps} steps in {wall:.1f} s",
            )
        )
        _progress(f"{name}:{stage}: {rows[-1].seconds:.3f} s/step")
    models = load_models(method, run, device=cfg.train.device if cfg.train.device != "auto" else "cpu")
    shapes = data.shapes("test")[: args.sample_shapes]
    seeds = list(range(len(shapes)))
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        textures = method.sample(models, shapes, seeds)
        times.append((time.perf_counter() - start) / len(shapes))
        assert all(torch.isfinite(t).all() and 0 <= t.min() and t.max() <= 1 for t in textures)
    per_shape = min(times)
    rows.append(
        Row(
            name,
            "sample",
            None,
            per_shape,
            f"{len(shapes)} shapes at R = {shapes[0].resolution}, {_steps(method)}; "
            f"{args.repeats} calls, slowest {max(times):.3f} s/shape",
        )
    )
    _progress(f"{name}: {per_shape:.3f} s/shape sampling")
    return rows


def _steps(method) -> str:
    """The sampling-step count the method uses at this config, for the table."""
    opt = getattr(method, "options", None)
    if hasattr(opt, "diffusion"):
        return f"{opt.diffusion.sample_steps} steps"
    stages = method.stages()
    if stages == ["field"]:
        return "one field evaluation"
    counts = [str(getattr(method.cfg, s).diffusion.sample_steps) for s in stages if hasattr(method.cfg, s)]
    if "coarse" in stages and "fine" not in stages:
        return f"{counts[0]} coarse steps"
    return " + ".join(counts) + " steps"


def format_table(rows: list[Row]) -> str:
    """Training rows relative to one step of every Point-UV stage, sampling rows to Point-UV's."""
    ref_train = sum(r.seconds for r in rows if r.method == REFERENCE and r.stage != "sample") or float("nan")
    ref_sample = next((r.seconds for r in rows if r.method == REFERENCE and r.stage == "sample"), float("nan"))
    header = f"{'method':<22} {'stage':<7} {'params':>8} {'seconds':>9} {'unit':<8} {'x ' + REFERENCE:>9}  note"
    lines = [header, "-" * len(header)]
    for r in rows:
        sample = r.stage == "sample"
        ratio = r.seconds / (ref_sample if sample else ref_train)
        params = f"{r.params / 1e6:.2f}M" if r.params is not None else ""
        lines.append(
            f"{r.method:<22} {r.stage:<7} {params:>8} {r.seconds:>9.3f} "
            f"{'s/shape' if sample else 's/step':<8} {ratio:>9.2f}  {r.note}"
        )
    lines.append(
        f"(x {REFERENCE}: training rows relative to one step of each {REFERENCE} stage together, "
        "sampling rows to its sampling)"
    )
    return "\n".join(lines)


def _progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--config", default=str(ROOT / "configs/toy.yaml"))
    p.add_argument("--methods", nargs="+", default=None, help="registry names (default: every registered method)")
    p.add_argument("--data", default=None, help="prepared dataset root (default: generate a small toy set)")
    p.add_argument("--per-category", type=int, default=2, help="toy shapes per category when generating")
    p.add_argument("--steps", type=int, default=5, help="timed training steps per stage")
    p.add_argument("--warmup", type=int, default=2, help="untimed first steps (cache building)")
    p.add_argument("--sample-shapes", type=int, default=2, help="test shapes sampled")
    p.add_argument("--repeats", type=int, default=2, help="timed sampling calls (the fastest is reported)")
    p.add_argument("--device", default="cpu", help="train.device: cpu | cuda | auto")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = args.methods or method_names()
    unknown = [n for n in names if n not in method_names()]
    if unknown:
        p.error(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(method_names())}")
    cfg = apply_overrides(
        load_config(args.config),
        {"train.device": args.device, "train.log_every": 1, "train.checkpoint_every": 10**9, "train.loader_workers": 0},
    )
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = PreparedDataset(args.data) if args.data else prepared_toyset(cfg, tmp / "data", args.per_category)
        for name in names:
            rows += bench_method(name, cfg, data, tmp / "run", args)
    device = (
        torch.cuda.get_device_name()
        if args.device.startswith("cuda") and torch.cuda.is_available()
        else f"cpu ({args.threads} threads)"
    )
    print(
        f"config: {args.config}; device: {device}; torch {torch.__version__}; batch {cfg.train.batch_size}; "
        f"R = {cfg.data.resolution}; fastest of {args.steps} steps after {args.warmup} warm-up steps, "
        f"of {args.repeats} sampling calls"
    )
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
