"""The sample-set plan of a bench run: which textures are made, with which sampling knobs.

A sample set is one method at one setting of its sampling knobs: `pointuv`, `pvd-tex`, ...,
and the t_c sweep's `pointuv@t_c=0.2` (the point equal to the configured t_c is the `pointuv`
set itself); the reference rows (`eval.calibration`: oracle, retrieval, mean colour, noise)
are sample sets too, made without a network. Methods in `bench.lpips_methods` get
`eval.lpips_samples` textures per shape;
FID / KID use the first `bench.samples_per_shape`. The config is resolved (`harness.registry.resolve_bench`:
both lists set). `check_config` refuses a plan that cannot
finish before any of it runs. `sampling_config` is what a set's textures depend on beyond its
checkpoints and knobs (the samplers' semantics and step counts).

Given checkpoints (`pointuv bench --checkpoint [METHOD:]STAGE=PATH`, `given_checkpoints`):
a stage with one is not trained. `STAGE=PATH` applies to every bench method whose STAGE has the
checkpoint's stage key (the stage config it was trained or imported under) and is an error when
none has; `METHOD:STAGE=PATH` is checked against that method's stage and config and refused
with the differences. Either way the checkpoint stands for its stage key, so variants that
share the stage (equal `Method.stage_key`) share it, as they share a trained stage.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from eval.calibration import REFERENCE_ROWS
from eval.features import resolve_inception_weights
from eval.lpips_weights import LPIPSWeightsError, network_weights_path
from harness.registry import METHODS
from harness.runner import BenchError
from pointuv.config import Config
from pointuv.errors import MissingInputError
from pointuv.io import sha1_file
from pointuv.stages.sampling import coarse_sampling, fine_sampling
from pointuv.train.checkpoint import CHECKPOINT_FILE, CheckpointError, check_stage, load_checkpoint

SAMPLE_RULE = "pointuv.seeds.texture_seed(cfg.seed, shape id, sample index)"


@dataclass(frozen=True)
class SampleSet:
    """One method at one knob setting; `samples` textures per test shape."""

    name: str
    method: str
    knobs: tuple[tuple[str, Any], ...]
    samples: int

    @property
    def knob_dict(self) -> dict[str, Any]:
        return dict(self.knobs)


def effective_knobs(method, knobs: dict[str, Any]) -> dict[str, Any]:
    """The knobs a set samples with, the method's defaults made explicit (`Method.sampling_knobs`).

    Raises:
        pointuv.methods.base.UnknownKnobError: a knob the method does not declare.
    """
    return method.sampling_knobs(knobs, with_defaults=True)


def plan_sample_sets(cfg: Config, get_method: Callable[[str], Any]) -> tuple[list[SampleSet], list[tuple[float, str]]]:
    """Sample sets of a bench run and the t_c sweep as [(t_c, set name)]."""
    b = cfg.bench
    lpips_n = cfg.eval.lpips_samples
    sets: dict[str, SampleSet] = {}
    for name in b.methods:
        n = max(b.samples_per_shape, lpips_n if name in b.lpips_methods else 0)
        sets[name] = SampleSet(name, name, (), n)
    sweep: list[tuple[float, str]] = []
    if b.sweep_method and cfg.eval.t_c_sweep:
        if b.sweep_method not in sets:
            raise BenchError(f"bench.sweep_method {b.sweep_method!r} is not in bench.methods ({', '.join(b.methods)})")
        m = get_method(b.sweep_method)
        if "t_c" not in m.SAMPLING_KNOBS:
            raise BenchError(f"bench.sweep_method {b.sweep_method!r} has no t_c sampling knob")
        default = effective_knobs(m, {})["t_c"]
        for t in sorted({round(float(t), 6) for t in cfg.eval.t_c_sweep}):
            if abs(t - default) < 1e-9:
                sweep.append((t, b.sweep_method))
                continue
            name = f"{b.sweep_method}@t_c={t:g}"
            sets[name] = SampleSet(name, b.sweep_method, (("t_c", t),), b.samples_per_shape)
            sweep.append((t, name))
    return list(sets.values()), sweep


def calibration_sets(cfg: Config) -> list[SampleSet]:
    """The reference rows' sample sets (`eval.calibration.REFERENCE_ROWS`): as many textures per
    test shape as a method gets (LPIPS samples too when the run measures LPIPS), so each row is
    measured at the methods' N and views."""
    b = cfg.bench
    n = max(b.samples_per_shape, cfg.eval.lpips_samples if b.lpips_methods else 0)
    return [SampleSet(row, row, (), n) for row in REFERENCE_ROWS]


def check_config(cfg: Config, protocol) -> None:
    """Refuse a run that cannot finish, before hours of training: unknown methods, missing
    Inception or LPIPS weights, unpaired cameras with LPIPS.

    Raises:
        BenchError: naming the setting and the fix.
        eval.features.WeightsError: Inception weights missing or with the wrong checksum.
    """
    unknown = [m for m in cfg.bench.methods if m not in METHODS]
    if unknown:
        raise BenchError(f"bench.methods: unknown method(s) {', '.join(unknown)}; known: {', '.join(METHODS)}")
    if not cfg.bench.methods:
        raise BenchError("bench.methods is empty: nothing to benchmark")
    resolve_inception_weights(cfg.eval.inception_weights or None, protocol.weights_sha1)
    if cfg.bench.lpips_methods:
        try:
            network_weights_path(protocol.lpips_trunk, cfg.eval.lpips_weights or None)
        except LPIPSWeightsError as e:
            raise BenchError(str(e)) from None  # names the file, how to provide it, the alternatives
    if not protocol.paired_cameras and cfg.bench.samples_per_shape > 1 and cfg.bench.lpips_methods:
        if cfg.eval.paired_cameras is None:  # the named protocol's own choice, not a setting
            raise BenchError(
                f"protocol {protocol.name} draws real and generated cameras independently, with "
                "bench.samples_per_shape > 1: LPIPS needs every sample of a mesh rendered with the "
                "same views; use bench.samples_per_shape=1 (their evaluation renders one sample per "
                "mesh) or empty bench.lpips_methods"
            )
        raise BenchError(
            "eval.paired_cameras=false with bench.samples_per_shape > 1: LPIPS needs every sample "
            "of a mesh rendered with the same views; use samples_per_shape=1 or paired cameras"
        )


def sampling_config(method) -> dict[str, Any]:
    """The sampling-only config a method's textures depend on (not in its stage keys): the coarse
    and fine samplers' semantics (`pointuv.stages.sampling.coarse_sampling` / `fine_sampling`) and
    both stages' `diffusion.sample_steps`, at the method's own (variant) config."""
    c, f = method.cfg.coarse, method.cfg.fine
    return {
        "coarse": {**asdict(coarse_sampling(c)), "sample_steps": int(c.diffusion.sample_steps)},
        "fine": {**asdict(fine_sampling(f)), "sample_steps": int(f.diffusion.sample_steps)},
    }


@dataclass(frozen=True)
class GivenCheckpoint:
    """A checkpoint given for a stage key instead of training it.

    Attributes:
        path: the checkpoint file (absolute); sha1: its sha1; option: the --checkpoint value.
        methods: the bench methods it is used for.
    """

    path: Path
    sha1: str
    option: str
    methods: tuple[str, ...]


def parse_checkpoint_option(value: str) -> tuple[str | None, str, Path]:
    """ "[METHOD:]STAGE=PATH" -> (method or None, stage, path)."""
    head, sep, path = value.partition("=")
    method, colon, stage = head.rpartition(":")
    if not sep or not path or not stage:
        raise BenchError(
            f"--checkpoint {value!r}: expected [METHOD:]STAGE=PATH, e.g. coarse=ckpt.pt or pointuv:fine=ckpt.pt"
        )
    return (method if colon else None), stage, Path(path)


def given_checkpoints(
    cfg: Config, get_method: Callable[[str], Any], values: Sequence[str]
) -> dict[str, GivenCheckpoint]:
    """--checkpoint values -> {stage key: GivenCheckpoint} (rules in the module docstring).

    Raises:
        BenchError: a malformed value, a method not in bench.methods, a stage it lacks, a
            checkpoint no bench method's stage fits, two files for one stage key.
        pointuv.train.checkpoint.CheckpointError: an unreadable file, or one of another method,
            stage or config (listing the differences).
        FileNotFoundError: no file at PATH.
    """
    out: dict[str, GivenCheckpoint] = {}
    for value in values:
        method, stage, path = parse_checkpoint_option(value)
        path = (path / CHECKPOINT_FILE if path.is_dir() else path).resolve()
        if not path.is_file():
            raise MissingInputError(f"{path}: checkpoint file not found (--checkpoint {value})")
        state = load_checkpoint(path)
        if method is not None:
            if method not in cfg.bench.methods:
                raise BenchError(
                    f"--checkpoint {value}: method {method!r} is not in bench.methods ({', '.join(cfg.bench.methods)})"
                )
            m = get_method(method)
            if stage not in m.stages():
                raise BenchError(
                    f"--checkpoint {value}: method {method!r} has no stage {stage!r} (stages: {', '.join(m.stages())})"
                )
            check_stage(state, m, stage, path, strict_config=True)
            key = m.stage_key(stage)
        else:
            key = str(state.get("stage_key"))
            reasons = []
            for name in cfg.bench.methods:
                m = get_method(name)
                if stage in m.stages():
                    try:
                        check_stage(state, m, stage, path, strict_config=True)
                        break  # fits at least one bench method
                    except CheckpointError as e:
                        reasons.append(f"{name}: {str(e).split(': ', 1)[-1]}")
            else:
                raise BenchError(
                    f"--checkpoint {value}: fits the stage {stage!r} of none of bench.methods "
                    f"({', '.join(cfg.bench.methods)}); " + (" | ".join(reasons) or f"none has a stage {stage!r}")
                )
        users = tuple(
            n for n in cfg.bench.methods if any(get_method(n).stage_key(st) == key for st in get_method(n).stages())
        )
        sha1 = sha1_file(path)
        if key in out and out[key].sha1 != sha1:
            raise BenchError(
                f"--checkpoint {value} and --checkpoint {out[key].option}: two different checkpoints "
                f"for stage {key} (used by {', '.join(users)})"
            )
        out[key] = GivenCheckpoint(path, sha1, value, users)
    return out


def stage_plan(cfg: Config, get_method: Callable[[str], Any]) -> dict[str, str]:
    """Stage key -> the first bench method that trains it (a stage shared by variants trains once)."""
    keys: dict[str, str] = {}
    for name in cfg.bench.methods:
        m = get_method(name)
        for st in m.stages():
            keys.setdefault(m.stage_key(st), name)
    return keys


def describe_plan(
    cfg: Config, get_method: Callable[[str], Any], given: dict[str, GivenCheckpoint] | None = None
) -> list[str]:
    """The `--dry-run` lines: stages to train (and those given a checkpoint), sample sets, reference
    rows, t_c sweep."""
    given = given or {}
    keys = {k: v for k, v in stage_plan(cfg, get_method).items() if k not in given}
    sets, sweep = plan_sample_sets(cfg, get_method)
    calib = calibration_sets(cfg)
    return [
        f"# {len(keys)} stages to train: " + ", ".join(f"{k} ({v})" for k, v in keys.items()),
        *([f"# {len(given)} stages given: " + ", ".join(f"{k} = {g.path}" for k, g in given.items())] if given else []),
        f"# {len(sets)} sample sets: " + ", ".join(f"{s.name} x{s.samples}" for s in sets),
        f"# {len(calib)} reference rows: " + ", ".join(f"{s.name} x{s.samples}" for s in calib),
        f"# t_c sweep: {[t for t, _ in sweep]}",
    ]


def round_robin(test_ids: dict[str, list[str]], n: int) -> list[str]:
    """Up to n ids taking one per category in turn (so every category shows up)."""
    out, i = [], 0
    pools = [list(v) for _, v in sorted(test_ids.items())]
    while len(out) < n and any(i < len(p) for p in pools):
        out += [p[i] for p in pools if i < len(p)][: n - len(out)]
        i += 1
    return out


def flat_ids(test_ids: dict[str, Sequence[str]]) -> list[str]:
    """Every test id, category by category (the order of `test_ids`)."""
    return [i for ids in test_ids.values() for i in ids]
