"""Model benchmarks: per-stage training-step time and peak memory, sampling time per shape.

Each stage contributes one function `bench_<stage>(args) -> list[Row]`, registered in
`STAGES`; `main` runs the requested stages and prints one table with measured numbers and the
ratios between them (paper / toy config, full / respaced sampling).

    .venv/bin/python benchmarks/model.py                 # coarse and fine, CPU, batch 1
    .venv/bin/python benchmarks/model.py --stages fine --device cuda
    .venv/bin/python benchmarks/model.py --stages coarse fine train --configs toy --no-sampling \
        --clock cpu --against HEAD~3                     # before / after in one run, with ratios

`--stages train` runs every training stage of `pointuv bench` through the real training loop
at the toy config (batch 4, one thread, as a bench worker does) on a small generated toy set.
`--against REF` extracts the tracked files of git REF into a temporary folder (`git archive`)
and measures both implementations in subprocesses, alternating rounds (the fastest of each is
kept, so load from other processes hits both alike); each tree reads its own configs.
On a shared machine `--clock cpu` measures the process's CPU seconds instead of wall time.

Paper-config sampling with all 1024 steps is far too slow on a CPU: unless --full-paper is
given, its time is the measured per-step time x 1024 and the row says "extrapolated".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import struct
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

# The implementation measured: this checkout, or the tree `--against` materialised from git
# (the parent process passes it to the child that measures it).
TREE = Path(os.environ.get("POINTUV_BENCH_TREE") or Path(__file__).resolve().parents[1]).resolve()
sys.path.insert(0, str(TREE))

from pointuv.config import CoarseConfig, FineConfig, load_config  # noqa: E402
from pointuv.data.shape import PreparedShape  # noqa: E402
from pointuv.diffusion.schedule import Schedule  # noqa: E402
from pointuv.models.coarse import CoarseNet, coarse_variance  # noqa: E402
from pointuv.models.unet import build_fine_unet, count_parameters  # noqa: E402
from pointuv.render.camera import Camera  # noqa: E402
from pointuv.stages.coarse import StructureCache, coarse_training_loss, sample_coarse  # noqa: E402
from pointuv.stages.fine import ConditionCache, fine_training_loss, sample_fine, training_conditions  # noqa: E402
from pointuv.stages.render_loss import RenderBank  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/against.py beside this script, whatever TREE is
from against import Row, compare_table, materialise, measure_tree, strip_options  # noqa: E402

ROOT = TREE  # configs are read from the measured tree: each measures its own toy / paper config

try:  # the training loop's optimiser where the tree has one (fused AdamW)
    from pointuv.train.loop import make_optimizer as _make_optimizer  # noqa: E402
except ImportError:  # older trees built torch.optim.AdamW(params, lr, betas, weight_decay) inline
    _make_optimizer = None


def make_optimizer(model: torch.nn.Module) -> torch.optim.Optimizer:
    """The optimiser `pointuv.train.loop` of the measured tree builds, at lr 2e-4."""
    if _make_optimizer is None:
        return torch.optim.AdamW(model.parameters(), lr=2e-4, betas=(0.9, 0.999), weight_decay=0.0)
    return _make_optimizer(model, 2e-4, (0.9, 0.999), 0.0)


_CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = time.perf_counter  # set by --clock


# --------------------------------------------------------------------------- helpers


class PeakMemory:
    """Peak memory a block adds: CUDA allocator peak on a GPU, else the process RSS high-water
    mark (ru_maxrss) rise, which counts only what exceeds every earlier peak of the process."""

    def __init__(self, device: torch.device):
        self.device = device

    def __enter__(self) -> "PeakMemory":
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self.base = torch.cuda.memory_allocated(self.device)
        else:
            self.base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return self

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.mib = (torch.cuda.max_memory_allocated(self.device) - self.base) / 2**20
        else:
            self.mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - self.base) / 2**20


def _current_rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def peak_rss_mib(fn: Callable[[], None]) -> float:
    """Peak resident memory (MiB) that fn() adds above the RSS at its start, on the CPU.

    fn runs in a forked child: Linux starts a child's high-water mark (ru_maxrss) at its RSS
    at fork, so earlier peaks of this process do not hide fn's. The parent is unchanged.
    """
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        os.close(r)
        base, mib = _current_rss(), float("nan")
        try:
            fn()
            mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base) / 2**20
        finally:
            os.write(w, struct.pack("d", mib))
            os._exit(0)
    os.close(w)
    data = os.read(r, 8)
    os.waitpid(pid, 0)
    os.close(r)
    return struct.unpack("d", data)[0]


def _progress(message: str) -> None:
    """A measurement as soon as it is taken (stderr), so a long run shows where it is."""
    print(message, file=sys.stderr, flush=True)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_training_steps(
    loss_of: Callable[[int], dict[str, torch.Tensor]], opt: torch.optim.Optimizer, repeats: int, device: torch.device
) -> tuple[Callable[[int], None], float, PeakMemory]:
    """One optimiser step (`loss_of(i)["loss"]` averaged, backward, step) timed: a warm-up step
    (allocations, optimiser state), then the mean seconds of `repeats` steps and their peak memory.

    Returns:
        (the step, for further use; seconds per step; the `PeakMemory` of the timed steps).
    """

    def step(i: int) -> None:
        loss = loss_of(i)
        opt.zero_grad(set_to_none=True)
        loss["loss"].mean().backward()
        opt.step()

    step(0)
    _sync(device)
    with PeakMemory(device) as mem:
        t0 = clock()
        for i in range(repeats):
            step(i + 1)
        _sync(device)
        seconds = (clock() - t0) / repeats
    return step, seconds, mem


def plane_shape(resolution: int, num_points: int, shape_id: str = "bench-plane") -> PreparedShape:
    """A square chart on a plane with a striped texture: the fine stage's cost depends on R only."""
    r = resolution
    i, j = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    u, v = (j + 0.5) / r, 1.0 - (i + 0.5) / r
    mask = (u > 0.05) & (u < 0.95) & (v > 0.05) & (v < 0.95)
    coord = (np.stack([u - 0.5, v - 0.5, np.zeros_like(u)], -1) * mask[..., None]).astype(np.float32)
    normal = np.zeros((r, r, 3), np.float32)
    normal[..., 2] = mask
    texture = np.stack([0.1 + 0.8 * (np.sin(u * 60) > 0), 0.2 + 0.6 * v, np.full_like(u, 0.4)], -1).astype(np.float32)
    sel = np.sort(np.random.default_rng(0).choice(np.flatnonzero(mask.ravel()), num_points, replace=False))
    corners = np.array([[-0.45, -0.45, 0], [0.45, -0.45, 0], [0.45, 0.45, 0], [-0.45, 0.45, 0]], np.float32)
    return PreparedShape(
        shape_id=shape_id,
        coord=coord,
        normal=normal,
        mask=mask,
        texture=texture,
        points=coord.reshape(-1, 3)[sel],
        point_normals=normal.reshape(-1, 3)[sel],
        point_colors=texture.reshape(-1, 3)[sel],
        point_texels=np.stack([sel // r, sel % r], -1).astype(np.int64),
        vertices=corners,
        faces=np.array([[0, 1, 2], [0, 2, 3]], np.int64),
        uv=(corners[:, :2] + 0.5).astype(np.float32),
    )


def _sphere_gbuffer_seconds(resolution: int) -> tuple[float, int]:
    """Seconds to ray-cast one protocol view of a 20k-face sphere with a spherical atlas."""
    import trimesh

    from pointuv.render.gbuffer import compute_gbuffer

    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.45)
    v = mesh.vertices
    uv = np.stack([np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi) + 0.5, v[:, 1] / 0.9 + 0.5], 1)
    start = clock()
    compute_gbuffer(v, mesh.faces, uv, [Camera(30.0, 15.0)], resolution)
    return clock() - start, len(mesh.faces)


# --------------------------------------------------------------------------- fine stage


def _fine_configs() -> dict[str, tuple[FineConfig, int, int]]:
    """name -> (fine config, atlas resolution, K points) of the toy and paper configs."""
    toy = load_config(ROOT / "configs/toy.yaml")
    paper = load_config(ROOT / "configs/paper/base.yaml")
    return {
        "toy": (toy.fine, toy.data.resolution, toy.data.num_points),
        "paper": (paper.fine, paper.data.resolution, paper.data.num_points),
    }


def bench_fine(args) -> list[Row]:
    """Fine stage: one training step (batch 1, forward + backward, rendering loss from a built
    bank), sampling seconds per shape for full vs respaced schedules, the bank build cost."""
    device = torch.device(args.device)
    rows: list[Row] = []
    step_s: dict[str, float] = {}
    for name, (cfg, res, k) in _fine_configs().items():
        if name not in args.configs:
            continue
        torch.manual_seed(0)
        model = build_fine_unet(cfg).to(device)
        shape = plane_shape(res, k)
        sched = Schedule.from_config(cfg.diffusion)
        bank = RenderBank.from_config(cfg)
        t0 = clock()
        bank.patches(shape)
        bank_s = clock() - t0
        conditions = ConditionCache()
        t0 = clock()
        conditions(shape)
        cond_s = clock() - t0
        opt = make_optimizer(model)
        step, step_s[name], mem = timed_training_steps(
            lambda i: fine_training_loss(
                model, [shape], sched, cfg, [torch.Generator().manual_seed(i)], bank, conditions
            ),
            opt,
            args.repeats,
            device,
        )
        peak_mib = mem.mib if device.type == "cuda" else peak_rss_mib(lambda: step(args.repeats + 1))
        _progress(f"fine {name}: train step {step_s[name]:.3g} s, peak +{peak_mib:.0f} MiB")
        params = count_parameters(model) / 1e6
        rows += [
            Row("fine", name, "parameters", params, "M", f"R={res}, input {model.unet.input_conv.in_channels} ch"),
            Row("fine", name, "train step (B=1)", step_s[name], "s", f"fwd+bwd+AdamW, mean of {args.repeats}"),
            Row(
                "fine",
                name,
                "train step peak memory",
                peak_mib,
                "MiB",
                "CUDA allocator peak" if device.type == "cuda" else "RSS above the step's start (forked step)",
            ),
            Row("fine", name, "coarse+smooth maps (once per shape)", cond_s, "s", f"K={k}"),
            Row(
                "fine",
                name,
                "render bank build (once per shape)",
                bank_s,
                "s",
                f"{cfg.render_bank_views} views x {cfg.render_bank_crops} crops at {cfg.render_resolution}, "
                "2-face plane",
            ),
        ]

        if args.no_sampling:
            model = opt = bank = None  # free them before the next config's
            continue
        model.eval()
        few = min(args.sample_steps, cfg.diffusion.steps)
        coarse, smooth = training_conditions(shape)
        timings = {}
        for label, n in (("respaced", few), ("full", cfg.diffusion.steps)):
            if label == "full" and name == "paper" and not args.full_paper and device.type == "cpu":
                timings[label] = timings["respaced"] / few * n
                rows.append(
                    Row("fine", name, f"sample {n} steps", timings[label], "s/shape", f"extrapolated from {few} steps")
                )
                continue
            t0 = clock()
            sample_fine(model, [shape], [coarse], [smooth], [0], cfg, sample_steps=n)
            _sync(device)
            timings[label] = clock() - t0
            _progress(f"fine {name}: sample {n} steps {timings[label]:.3g} s")
            rows.append(Row("fine", name, f"sample {n} steps", timings[label], "s/shape", "ancestral, B=1"))
        if not (name == "paper" and not args.full_paper and device.type == "cpu"):
            rows.append(
                Row(
                    "fine",
                    name,
                    "full / respaced sampling",
                    timings["full"] / timings["respaced"],
                    "x",
                    f"{cfg.diffusion.steps} vs {few} steps",
                )
            )
        model = opt = bank = None  # free them before the next config's
    if len(step_s) == 2:
        rows.append(Row("fine", "paper / toy", "train step ratio", step_s["paper"] / step_s["toy"], "x"))
    if "paper" not in args.configs:
        return rows
    sphere_s, faces = _sphere_gbuffer_seconds(load_config(ROOT / "configs/paper/base.yaml").fine.render_resolution)
    rows.append(
        Row(
            "fine",
            "paper",
            "G-buffer cast, one 1024 view",
            sphere_s,
            "s",
            f"{faces}-face sphere, ray cast; x {FineConfig().render_bank_views} views per shape per bank",
        )
    )
    return rows


# --------------------------------------------------------------------------- coarse stage


def _coarse_configs() -> dict[str, tuple[CoarseConfig, int, int, int]]:
    """name -> (coarse config, atlas resolution, K points, number of styles) of the toy and paper configs."""
    out = {}
    for name, path in (("toy", "configs/toy.yaml"), ("paper", "configs/paper/base.yaml")):
        cfg = load_config(ROOT / path)
        out[name] = (cfg.coarse, cfg.data.resolution, cfg.data.num_points, cfg.data.style_clusters)
    return out


def bench_coarse(args) -> list[Row]:
    """Coarse stage: one training step (batch 1, forward + backward + AdamW, hybrid loss, cached
    PVCNN2 structure), the structure build, sampling seconds per shape for full vs respaced."""
    device = torch.device(args.device)
    rows: list[Row] = []
    step_s: dict[str, float] = {}
    for name, (cfg, res, k, styles) in _coarse_configs().items():
        if name not in args.configs:
            continue
        torch.manual_seed(0)
        model = CoarseNet(cfg, styles).to(device)
        shape = dataclasses.replace(plane_shape(res, k, shape_id=f"bench-plane-{name}"), style_label=0)
        sched = Schedule.from_config(cfg.diffusion)
        cache = StructureCache()
        t0 = clock()
        cache.batch(model, [shape], torch.from_numpy(shape.points[None]).to(device))
        _sync(device)
        structure_s = clock() - t0
        opt = make_optimizer(model)
        _, step_s[name], mem = timed_training_steps(
            lambda i: coarse_training_loss(
                model, [shape], sched, cfg, [torch.Generator().manual_seed(i)], structures=cache
            ),
            opt,
            args.repeats,
            device,
        )
        rows += [
            Row(
                "coarse",
                name,
                "parameters",
                count_parameters(model) / 1e6,
                "M",
                f"width x{cfg.width_multiplier}, voxels x{cfg.voxel_resolution_multiplier}, K={k}, R={res}",
            ),
            Row(
                "coarse",
                name,
                "train step (B=1)",
                step_s[name],
                "s",
                f"fwd+bwd+AdamW, variance {coarse_variance(cfg)}, mean of {args.repeats}",
            ),
            Row("coarse", name, "train step peak memory", mem.mib, "MiB", "above the pre-step peak"),
            Row(
                "coarse",
                name,
                "PVCNN2 structure (once per shape)",
                structure_s,
                "s",
                "FPS, ball queries, voxel and 3-NN weights",
            ),
        ]

        if args.no_sampling:
            model = opt = None  # free them before the next config's
            continue
        model.eval()
        few = min(args.sample_steps, cfg.diffusion.steps)
        timings = {}
        for label, n in (("respaced", few), ("full", cfg.diffusion.steps)):
            if label == "full" and name == "paper" and not args.full_paper and device.type == "cpu":
                timings[label] = timings["respaced"] / few * n
                rows.append(
                    Row(
                        "coarse", name, f"sample {n} steps", timings[label], "s/shape", f"extrapolated from {few} steps"
                    )
                )
                continue
            t0 = clock()
            sample_coarse(model, [shape], [0], cfg, sample_steps=n, structures=cache)
            _sync(device)
            timings[label] = clock() - t0
            rows.append(
                Row("coarse", name, f"sample {n} steps", timings[label], "s/shape", f"{cfg.diffusion.sampler}, B=1")
            )
        rows.append(
            Row(
                "coarse",
                name,
                "full / respaced sampling",
                timings["full"] / timings["respaced"],
                "x",
                f"{cfg.diffusion.steps} vs {few} steps",
            )
        )
        model = opt = None  # free them before the next config's
    if len(step_s) == 2:
        rows.append(Row("coarse", "paper / toy", "train step ratio", step_s["paper"] / step_s["toy"], "x"))
    return rows


# --------------------------------------------------------------------------- whole training stages


def bench_train(args) -> list[Row]:
    """Every training stage `pointuv bench` runs at the toy config (its batch size, one thread
    as in a bench worker), through the real loop on a small prepared toy set: seconds per
    optimiser step after `--train-warmup` steps, data loading, logging and EMA included."""
    from harness.registry import get_method, load_run_config
    from pointuv.data.prepare import prepare
    from pointuv.data.shape import PreparedDataset
    from pointuv.data.toyset import generate_toyset
    from pointuv.train.loop import train_stage

    cfg = load_run_config(
        ROOT / "configs/toy.yaml",
        [f"toyset.shapes_per_category={args.train_shapes}", "data.workers=1", "data.test_fraction=0.25"],
    )
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="pointuv-bench-train-") as tmp:
        generate_toyset(cfg.toyset, Path(tmp) / "meshes", progress=False)
        summary = prepare(cfg, "meshes", Path(tmp) / "meshes", Path(tmp) / "data", category="all")
        if not summary.ok:
            raise RuntimeError(f"bench_train: preparing the toy set failed:\n{summary.format()}")
        dataset = PreparedDataset(Path(tmp) / "data")
        done: set[str] = set()
        for name in cfg.bench.methods:
            method = get_method(name, cfg)
            for stage in method.stages():
                key = method.stage_key(stage)
                if key in done:
                    continue
                done.add(key)
                out = Path(tmp) / "run"
                train_stage(method, stage, dataset, out, steps=args.train_warmup, progress=False)
                t0 = clock()
                train_stage(method, stage, dataset, out, steps=args.train_warmup + args.train_steps, progress=False)
                step = (clock() - t0) / args.train_steps
                _progress(f"train {name}:{stage}: {step:.3g} s/step")
                rows.append(
                    Row(
                        "train",
                        f"{name}:{stage}",
                        f"train step (B={cfg.train.batch_size})",
                        step,
                        "s",
                        f"train_stage, mean of {args.train_steps} after {args.train_warmup} (resumed)",
                    )
                )
    rows.append(
        Row(
            "train",
            "toy",
            "all stages, one step each",
            sum(r.value for r in rows),
            "s",
            "x train.steps = the bench's training CPU time",
        )
    )
    return rows


# --------------------------------------------------------------------------- driver

STAGES: dict[str, Callable[[argparse.Namespace], list[Row]]] = {
    "coarse": bench_coarse,
    "fine": bench_fine,
    "train": bench_train,
}


def format_table(rows: list[Row]) -> str:
    head = ("stage", "config", "measure", "value", "unit", "note")
    body = [(r.stage, r.config, r.measure, f"{r.value:.4g}", r.unit, r.note) for r in rows]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head))]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([line(head), line(["-" * w for w in widths]), *map(line, body)])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "--stages",
        nargs="+",
        default=["coarse", "fine"],
        choices=list(STAGES),
        help="train: every bench training stage at the toy config through the training loop",
    )
    p.add_argument("--train-shapes", type=int, default=4, help="train stage: toy shapes per category")
    p.add_argument("--train-warmup", type=int, default=2, help="train stage: steps before timing")
    p.add_argument("--train-steps", type=int, default=6, help="train stage: timed steps")
    p.add_argument("--configs", nargs="+", default=["toy", "paper"], choices=["toy", "paper"])
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (more than the free cores oversubscribes badly)"
    )
    p.add_argument("--repeats", type=int, default=2, help="timed training steps per config")
    p.add_argument("--sample-steps", type=int, default=10, help="steps of the respaced sampling run")
    p.add_argument("--full-paper", action="store_true", help="really run 1024-step sampling at the paper config")
    p.add_argument(
        "--no-sampling", action="store_true", help="training steps and per-shape set-up only (no sampling runs)"
    )
    p.add_argument(
        "--against",
        metavar="GIT_REF",
        default=None,
        help="also measure the implementation at this git ref (extracted to a temp folder, run in a "
        "subprocess, rounds alternating with the current tree) and print both with their ratio",
    )
    p.add_argument(
        "--rounds", type=int, default=2, help="with --against: alternating rounds per tree; the fastest is kept"
    )
    p.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")
    p.add_argument(
        "--clock",
        choices=list(_CLOCKS),
        default="wall",
        help="wall: elapsed seconds; cpu: this process's CPU seconds (with --threads 1 the compute "
        "alone, little disturbed by other load on a shared machine)",
    )
    args = p.parse_args(argv)
    global clock
    clock = _CLOCKS[args.clock]
    device_name = (
        torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else f"cpu, {args.threads} threads"
    )
    if args.against is not None:
        child = [a for a in (argv if argv is not None else sys.argv[1:])]
        child = strip_options(child, {"--against": 1, "--rounds": 1, "--json": 1})
        with tempfile.TemporaryDirectory(prefix="pointuv-bench-tree-") as tmp:
            commit = materialise(Path(__file__).resolve().parents[1], args.against, Path(tmp))
            here = Path(__file__).resolve().parents[1]
            previous, current = [], []
            for _ in range(max(1, args.rounds)):  # alternate, so load on a shared machine hits both alike
                previous.append(measure_tree(Path(__file__).resolve(), Path(tmp), child))
                current.append(measure_tree(Path(__file__).resolve(), here, child))
        print(
            f"device: {device_name}; torch {torch.__version__}; {args.clock} clock; {args.against} = {commit[:12]} vs "
            f"the working tree {here}; fastest of {max(1, args.rounds)} alternating rounds each"
        )
        print(compare_table(previous, current, args.against))
        return 0
    torch.set_num_threads(args.threads)
    rows = [row for stage in args.stages for row in STAGES[stage](args)]
    if args.json is not None:
        args.json.write_text(json.dumps([dataclasses.asdict(r) for r in rows]))
    print(f"device: {device_name}; torch {torch.__version__}; {args.clock} clock; implementation {TREE}")
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
