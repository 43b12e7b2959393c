"""The versioned `metrics.json` schema: what a benchmark run measured, and under what.

A metrics file is the single source of every table, figure and regression check. It names
the evaluation protocol (name + checksum), the weights (checksums), the dataset (test ids and
a checksum of their prepared files), the seeds, the resolved config and the code version, so
two files are comparable exactly when those agree. Readers refuse a file from another
`schema_version` instead of guessing.

Conventions (also stored in every file, `MetricsFile.conventions`, so a reader of the JSON alone
knows them):
    * KID is stored unscaled (the paper prints KID x 10^2; tables multiply on output by
      `Conventions.kid_table_scale`).
    * FID and KID are better when lower, LPIPS diversity when higher (`Conventions.better`).
    * Every estimate carries its interval over meshes (95 %, half-sampling without
      replacement around the estimate, `eval.bootstrap`; docs/calibration.md) and the number
      of resamples; `bootstrap = 0` means no interval was computed.
    * Paths inside the file are relative to the folder holding the file's run (`run_dir`).
    * Diagnostics (`MethodResult.diagnostics`, `MethodResult.style`; docs/diagnostics.md) sit
      beside FID / KID / LPIPS, per mesh; a value that is not defined is null, never NaN.

Versions: 2 added the diagnostics; 3 the diagnostics against the mesh's own GT on every path
(`gt_detail`, `gt_colour`, the GT's seam jump beside the seam jump, `Diagnostic.gt_per_shape`),
precision / recall / density / coverage and the SWD on `pointuv evaluate` files, and the toy
detail energy's direction "nearer 1" (it was stored as "higher"; the ratio itself is unchanged).
Version-1 and -2 files read as files without the newer rows (every other key is unchanged); any
other version is refused. A file written before the protocol named its
LPIPS network (`lpips_trunk`, absent from `protocol.spec`) and measured with another network than
the paper's reads with the protocol record that network gives (`weights.lpips_trunk` says which):
its label and checksum then match a new run of the same config.

The dataclasses below are the schema: `parse_metrics` builds them from JSON with the typed
converter shared with the config (`pointuv.typed`), rejecting unknown keys, missing keys,
wrong types and values outside a `Literal[...]` with the key path; `to_json` writes them back.
The module is over 500 lines because the schema is one concept: every record of the file, its
version rules and its one reader and writer are kept together so a reader sees the whole
contract in one place.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pointuv
from pointuv.errors import MissingInputError, PointUVError, os_error_line
from pointuv.io import JSONFileError, atomic_write_json, read_json
from pointuv.typed import build

SCHEMA_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)  # 1: no diagnostics (the fields default to none); 2: no GT rows
METRICS_FILE = "metrics.json"
LPIPS_RANDOM_NOTE = "LPIPS uncalibrated (random trunk)"
LPIPS_ST_NOTE = "LPIPS: ST-AlexNet, calibrated; not the paper's AlexNet-LPIPS"
TOY_NOTE = "Toy set: these numbers are not comparable to the paper's (ShapeNet) numbers."


class SchemaError(PointUVError, ValueError):
    """A metrics file that is unreadable, of another schema version, or malformed."""


def lpips_note(trunk: str) -> str | None:
    """What every output measured with LPIPS network `trunk` says about it (None: the paper's)."""
    return {"random": LPIPS_RANDOM_NOTE, "st-alex": LPIPS_ST_NOTE}.get(trunk)


# --------------------------------------------------------------------------- schema


@dataclass
class Estimate:
    """A metric value with its bootstrap interval over meshes.

    Attributes:
        value: the metric on the full set (KID unscaled).
        ci_low, ci_high: 95 % interval over meshes (`eval.bootstrap`); None without one.
        bootstrap: number of resamples (0 = none).
    """

    value: float
    ci_low: float | None = None
    ci_high: float | None = None
    bootstrap: int = 0

    @property
    def half_width(self) -> float:
        """Half the interval's width; 0 without an interval."""
        if self.ci_low is None or self.ci_high is None:
            return 0.0
        return 0.5 * (self.ci_high - self.ci_low)

    def scaled(self, factor: float) -> "Estimate":
        s = lambda x: None if x is None else x * factor  # noqa: E731
        return Estimate(self.value * factor, s(self.ci_low), s(self.ci_high), self.bootstrap)


@dataclass
class FidKid:
    """FID / KID of one method on one category's test meshes."""

    fid: Estimate
    kid: Estimate
    n_meshes: int
    n_real: int  # real images (meshes x views)
    n_fake: int  # generated images


@dataclass
class Lpips:
    """LPIPS diversity: mean pairwise LPIPS among `samples` textures per mesh, same views."""

    mean: Estimate
    per_shape: dict[str, float]
    samples: int
    views: int
    n_meshes: int


@dataclass
class StageRecord:
    """The checkpoint one method stage was evaluated with."""

    key: str  # Method.stage_key(stage)
    checkpoint: str  # path relative to the run folder (or absolute)
    sha1: str


@dataclass
class FeatureFile:
    """A render set's per-mesh Inception feature rows (`eval.api.FeatureSet` .npz), kept for
    paired comparisons (`pointuv compare`, `pointuv regress`)."""

    file: str  # path relative to the run folder
    sha1: str  # of the file


@dataclass
class Diagnostic:
    """A per-mesh diagnostic (`eval.diagnostics.DIAGNOSTICS`, docs/diagnostics.md).

    Attributes:
        value: mean over the meshes that define it; None when none does ("not defined").
        per_shape: mesh id -> the mesh's value (mean over its samples), None where not defined.
        better: "lower", "higher" or "nearer 1" (the toy detail energy ratio): which
            direction is better (the gate flags the other; docs/diagnostics.md).
        n_meshes: meshes that define it.
        samples: textures per mesh it was measured on.
        gt_value, gt_per_shape: the GT texture's own value, over the same meshes and per mesh,
            for the diagnostics the gate reads beside it (`eval.diagnostics.GT_REFERENCE`: the
            seam jump); None for the others and in files before schema 3.
    """

    value: float | None
    per_shape: dict[str, float | None]
    better: Literal["lower", "higher", "nearer 1"]
    n_meshes: int
    samples: int
    gt_value: float | None = None
    gt_per_shape: dict[str, float | None] | None = None


@dataclass
class StyleRecord:
    """Style coverage of a set (`eval.toy_diagnostics.style_coverage`): the main surface's colour
    family of every texture against the training shapes' styles."""

    families: dict[str, list[str]]  # mesh id -> family of each sample
    histogram: dict[str, float]  # family -> share of the set's textures
    training: dict[str, float]  # family -> share of the training shapes
    tv: float  # total variation distance of the two
    rare_recall: float | None  # rare families' share over the training share (None: no rare training shape)
    n: int  # textures


@dataclass
class SetMetric:
    """A diagnostic of a whole generated set against the real set: precision, recall, density,
    coverage of the Inception features (`eval.prdc`), and the sliced Wasserstein distance of the
    renders' Laplacian-pyramid patches (`eval.swd`, "swd"); `eval.diagnostics.SET_METRICS`.

    Attributes:
        value: the metric; None when the sets are too small for its k-NN radii ("not defined").
        better: which direction is better.
        n_meshes, n_real, n_fake: meshes and feature rows (SWD: patches per pyramid level) it
            was measured on.
        per_level: SWD only: the distance per pyramid level, finest first (unscaled).
        delta_vs_pointuv, p_vs_pointuv: SWD only: the permutation test's statistic (binned SWD,
            `eval.swd.sign_flip_swd`) of this set minus Point-UV and its two-sided p over
            meshes; None for Point-UV itself or without it.
        renders_sha1: SWD only: sha1 of the render files it was measured on
            (`harness.swd_sets.renders_digest`).
    """

    value: float | None
    better: Literal["lower", "higher"]
    n_meshes: int
    n_real: int
    n_fake: int
    per_level: list[float] | None = None
    delta_vs_pointuv: float | None = None
    p_vs_pointuv: float | None = None
    renders_sha1: str | None = None


@dataclass
class MethodResult:
    """Everything measured for one method or ablation variant."""

    description: str
    stages: dict[str, StageRecord]
    knobs: dict[str, Any]  # sampling knobs used (e.g. {"t_c": 0.4})
    categories: dict[str, FidKid]  # category name (or "all") -> FID / KID
    lpips: Lpips | None = None
    sample_seconds_per_mesh: float | None = None
    features: FeatureFile | None = None  # the generated set's feature rows
    role: Literal["comparison", "ablation", "reference"] | None = None  # None: the registry's role
    diagnostics: dict[str, Diagnostic] = field(default_factory=dict)  # name -> per-mesh diagnostic (schema 2)
    style: StyleRecord | None = None  # style coverage (toy shapes; schema 2)
    set_metrics: dict[str, SetMetric] = field(
        default_factory=dict
    )  # precision / recall / density / coverage, swd (schema 2)


@dataclass
class SweepPoint:
    t_c: float
    fid: Estimate
    kid: Estimate
    n_meshes: int
    n_fake: int


@dataclass
class Sweep:
    """Condition-truncation sweep (paper Fig. 7) of one method on one category."""

    method: str
    category: str
    points: list[SweepPoint]


@dataclass
class Protocol:
    name: str
    checksum: str
    spec: dict[str, Any]  # the protocol object's fields, for humans


@dataclass
class Weights:
    inception_sha1: str
    lpips_trunk: Literal["alexnet", "st-alex", "random"]  # the LPIPS network (`eval.lpips_diversity`)
    lpips_calibrated: bool
    lpips_sha1: str | None = None


@dataclass
class Dataset:
    """The prepared test set the numbers were measured on."""

    kind: Literal["toy", "shapenet", "meshes"]
    root: str
    checksum: str  # over the test shapes' prepared files
    categories: list[str]
    test_ids: dict[str, list[str]]  # category -> sorted shape ids
    num_train: int
    paper_comparable: bool  # ShapeNet and a paper category
    normalisation: str = "unit-cube"  # frame of the prepared shapes (`PreparedDataset.normalisation`)


@dataclass
class Seeds:
    run: int  # cfg.seed
    bootstrap: int
    sample_rule: str  # how per-sample seeds derive from (shape id, sample index)
    camera_rule: str


@dataclass
class Code:
    version: str  # pointuv.__version__
    git_commit: str | None = None
    git_dirty: bool | None = None
    torch: str | None = None  # torch.__version__
    threads: int | None = None  # torch threads of the evaluating process: features and LPIPS
    # differ in float32 rounding with it (docs/outputs.md, "Determinism")


@dataclass
class Artifacts:
    """Images the figures are composed from (paths relative to the run folder)."""

    real: dict[str, list[str]] = field(default_factory=dict)  # shape -> views
    gallery: dict[str, dict[str, list[str]]] = field(default_factory=dict)  # method -> shape -> views
    varieties: list[dict[str, str]] = field(default_factory=list)  # shape_id, original, coarse, smooth
    style_clusters: dict[str, list[str]] = field(default_factory=dict)  # label -> GT renders
    style_cluster_sizes: dict[str, int] = field(default_factory=dict)  # label -> training shapes
    style_samples: dict[str, dict[str, list[str]]] = field(default_factory=dict)  # method -> shape -> sample renders


@dataclass
class Skip:
    stage: str
    item: str
    reason: str


# which direction is better, for every metric a file can hold (the diagnostics: docs/diagnostics.md)
# "nearer 1": the toy detail energy ratio (the GT's is 1; blur lowers it, noise raises it)
DIAGNOSTIC_BETTER = {
    "seam_jump": "lower",
    "gt_detail": "lower",
    "gt_colour": "lower",
    "part_colour": "lower",
    "detail_energy": "nearer 1",
    "style_match": "higher",
}
PRDC_BETTER = {"precision": "higher", "recall": "higher", "density": "higher", "coverage": "higher"}
SET_METRIC_BETTER = {**PRDC_BETTER, "swd": "lower"}
BETTER = {"fid": "lower", "kid": "lower", "lpips": "higher", **DIAGNOSTIC_BETTER, **SET_METRIC_BETTER}
KID_TABLE_SCALE = 100.0


@dataclass
class Conventions:
    """How to read the numbers of the file (the same in every file of this schema version).

    Attributes:
        better: metric -> "lower" or "higher", the direction in which a value is better.
        kid_stored: "unscaled": every stored KID (value, interval, deltas) is MMD^2 itself.
        kid_table_scale: what tables multiply stored KID by (the paper's "KID x 10^2").
        kid_estimator: KID is the unbiased MMD^2 estimate; it can fall below 0 when two sets
            are closer than its noise (the true value is >= 0).
    """

    better: dict[str, Literal["lower", "higher", "nearer 1"]] = field(default_factory=lambda: dict(BETTER))
    kid_stored: Literal["unscaled"] = "unscaled"
    kid_table_scale: float = KID_TABLE_SCALE
    kid_estimator: str = "unbiased MMD^2 with a cubic polynomial kernel; may be < 0 (read as 0)"


@dataclass
class MetricsFile:
    """The whole `metrics.json`."""

    schema_version: int
    run_name: str
    created: str  # ISO 8601 UTC
    code: Code
    protocol: Protocol
    weights: Weights
    dataset: Dataset
    seeds: Seeds
    config: dict[str, Any]  # the resolved config (pointuv.config.to_dict)
    config_hash: str
    methods: dict[str, MethodResult]
    t_c_sweep: Sweep | None = None
    artifacts: Artifacts = field(default_factory=Artifacts)
    timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds
    skipped: list[Skip] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    real_features: FeatureFile | None = None  # the real set's feature rows
    conventions: Conventions = field(default_factory=Conventions)
    # `pointuv evaluate` files only: what was scored (mode, input folders, per-mesh files and
    # geometry distances, skipped files, missing ids, "scored" of "test_shapes")
    evaluation: dict[str, Any] | None = None

    @property
    def lpips_uncalibrated(self) -> bool:
        return not self.weights.lpips_calibrated

    @property
    def lpips_note(self) -> str | None:
        """What every table and figure says about the LPIPS network (None: the paper's)."""
        return LPIPS_RANDOM_NOTE if self.lpips_uncalibrated else lpips_note(self.weights.lpips_trunk)

    def caveats(self) -> list[str]:
        """The header lines that qualify the numbers (the LPIPS network's note, comparability with
        the paper): what a report's warnings and every figure's footer repeat."""
        return [h for h in self.header_lines() if h == self.lpips_note or "comparable" in h]

    def header_lines(self) -> list[str]:
        """What every table and figure states about how its numbers were made."""
        lines = [
            f"protocol {self.protocol.name} (checksum {self.protocol.checksum})",
            f"dataset {self.dataset.kind} ({', '.join(self.dataset.categories)}; "
            + ", ".join(f"{c}: {len(v)} test meshes" for c, v in sorted(self.dataset.test_ids.items()))
            + ")",
            (
                f"Inception sha1 {self.weights.inception_sha1[:12]}; "
                f"seeds: run {self.seeds.run}, bootstrap {self.seeds.bootstrap}"
            )
            + (
                f" ({self.config['eval']['bootstrap']} resamples over meshes)"
                if "bootstrap" in self.config.get("eval", {})
                else ""
            ),
            f"pointuv {self.code.version}" + (f" @ {self.code.git_commit[:10]}" if self.code.git_commit else ""),
        ]
        if self.lpips_note:
            lines.append(self.lpips_note)
        if not self.dataset.paper_comparable:
            lines.append(
                TOY_NOTE
                if self.dataset.kind == "toy"
                else "Not the paper's data: numbers are not comparable to the paper's."
            )
        return lines


# --------------------------------------------------------------------------- parsing


def parse_metrics(data: dict[str, Any], where: str = METRICS_FILE) -> MetricsFile:
    """Validate a decoded metrics mapping and build the typed `MetricsFile`.

    Raises:
        SchemaError: other schema version (with both versions), unknown / missing keys, wrong
            types (each naming the key path), or a non-finite metric value.
    """
    if not isinstance(data, dict):
        raise SchemaError(f"{where}: top level must be an object")
    version = data.get("schema_version")
    if version not in READABLE_VERSIONS:
        raise SchemaError(
            f"{where}: metrics schema version {version!r}, this pointuv reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}; rerun `pointuv bench` with this version to regenerate it"
        )
    m = build(MetricsFile, data, where, SchemaError)
    for name, res in m.methods.items():
        for cat, fk in res.categories.items():
            for metric in ("fid", "kid"):
                if not math.isfinite(getattr(fk, metric).value):
                    raise SchemaError(f"{where}.methods.{name}.categories.{cat}.{metric}: value is not finite")
        for key, d in res.diagnostics.items():
            if not all(v is None or math.isfinite(v) for v in [d.value, *d.per_shape.values()]):
                raise SchemaError(
                    f"{where}.methods.{name}.diagnostics.{key}: a value is not finite (not defined is null)"
                )
    _name_lpips_trunk(m)
    return m


def _name_lpips_trunk(m: MetricsFile) -> None:
    """Give a file from before `Protocol.lpips_trunk` the protocol record of the LPIPS network it
    used (its checksum stood for the paper's network whatever it used). Only a record that its
    named protocol rebuilds to the stored checksum is rewritten; any other is left as it is."""
    spec, trunk = m.protocol.spec, m.weights.lpips_trunk
    if "lpips_trunk" in spec or trunk == "alexnet":
        return
    from eval.protocol import PROTOCOLS, ProtocolError, get_protocol  # deferred: torch

    if spec.get("name") not in PROTOCOLS:
        return
    fields = {k: v for k, v in spec.items() if k not in ("name", "variant")}
    try:
        if get_protocol(spec["name"], **fields).checksum != m.protocol.checksum:
            return
        p = get_protocol(spec["name"], **fields, lpips_trunk=trunk)
    except (ProtocolError, TypeError):
        return
    m.protocol = Protocol(name=p.label, checksum=p.checksum, spec=p.spec())


def to_json(m: MetricsFile) -> dict[str, Any]:
    """Plain JSON-serialisable mapping of a `MetricsFile` (inverse of `parse_metrics`)."""
    return dataclasses.asdict(m)


def load_metrics(path: str | Path) -> MetricsFile:
    """Read a metrics file, or the `metrics.json` inside a run / report folder.

    Raises:
        FileNotFoundError: no such file (names the bench stage that writes it).
        SchemaError: see `parse_metrics`.
    """
    p = Path(path)
    if p.is_dir():
        p = p / METRICS_FILE
    if not p.is_file():
        raise MissingInputError(f"{p}: no metrics file; the `metrics` stage of `pointuv bench` writes it")
    try:
        data = read_json(p)
    except JSONFileError as e:
        raise SchemaError(str(e)) from None
    except OSError as e:
        raise SchemaError(f"{p}: not a readable file ({os_error_line(e)})") from None
    return parse_metrics(data, where=str(p))


def save_metrics(m: MetricsFile, path: str | Path) -> Path:
    """Validate and write atomically."""
    payload = to_json(m)
    parse_metrics(json.loads(json.dumps(payload)), where=str(path))  # never write what we cannot read
    return atomic_write_json(path, payload)


def code_version() -> Code:
    """pointuv's version and, when the package sits in a git checkout, its commit."""
    root = Path(pointuv.__file__).resolve().parent.parent

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    import torch  # deferred: metrics files are read and checked (report, compare) without torch

    return Code(
        version=pointuv.__version__,
        git_commit=commit,
        git_dirty=None if status is None else bool(status),
        torch=torch.__version__,
        threads=torch.get_num_threads(),
    )
