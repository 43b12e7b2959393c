"""The one interface every texture-generation method implements.

A method turns prepared shapes into textures in each shape's own atlas; it never owns the
renderer or the metrics. Training is generic (`pointuv.train.loop.train_stage`): a method
declares its trainable stages, builds one network per stage and computes that stage's loss on
a batch; the loop owns optimisers, EMA, checkpoints, resumption and DDP.

Randomness in training is per sample: the loop hands `training_loss` one generator per batch
element, seeded from (train.seed, step, the element's index in the global batch), and the
loss is a mean over elements. So a step is reproducible, resumption is exact, and N
data-parallel processes give the update of one process on the whole global batch.

Sampling knobs are declared, not discovered: `SAMPLING_KNOBS` names the keyword arguments a
method's `sample` accepts beyond (models, shapes, seeds, progress), and `sampling_knobs(knobs)`
validates a request against it (and fills the method's defaults on request). The base class
also owns the per-method plumbing every method needs: the stage check, the network lookup of a
`models` mapping and an eval-mode context for sampling.

Adding a method touches its own file, its config section (`methods.<name>` in YAML, validated
against the method's `Config` dataclass) and one line in `harness.registry`
(docs/extending.md).
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
from pathlib import Path
from typing import Any, ClassVar, Iterator, Sequence

import torch
from torch import nn

from pointuv.config import Config, apply_overrides, config_hash, from_dict, to_dict
from pointuv.data.shape import PreparedShape
from pointuv.errors import PointUVError
from pointuv.train.distributed import unwrap


@dataclasses.dataclass
class NoOptions:
    """Methods with no options of their own."""


class UnknownKnobError(PointUVError, TypeError):
    """A sampling knob the method does not declare in `SAMPLING_KNOBS`."""


class Method(abc.ABC):
    """Base class. Subclasses set `SAMPLING_KNOBS` and optionally `Config`; what a method is
    called, its description, label and role are its registry line (`harness.registry`),
    which names the instance (`get_method(name, cfg)` passes `name`).

    Attributes:
        cfg: the whole run config (with the variant's overrides applied).
        variant: the registry name this instance runs as.
        options: this method's own options, a `Config` instance built from `cfg.methods[variant]`.
    """

    # the name an unregistered subclass (a test's) runs as when constructed without one
    name: ClassVar[str] = ""
    Config: ClassVar[type] = NoOptions
    # Keyword knobs `sample` accepts besides models / shapes / seeds / progress (e.g. "t_c").
    SAMPLING_KNOBS: ClassVar[tuple[str, ...]] = ()

    def __init__(self, cfg: Config, name: str | None = None):
        self.cfg = cfg
        self.variant = name or self.name
        if not self.variant:
            raise ValueError(
                f"{type(self).__name__}: construct it through harness.registry.get_method "
                "(or give it its registry name)"
            )
        self.options = from_dict(self.Config, dict(cfg.methods.get(self.variant, {})), where=f"methods.{self.variant}")

    # -- training ---------------------------------------------------------------------

    @abc.abstractmethod
    def stages(self) -> list[str]:
        """Trainable stages in training order, e.g. ["coarse", "fine"]; [] if none."""

    @abc.abstractmethod
    def build_model(self, stage: str) -> nn.Module:
        """A freshly initialised network for `stage` (deterministic under torch.manual_seed)."""

    @abc.abstractmethod
    def training_loss(
        self,
        stage: str,
        model: nn.Module,
        batch: Sequence[PreparedShape],
        generators: Sequence[torch.Generator],
    ) -> dict[str, torch.Tensor]:
        """Loss terms for one batch. Must contain "loss" (what is minimised).

        Args:
            model: the stage network in train mode on the training device, possibly wrapped in
                DistributedDataParallel: call it as `model(...)` (its forward); reach its
                attributes through `pointuv.train.distributed.unwrap(model)`.
            batch: B prepared shapes (this rank's share of the global batch).
            generators: B CPU generators; generators[i] is the only randomness source of
                batch[i] (timestep, noise, condition dropout, views). Draw on the CPU and move
                to the device, so results do not depend on the device either.

        Returns:
            name -> either a (B,) tensor of per-sample values (the loop averages it) or a scalar
            that is already the mean over the batch. Every term is logged; the same names every
            step.
        """

    def check_stage(self, stage: str) -> None:
        """Raise ValueError unless `stage` is one of `stages()`."""
        if stage not in self.stages():
            raise ValueError(f"method {self.variant!r} has no stage {stage!r} (stages: {', '.join(self.stages())})")

    def network(self, models: dict[str, nn.Module], stage: str, expected: type | None = None) -> nn.Module:
        """The trained network of `stage` in `models`, unwrapped from DDP.

        Raises:
            ValueError: `stage` is not one of `stages()`.
            KeyError: `models` has no `stage` entry (names the stages it has).
            TypeError: the network is not an `expected` instance.
        """
        self.check_stage(stage)
        if stage not in models:
            raise KeyError(f"{self.variant}: no trained {stage!r} network given (got stages {sorted(models)})")
        net = unwrap(models[stage])
        if expected is not None and not isinstance(net, expected):
            raise TypeError(f"{self.variant}: stage {stage!r} expects a {expected.__name__}, got {type(net).__name__}")
        return net

    def setup_training(self, stage: str, stage_dir: Path) -> None:
        """Called by the loop once before `stage` trains, with its checkpoint folder (e.g. for
        caches that should live beside the checkpoint). Default: nothing."""

    def stage_config(self, stage: str) -> dict[str, Any]:
        """The part of the config that determines `stage`'s network and training.

        Two method variants whose stage configs are equal share that stage's checkpoint
        (e.g. `pointuv` and `pointuv-no-fine` share the coarse stage). Sampling-only knobs and
        the run length (train.steps) are not part of it: a longer run resumes the same stage.
        """
        return {
            "method_class": type(self).__name__,
            "train": train_recipe(self.cfg.train),
            "options": to_dict(self.options),
        }

    def stage_key(self, stage: str) -> str:
        """Content hash of `stage_config(stage)`: names the stage's checkpoint folder."""
        return f"{stage}-{config_hash(self.stage_config(stage))}"

    # -- sampling ---------------------------------------------------------------------

    @abc.abstractmethod
    def sample(
        self,
        models: dict[str, nn.Module],
        shapes: Sequence[PreparedShape],
        seeds: Sequence[int],
        progress: bool = False,
        **knobs: Any,
    ) -> list[torch.Tensor]:
        """Generate one texture per (shape, seed) pair.

        Args:
            models: stage name -> trained network (EMA weights), as `stages()` lists them.
            shapes: B prepared shapes (atlases may differ in resolution).
            seeds: B integer seeds; sample i depends only on (shapes[i], seeds[i]), never on
                the batch it is in.
            knobs: method-specific sampling knobs (e.g. t_c=0.4, sample_steps=100, style=3);
                an unknown knob is a TypeError.

        Returns:
            B tensors, each (3, R_i, R_i) float32 in [0, 1] in shape i's atlas.
        """

    def sample_intermediates(self) -> dict[str, list[torch.Tensor]]:
        """Maps produced by the last `sample` call worth saving (e.g. coarse/smooth maps)."""
        return {}

    def knob_defaults(self) -> dict[str, Any]:
        """The value each declared knob takes when a request leaves it out, where the method has
        one worth recording (e.g. {"t_c": fine.t_c}). Default: none."""
        return {}

    def sampling_knobs(self, knobs: dict[str, Any], with_defaults: bool = False) -> dict[str, Any]:
        """Validate a knob request against `SAMPLING_KNOBS`.

        Args:
            knobs: knob name -> value; None values mean "not given" and are dropped.
            with_defaults: add `knob_defaults()` for every knob not given, so a record of the
                sampling run names every value it used.

        Returns:
            The knobs to pass to `sample(**knobs)`.

        Raises:
            UnknownKnobError: a knob the method does not declare (names the accepted ones).
        """
        given = {k: v for k, v in knobs.items() if v is not None}
        unknown = [k for k in given if k not in self.SAMPLING_KNOBS]
        if unknown:
            raise UnknownKnobError(
                f"method {self.variant!r} has no sampling knob {', '.join(unknown)}; "
                f"it accepts: {', '.join(self.SAMPLING_KNOBS) or 'none'}"
            )
        return {**self.knob_defaults(), **given} if with_defaults else given

    @staticmethod
    @contextlib.contextmanager
    def eval_mode(*nets: nn.Module) -> Iterator[None]:
        """Networks in eval mode (dropout off) and no autograd inside; each net's train / eval
        flag is restored on exit, so sampling between training steps leaves training as it was."""
        flags = [n.training for n in nets]
        try:
            for n in nets:
                n.eval()
            with torch.no_grad():
                yield
        finally:
            for n, f in zip(nets, flags):
                n.train(f)


# TrainConfig fields that say how a run executes, not what it learns.
EXECUTION_FIELDS = (
    "steps",
    "checkpoint_every",
    "log_every",
    "device",
    "loader_workers",
    "shape_cache",
    "find_unused_parameters",
)


def train_recipe(train: Any) -> dict[str, Any]:
    """`TrainConfig` as a mapping without the execution-only fields (part of every stage key)."""
    return {k: v for k, v in to_dict(train).items() if k not in EXECUTION_FIELDS}


__all__ = ["Method", "NoOptions", "UnknownKnobError", "apply_overrides", "train_recipe", "EXECUTION_FIELDS"]
