"""The records of a bench run's metrics.json that describe the run rather than measure it.

`eval.schema` defines every record; this module fills them from what the bench knows: the
dataset record (kind, root, checksum, test ids, whether the numbers are the paper's), the
protocol record (`eval.protocol.Protocol.to_json`), the weights record (Inception and LPIPS
checksums), the seeds record (the rules seeds derive by), the run's notes, and the whole
`MetricsFile` assembled from them and the measured method rows (`harness.bench.Bench` measures;
these functions only write down).
"""

from __future__ import annotations

from pathlib import Path

from eval.paper import PAPER_CATEGORIES
from eval.schema import (
    LPIPS_RANDOM_NOTE,
    SCHEMA_VERSION,
    Artifacts,
    Dataset,
    FeatureFile,
    MethodResult,
    MetricsFile,
    Seeds,
    Sweep,
    Weights,
    code_version,
    lpips_note,
)
from eval.schema import Protocol as ProtocolRecord
from harness.dataset_view import BenchData, dataset_checksum
from harness.plan import SAMPLE_RULE, flat_ids
from harness.runner import utc_now
from pointuv.config import Config, config_hash, to_dict

# (trunk name, calibrated, the trunk file's sha256 or None): what an LPIPS measurement used
LpipsTrunk = tuple[str, bool, str | None]


def dataset_record(data: BenchData, test_ids: dict[str, list[str]]) -> Dataset:
    """The evaluated data: its kind and root, the checksum of the test shapes, the test ids per
    category; paper-comparable only for one ShapeNet category the paper reports."""
    ds = data.dataset
    cats = sorted(test_ids)
    comparable = data.kind == "shapenet" and len(cats) == 1 and cats[0] in PAPER_CATEGORIES
    return Dataset(
        kind=data.kind,
        root=str(Path(ds.root).resolve()),
        checksum=dataset_checksum(ds, flat_ids(test_ids)),
        categories=cats,
        test_ids=test_ids,
        num_train=len(ds.ids("train")),
        paper_comparable=comparable,
        normalisation=ds.normalisation,
    )


def protocol_record(protocol) -> ProtocolRecord:
    """The protocol's name, fields and checksum (`eval.protocol.Protocol.to_json`)."""
    return ProtocolRecord(**protocol.to_json())


def weights_record(cfg: Config, inception: str, lpips_trunk: LpipsTrunk | None) -> Weights:
    """Inception sha1 and the LPIPS network measured with (the configured one, resolved, when the
    run measured no LPIPS: random is uncalibrated, alexnet and st-alex calibrated, no checksum)."""
    trunk, calibrated, sha = lpips_trunk or (cfg.eval.lpips_trunk, cfg.eval.lpips_trunk != "random", None)
    return Weights(inception_sha1=inception, lpips_trunk=trunk, lpips_calibrated=calibrated, lpips_sha1=sha)


def seeds_record(cfg: Config, protocol) -> Seeds:
    """The run and bootstrap seeds and the rules per-sample and per-view seeds derive by."""
    return Seeds(
        run=cfg.seed, bootstrap=cfg.eval.bootstrap_seed, sample_rule=SAMPLE_RULE, camera_rule=protocol.camera_rule
    )


def run_notes(data: BenchData) -> list[str]:
    """What a reader must know to read the run's numbers (a toy run's training on all categories, prepared
    shapes changed since preparation)."""
    notes = []
    if data.kind == "toy":
        notes.append(
            "toy run: one model per method trained on all toy categories; FID / KID per category over "
            "that category's test shapes, and over all test shapes ('all')"
        )
    edited = sorted(data.dataset.content_index.edited)
    if edited:
        root = Path(data.dataset.root).resolve()
        names = [str(Path(d).relative_to(root)) if Path(d).is_relative_to(root) else d for d in edited]
        notes.append(
            f"{len(edited)} prepared shape(s) changed after preparation (their files differ from the "
            f"content their meta.json records), measured as they are now: {', '.join(names[:5])}"
            + (", ..." if len(names) > 5 else "")
        )
    return notes


def metrics_file(
    cfg: Config,
    protocol,
    data: BenchData,
    methods: dict[str, MethodResult],
    test_ids: dict[str, list[str]],
    sweep: Sweep | None,
    art: Artifacts,
    weights: Weights,
    real_features: FeatureFile,
    eval_warnings: set[str],
) -> MetricsFile:
    """The whole metrics file of a run (timings empty: the bench fills them after the metrics stage).

    Args:
        methods: set name -> measured row (methods and reference rows).
        weights: `weights_record` of the run; its LPIPS network adds its note (`eval.schema.lpips_note`).
        eval_warnings: warnings the measurements raised (sorted into the notes).
    """
    lp_note = LPIPS_RANDOM_NOTE if not weights.lpips_calibrated else lpips_note(weights.lpips_trunk)
    notes = run_notes(data) + ([lp_note] if lp_note else []) + sorted(eval_warnings)
    return MetricsFile(
        schema_version=SCHEMA_VERSION,
        run_name=cfg.name,
        created=utc_now(),
        code=code_version(),
        protocol=protocol_record(protocol),
        weights=weights,
        dataset=dataset_record(data, test_ids),
        seeds=seeds_record(cfg, protocol),
        config=to_dict(cfg),
        config_hash=config_hash(cfg),
        methods=methods,
        t_c_sweep=sweep,
        artifacts=art,
        timings={},
        skipped=list(data.skipped),
        notes=notes,
        real_features=real_features,
    )
