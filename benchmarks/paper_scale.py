"""Paper-scale throughput on one device: training steps, cascade sampling, evaluation.

At `configs/paper/chair.yaml` (512 x 512 atlas, K = 4096, the paper's networks) on whatever
device torch finds (`--device` overrides), measured side by side in one run:

- training: seconds per step and peak memory of each stage (coarse PVCNN2, fine U-Net with
  the rendering loss on) at the paper's batch 8; on a CPU at `--batch` (default 1), printed;
- sampling: seconds per mesh of the Point-UV cascade (coarse then fine, each `n` steps), full
  1024 + 1024 and respaced 50 + 50. Runs of two step counts give the per-step and the fixed
  cost (structures, coarse / smooth maps); on a CPU the full and respaced times are that
  per-step cost extrapolated, and say so. On CUDA side by side: float32, bf16 autocast and
  TF32 (`pointuv.precision`); a CPU samples in float32 (bf16 there is emulated: `--cpu-bf16`
  times one denoiser call). The fine denoiser with a batch of meshes per call against one mesh
  per call, and under `torch.compile` against eager (on CUDA; `--compile` on a CPU, where
  compiling takes minutes);
- evaluation: protocol images (4 views at 512) per second through `eval.api.fake_features`
  with G-buffers cached, and its ratio to the Inception forward alone on the same images.

    .venv/bin/python benchmarks/paper_scale.py                  # under 5 minutes on one CPU thread
    .venv/bin/python benchmarks/paper_scale.py --device cuda    # the same script on a GPU

Paper reference: about 30 s per mesh for the full cascade on a GPU (section 4).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import sys
import time
from pathlib import Path
from typing import Callable

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from harness.registry import get_method  # noqa: E402
from pointuv.config import load_config  # noqa: E402
from pointuv.diffusion.schedule import Schedule  # noqa: E402
from pointuv.precision import numerics  # noqa: E402
from pointuv.stages.coarse import StructureCache, coarse_training_loss  # noqa: E402
from pointuv.stages.fine import ConditionCache, fine_training_loss  # noqa: E402
from pointuv.stages.render_loss import RenderBank  # noqa: E402
from pointuv.train.distributed import resolve_device  # noqa: E402


def _sibling(name: str):
    """benchmarks/<name>.py as a module (benchmarks/eval.py would shadow the eval package)."""
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", Path(__file__).with_name(f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


MODEL = _sibling("model")  # plane_shape, PeakMemory, peak_rss_mib, Row, format_table
EVAL = _sibling("eval")  # make_meshes
Row = MODEL.Row


def _clock(device: torch.device) -> Callable[[], float]:
    """Wall clock on CUDA; on a CPU this process's CPU time, which a machine shared with other
    work does not inflate (the runs are single-threaded: `--threads 1`)."""
    return time.perf_counter if device.type == "cuda" else time.process_time


def _timed(fn: Callable[[], object], device: torch.device) -> float:
    clock = _clock(device)
    MODEL._sync(device)
    t0 = clock()
    fn()
    MODEL._sync(device)
    return clock() - t0


def _shapes(cfg, n: int):
    """n paper-size plane charts with distinct ids and style labels (the cost depends on R, K)."""
    return [
        dataclasses.replace(
            MODEL.plane_shape(cfg.data.resolution, cfg.data.num_points, f"plane/{i}"),
            style_label=i % cfg.data.style_clusters,
        )
        for i in range(n)
    ]


# --------------------------------------------------------------------------- training


def _forked_step(fn: Callable[[], None]) -> tuple[float, float]:
    """(seconds, peak MiB above its start) of one call of fn, run in a forked child
    (`benchmarks/model.peak_rss_mib`); the child hands its time back through a file."""
    import tempfile

    with tempfile.NamedTemporaryFile("r") as f:

        def timed() -> None:
            t = _timed(fn, torch.device("cpu"))
            with open(f.name, "w") as out:
                out.write(repr(t))

        peak = MODEL.peak_rss_mib(timed)
        return float(open(f.name).read()), peak


def bench_training(cfg, method, device, batch: int, repeats: int) -> list[Row]:
    """One optimiser step (forward, backward, AdamW) per stage at `batch`, and its peak memory."""
    rows = []
    shapes = _shapes(cfg, batch)
    for stage in ("coarse", "fine"):
        torch.manual_seed(0)
        model = method.build_model(stage).to(device).train()
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr)
        if stage == "coarse":
            sched, cache = Schedule.from_config(cfg.coarse.diffusion), StructureCache()
            cache.batch(model, shapes, torch.stack([torch.from_numpy(s.points) for s in shapes]).to(device))
            loss_fn = lambda g: coarse_training_loss(model, shapes, sched, cfg.coarse, g, structures=cache)  # noqa: E731
            note = f"K={cfg.data.num_points}, PVCNN2 structures built before timing"
        else:
            sched, bank, conds = (
                Schedule.from_config(cfg.fine.diffusion),
                RenderBank.from_config(cfg.fine),
                ConditionCache(),
            )
            for sh in shapes:  # built once per shape in training too
                bank.patches(sh)
                conds(sh)
            loss_fn = lambda g: fine_training_loss(model, shapes, sched, cfg.fine, g, bank, conds)  # noqa: E731
            note = (
                f"R={cfg.data.resolution}, render loss weight {cfg.fine.render_loss_weight} at "
                f"{cfg.fine.render_resolution} (patch bank built before timing)"
            )

        def step(i: int) -> None:
            loss = loss_fn([torch.Generator().manual_seed(i * batch + b) for b in range(batch)])
            opt.zero_grad(set_to_none=True)
            loss["loss"].mean().backward()
            opt.step()

        if device.type == "cuda":
            step(0)  # warm-up: allocations, optimiser state, cuDNN plans
            with MODEL.PeakMemory(device) as mem:
                t = min(_timed(lambda i=i: step(i + 1), device) for i in range(repeats))
            peak = mem.mib
        else:  # a CPU step is long: one step, timed and measured in a fork
            t, peak = _forked_step(lambda: step(0))
        MODEL._progress(f"train {stage}: {t:.3g} s/step at batch {batch}, peak +{peak:.0f} MiB")
        rows += [
            Row("train", stage, f"step, batch {batch}", t, "s", note),
            Row("train", stage, f"steps per second, batch {batch}", 1.0 / t, "1/s"),
            Row(
                "train",
                stage,
                "peak memory of a step",
                peak,
                "MiB",
                "CUDA allocator peak" if device.type == "cuda" else "RSS above the step's start (forked step)",
            ),
        ]
        model = opt = None  # free them before the next stage's
    return rows


# --------------------------------------------------------------------------- sampling


def _cascade(method, models, shapes, steps: int, device, precision: str = "fp32", tf32: bool = False) -> float:
    with torch.no_grad(), numerics(device, precision, tf32):
        return _timed(lambda: method.sample(models, shapes, list(range(len(shapes))), sample_steps=steps), device)


def bench_sampling(cfg, method, device, measured: tuple[int, int], full: bool) -> list[Row]:
    """Seconds per mesh of the cascade, full and respaced; on CUDA also in bf16 and TF32 (on a
    CPU bf16 is emulated and far slower: its cost is measured on one denoiser call instead)."""
    T, few = cfg.fine.diffusion.steps, 50
    torch.manual_seed(0)
    models = {st: method.build_model(st).to(device).eval() for st in method.stages()}
    shape = _shapes(cfg, 1)
    if device.type == "cuda":
        _cascade(method, models, shape, 1, device)  # warm-up
    rows, per_step = [], {}
    for label, precision, tf32 in MODES if device.type == "cuda" else MODES[:1]:
        a, b = measured
        ta, tb = (_cascade(method, models, shape, n, device, precision, tf32) for n in (a, b))
        step = (tb - ta) / (b - a)  # one coarse + one fine step
        fixed = max(0.0, ta - a * step)
        per_step[label] = step
        MODEL._progress(f"sample {label}: {step:.3g} s per coarse+fine step, fixed {fixed:.3g} s")
        for name, n in ((f"full {T}+{T}", T), (f"respaced {few}+{few}", few)):
            if full or n <= b:
                t, note = _cascade(method, models, shape, n, device, precision, tf32), "measured"
            else:
                t, note = fixed + n * step, f"extrapolated from {a}- and {b}-step runs"
            rows.append(
                Row("sample", label, f"cascade {name}, s/mesh", t, "s", note + (", paper ~30 s" if n == T else ""))
            )
        rows.append(Row("sample", label, "per coarse+fine step", step, "s", f"fixed cost {fixed:.3g} s per mesh"))
    for label in per_step:
        if label != "fp32":
            rows.append(Row("sample", f"{label} / fp32", "step time ratio", per_step[label] / per_step["fp32"], "x"))
    return rows


MODES = (("fp32", "fp32", False), ("bf16", "bf16", False), ("tf32", "fp32", True))  # label, bench.precision, bench.tf32


def bench_denoiser(cfg, method, device, batch: int, repeats: int, compile_: bool, cpu_bf16: bool) -> list[Row]:
    """The fine U-Net's denoiser call: a batch of meshes against one mesh per call, bf16 (and
    TF32 on CUDA) against float32, torch.compile against eager (its compilation timed apart)."""
    torch.manual_seed(0)
    net = method.build_model("fine").to(device).eval()
    r, g = cfg.data.resolution, torch.Generator().manual_seed(0)

    def per_mesh(fn, n: int, precision: str = "fp32", tf32: bool = False, warm: bool = device.type == "cuda") -> float:
        """Fastest call over `repeats` (after one untimed call when `warm`) divided by the n meshes it denoises."""
        maps = lambda c: (torch.rand(n, c, r, r, generator=g) * 2 - 1).to(device)  # noqa: E731
        args = (
            maps(3),
            torch.full((n,), 500, dtype=torch.long, device=device),
            maps(7),
            maps(3) if net.use_coarse else None,
            maps(3) if net.use_smooth else None,
        )
        with torch.no_grad(), numerics(device, precision, tf32):
            if warm:
                fn(*args)
            return min(_timed(lambda: fn(*args), device) for _ in range(repeats)) / n

    rows = []
    one, many = per_mesh(net, 1), per_mesh(net, batch)
    rows += [
        Row("denoiser", "fine", "one mesh per call, s/mesh", one, "s"),
        Row("denoiser", "fine", f"{batch} meshes per call, s/mesh", many, "s"),
        Row("denoiser", "fine", "batched / single per mesh", many / one, "x"),
    ]
    for label, precision, tf32 in MODES[1:] if device.type == "cuda" else MODES[1:2] * cpu_bf16:
        t = per_mesh(net, 1, precision, tf32)
        MODEL._progress(f"denoiser {label}: {t:.3g} s vs fp32 {one:.3g} s per call")
        rows.append(
            Row(
                "denoiser",
                "fine",
                f"{label} / fp32 per call",
                t / one,
                "x",
                "" if device.type == "cuda" else "CPU: bf16 matmuls without native support",
            )
        )
    if compile_:
        compiled = torch.compile(net)
        t0 = _clock(device)()
        c = per_mesh(compiled, 1, warm=True)  # its untimed first call compiles
        t_compile = _clock(device)() - t0 - c * (repeats + 1)
        MODEL._progress(f"torch.compile: {t_compile:.1f} s to compile, {c:.3g} vs eager {one:.3g} s per call")
        rows += [
            Row("denoiser", "fine", "torch.compile first call", t_compile, "s", "compilation"),
            Row("denoiser", "fine", "torch.compile / eager per call", c / one, "x", "< 1 = compile helps"),
        ]
    return rows


# --------------------------------------------------------------------------- evaluation


def bench_evaluation(device, meshes: int, repeats: int) -> list[Row]:
    """Protocol images per second through eval.api.fake_features (G-buffers cached) against
    the Inception forward alone on the same number of images."""
    import tempfile

    from eval.api import fake_features
    from eval.features import InceptionFeatures
    from eval.protocol import get_protocol

    protocol = get_protocol()  # 4 views at 512, the paper's
    shapes = EVAL.make_meshes(meshes, 4, 512)
    g = torch.Generator().manual_seed(0)
    new = lambda: {(s.shape_id, 0): torch.rand(3, 512, 512, generator=g) for s in shapes}  # noqa: E731
    net = InceptionFeatures(protocol, batch_size=protocol.views)
    images = torch.randint(0, 256, (protocol.views, 3, protocol.resolution, protocol.resolution), dtype=torch.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        fake_features(shapes, new(), protocol, cache_dir=tmp, progress=False)  # G-buffers, weights loaded
        whole = min(
            _timed(lambda: fake_features(shapes, new(), protocol, cache_dir=tmp, progress=False), device)
            for _ in range(repeats)
        )
    net(images)
    inception = min(_timed(lambda: [net(images) for _ in shapes], device) for _ in range(repeats))
    n = meshes * protocol.views
    return [
        Row(
            "eval",
            "fake_features",
            "images per second",
            n / whole,
            "1/s",
            f"{meshes} meshes x {protocol.views} views at {protocol.resolution}, G-buffers cached",
        ),
        Row("eval", "Inception alone", "images per second", n / inception, "1/s", "same image count, uint8 in"),
        Row("eval", "whole / Inception", "time ratio", whole / inception, "x", "1.0 = Inception is all the cost"),
    ]


# --------------------------------------------------------------------------- driver


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--config", type=Path, default=ROOT / "configs/paper/chair.yaml")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:i]")
    p.add_argument("--batch", type=int, default=None, help="training batch (default: the config's on CUDA, 1 on a CPU)")
    p.add_argument(
        "--sample-batch",
        type=int,
        default=None,
        help="meshes per denoiser call in the batching row (default bench.sample_batch_size on CUDA, 2 on a CPU)",
    )
    p.add_argument(
        "--measured-steps",
        type=int,
        nargs=2,
        default=None,
        metavar=("A", "B"),
        help="cascade step counts actually run (default 1 2 on a CPU, 10 50 on CUDA)",
    )
    p.add_argument("--full", action="store_true", default=None, help="run the 1024-step cascade (default on CUDA only)")
    p.add_argument(
        "--repeats", type=int, default=None, help="timed repeats, fastest counts (default 1 on a CPU, 3 on CUDA)"
    )
    p.add_argument("--eval-meshes", type=int, default=2)
    p.add_argument(
        "--compile",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="measure torch.compile (default on CUDA only: on a CPU compiling takes minutes)",
    )
    p.add_argument(
        "--cpu-bf16",
        action="store_true",
        help="also time a bf16 denoiser call on a CPU (without native bf16 it is emulated: tens of times slower)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    cuda = device.type == "cuda"
    cfg = load_config(args.config, [f"train.device={device}"])
    method = get_method("pointuv", cfg)
    batch = args.batch or (cfg.train.batch_size if cuda else 1)
    sample_batch = args.sample_batch or (cfg.bench.sample_batch_size if cuda else 2)
    measured = tuple(args.measured_steps or ((10, 50) if cuda else (1, 2)))
    full = cuda if args.full is None else args.full
    repeats = args.repeats or (3 if cuda else 1)
    name = torch.cuda.get_device_name(device) if cuda else f"cpu, {torch.get_num_threads()} threads"
    print(
        f"device: {name}; torch {torch.__version__}; config {args.config.name}; training batch {batch}"
        + ("" if batch == cfg.train.batch_size else f" (the paper's is {cfg.train.batch_size}; smaller on a CPU)")
        + f"; load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    t0, c0 = time.perf_counter(), time.process_time()
    rows = bench_training(cfg, method, device, batch, repeats)
    rows += bench_sampling(cfg, method, device, measured, full)
    rows += bench_denoiser(
        cfg, method, device, sample_batch, repeats, cuda if args.compile is None else args.compile, args.cpu_bf16
    )
    rows += bench_evaluation(device, args.eval_meshes, repeats)
    print(MODEL.format_table(rows))
    print(
        f"{time.perf_counter() - t0:.0f} s in all (wall), {time.process_time() - c0:.0f} s CPU time of this process; "
        + ("times are wall clock" if cuda else "times are CPU seconds of this process (1 thread)")
        + f"; load average {os.getloadavg()[0]:.1f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
