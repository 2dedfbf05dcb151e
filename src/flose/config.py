"""Frozen configuration of a Flose model and its training, with presets (``cpu``, ``paper``, ``tiny``).

A run directory stores the config as ``config.json``; :meth:`FloseConfig.from_dict` restores it, so
``flose predict --checkpoint RUN_DIR`` rebuilds exactly the trained model.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from flose.features.overlap.config import OverlapEncoderConfig
from flose.flow.dit import DiTConfig


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of both phases.

    batch_size: samples per optimiser step over all devices (the paper: 384); micro_batch: samples
    per device per forward pass, so ``accum = batch_size / (micro_batch * world_size)``.
    steps_*: optimiser steps per phase (a ``--max-minutes`` budget may stop earlier, cleanly).
    """

    batch_size: int = 8
    micro_batch: int = 8
    # cpu preset: more steps than a 45-minute budget allows, so with ``--max-minutes`` the clock (and the
    # time-fitted schedule) ends the flow phase, not the step count. How they were sized:
    # docs/training.md#why-the-cpu-presets-numbers
    steps_encoder: int = 2400
    steps_flow: int = 4000
    lr_encoder: float = 2e-3
    lr_flow: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    schedule: str = "cosine"  # or "step" (x0.1 at 60 % and 85 %) or "constant"
    ema_decay: float = 0.999
    grad_clip: float = 1.0
    amp: str = "auto"  # "bf16", "fp32" or "auto" (bf16 on CUDA, fp32 on CPU, where bf16 is usually emulated and slow)
    checkpoint_minutes: float = 5.0
    log_every: int = 10
    val_every: int = 200
    val_fraction: float = 0.1
    seed: int = 0
    # with --max-minutes and both phases: the encoder's share of the minutes left after data preparation (cpu
    # preset: 0.45, because its correspondence term keeps improving for its 2400 steps;
    # docs/training.md#correspondence-term-in-phase-1)
    encoder_budget_share: float = 0.45
    # flow phase, the law of the training times t (flose.flow.cfm.sample_time: "u_shaped" with a = 4, the RPF
    # default; "logit_normal" with mean 0 and std 1; "uniform"); the validation draws keep "u_shaped", so held-out
    # losses compare across laws. Screened: docs/training.md#levers-for-the-flow-alone-screened-at-1000-steps
    time_dist: str = "u_shaped"
    # flow phase, a rotation curriculum: the conditioning cloud T of a training sample is turned about its centroid
    # by the share w of the geodesic from the identity to R_gt^T (w = 1: T in the model's orientation), w falling
    # linearly from 1 at step 0 to 0 at ``rot_curriculum * steps_flow``; 0 = off. T^r (the flow's data) and the
    # validation samples are never turned (flose.training.data.curriculum_weight, flose.samples.turn_target).
    # Screened: docs/training.md#levers-for-the-flow-alone-screened-at-1000-steps
    rot_curriculum: float = 0.0


@dataclass(frozen=True)
class FloseConfig:
    """Everything that defines a model: point counts, encoders, flow model, features, training."""

    preset: str = "cpu"
    n_points: int = 128  # cpu preset: what `flose demo` samples per hypothesis; cheaper steps (docs/training.md#a-useful-model-in-45-minutes)
    query_points: int = 8192  # dense model-surface sample per object (QuerySet)
    eps_frac: float = 0.01  # overlap label threshold, fraction of the diameter (paper: 1 %)
    min_visib_fract: float = 0.1
    min_px: int = 64
    appearance: str = "xfeat"  # backend spec, see flose.features.appearance.make_backend
    appearance_views: int = 24
    use_overlap: bool = True
    use_appearance: bool = True
    feat_dim: int = 64
    # cpu preset: the encoder is also trained for correspondence (match_weight 1; docs/training.md#correspondence-term-in-phase-1)
    encoder: OverlapEncoderConfig = field(default_factory=lambda: OverlapEncoderConfig.preset("cpu").replace(match_weight=1.0))
    flow: DiTConfig = field(default_factory=lambda: DiTConfig.preset("cpu"))
    train: TrainConfig = field(default_factory=TrainConfig)

    @staticmethod
    def preset_names() -> tuple[str, ...]:
        return ("cpu", "paper", "tiny")

    @staticmethod
    def preset_config(name: str, **overrides) -> "FloseConfig":
        if name == "cpu":
            cfg = FloseConfig()
        elif name == "paper":
            cfg = FloseConfig(
                preset="paper", n_points=2048, appearance="dinov2:giant", appearance_views=42,
                encoder=OverlapEncoderConfig.preset("paper"), flow=DiTConfig.preset("paper"),
                train=TrainConfig(batch_size=384, micro_batch=32, steps_encoder=20000, steps_flow=40000,
                                  lr_encoder=1e-3, lr_flow=1e-4, warmup_steps=1000, checkpoint_minutes=10.0,
                                  encoder_budget_share=0.3))
        elif name == "tiny":  # tests: seconds per step on a laptop
            cfg = FloseConfig(
                preset="tiny", n_points=64, query_points=1024, appearance="rgb", appearance_views=4,
                encoder=OverlapEncoderConfig.preset("cpu").replace(
                    enc_channels=(16, 32, 32), enc_num_heads=(2, 2, 2), enc_patch_size=(32, 32, 32),
                    dec_channels=(64, 32), dec_num_heads=(2, 2), dec_patch_size=(32, 32), norm="ln"),
                flow=DiTConfig.preset("tiny"),
                train=TrainConfig(batch_size=4, micro_batch=4, steps_encoder=4, steps_flow=4, warmup_steps=1,
                                  log_every=1, val_every=1000, checkpoint_minutes=0.0))
        else:
            raise ValueError(f"unknown preset {name!r} (cpu, paper, tiny)")
        return replace(cfg, **overrides) if overrides else cfg

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "FloseConfig":
        d = dict(d)
        enc = OverlapEncoderConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("encoder").items()})
        flow = DiTConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("flow").items()})
        tr = TrainConfig(**d.pop("train"))
        known = {f.name for f in fields(FloseConfig)}
        return FloseConfig(encoder=enc, flow=flow, train=tr, **{k: v for k, v in d.items() if k in known})
