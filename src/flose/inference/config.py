"""The inference settings: one frozen object, with named presets.

``InferenceConfig()`` is the ``accurate`` preset, the default of :class:`~flose.inference.estimator.PoseEstimator`,
``flose predict`` and ``flose demo``. ``InferenceConfig.preset("paper")`` is the paper's inference (K = 10 Euler
steps, one flow sample, ICP-fitness selection, no refinement, the checkpoint's N). How each preset was measured:
docs/results.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from flose.errors import FloseInputError
from flose.registration.solve import available_methods
from flose.registration.types import SolverParams

#: How one of an object's hypotheses is kept: ICP fitness (the paper), the depth check, or depth + appearance.
SELECTS = ("fitness", "depth", "depth+appearance")
#: One subsample of T and Q per object shared by its hypotheses, or one per hypothesis.
DRAWS = ("shared", "per-hypothesis")
#: Arithmetic of the networks: float32, or bfloat16 autocast around the encoder/condition and the flow sampling.
PRECISIONS = ("fp32", "bf16")
#: A pose whose depth check (``PoseEstimate.score`` before the detection score) is below this is reported as
#: low confidence. How it was chosen: docs/inference.md#confidence.
LOW_CONFIDENCE = 0.5


@dataclass(frozen=True)
class InferenceConfig:
    """Every knob of one inference run.

    steps: Euler steps K of the flow (t = 1 noise -> t = 0 data). hypotheses: flow samples H per object.
    points: target/query points N per flow sample (None: the checkpoint's training N). select: one of
    :data:`SELECTS`. refine: how many of an object's best hypotheses are refined by ICP on the dense target cloud
    and chosen from again (0: off, the paper). refine_points: target points (inside the mask) of that refinement;
    refine_iterations: its ICP iteration cap. refine_merge: an object's refined hypothesis that comes within this
    fraction of the ICP distance of another's pose stops and takes its result (``SolverParams.icp_merge``; None:
    off; how 0.1 was chosen: docs/speed.md#merging-icp-problems). refine_exit: an object whose best hypothesis,
    refined with its turns, scores at least this (the selector's score) keeps it without refining the others (None:
    all are refined; :class:`~flose.inference.selection.DenseRefiner`).
    flips: with ``refine``, also try each refined pose turned by 180
    degrees about the model's principal axes. draws: one of :data:`DRAWS`. solver: a
    :func:`flose.registration.solve.solve_pose` method; solver_params its settings (mm). seed: the noise and
    subsample seed. device: torch device of the networks. precision: one of :data:`PRECISIONS` (``bf16``:
    ``torch.autocast(device, bfloat16)`` around the encoder, the condition and the flow sampling; T_hat is
    returned in float32, the solver is unchanged). threads: torch CPU threads (None: torch's default).
    low_confidence: depth-check threshold under which a pose is reported as ``low_confidence``.
    """

    steps: int = 2
    hypotheses: int = 8
    points: int | None = 128
    select: str = "depth+appearance"
    refine: int = 3
    refine_points: int = 1024
    refine_iterations: int = 50
    refine_merge: float | None = 0.1
    refine_exit: float | None = None
    flips: bool = True
    draws: str = "shared"
    solver: str = "ransac+icp"
    solver_params: SolverParams = field(default_factory=SolverParams)
    seed: int = 0
    device: str = "cpu"
    precision: str = "fp32"
    threads: int | None = None
    low_confidence: float = LOW_CONFIDENCE

    def __post_init__(self):
        def bad(name, problem, fix):
            raise FloseInputError(None, problem, fix, field=name)

        if not isinstance(self.steps, int) or self.steps < 1:
            bad("steps", f"{self.steps!r} is not a positive number of Euler steps", "use e.g. 2 (accurate) or 10 (paper)")
        if not isinstance(self.hypotheses, int) or self.hypotheses < 1:
            bad("hypotheses", f"{self.hypotheses!r} is not a positive number of flow samples", "use 1 (paper) or e.g. 16")
        if self.points is not None and (not isinstance(self.points, int) or not 16 <= self.points <= 65536):
            bad("points", f"{self.points!r} is not in 16..65536", "leave it unset (the checkpoint's N) or use e.g. 128")
        if self.select not in SELECTS:
            bad("select", f"unknown selection {self.select!r}", f"use one of {', '.join(SELECTS)}")
        if not isinstance(self.refine, int) or self.refine < 0:
            bad("refine", f"{self.refine!r} is negative", "use 0 (off) or e.g. 4")
        if not isinstance(self.refine_points, int) or not 16 <= self.refine_points <= 65536:
            bad("refine_points", f"{self.refine_points!r} is not in 16..65536", "use e.g. 1024")
        if not isinstance(self.refine_iterations, int) or self.refine_iterations < 1:
            bad("refine_iterations", f"{self.refine_iterations!r} is not a positive iteration cap", "use e.g. 50")
        if self.refine_merge is not None and not (isinstance(self.refine_merge, (int, float)) and self.refine_merge > 0):
            bad("refine_merge", f"{self.refine_merge!r} is not a positive fraction", "leave it unset or use e.g. 0.1")
        if self.draws not in DRAWS:
            bad("draws", f"unknown point draws {self.draws!r}", f"use one of {', '.join(DRAWS)}")
        if self.solver not in available_methods():
            bad("solver", f"unknown solver {self.solver!r}", f"use one of {', '.join(available_methods())}")
        if self.precision not in PRECISIONS:
            bad("precision", f"unknown precision {self.precision!r}", f"use one of {', '.join(PRECISIONS)}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            bad("threads", f"{self.threads!r} is not a positive thread count", "leave it unset or use e.g. 1")
        if not 0.0 <= float(self.low_confidence) <= 1.0:
            bad("low_confidence", f"{self.low_confidence!r} is not in [0, 1]", f"use e.g. {LOW_CONFIDENCE}")
        if not isinstance(self.seed, int):
            bad("seed", f"{self.seed!r} is not an integer", "use e.g. 0")

    @classmethod
    def preset(cls, name: str, **overrides) -> "InferenceConfig":
        """A named preset (:data:`PRESETS`), with single fields replaced by ``overrides``."""
        if name not in PRESETS:
            raise FloseInputError(None, f"unknown inference preset {name!r}", f"use one of {', '.join(PRESETS)}",
                                  field="preset")
        unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise FloseInputError(None, f"unknown inference settings {sorted(unknown)}",
                                  f"use fields of InferenceConfig: {', '.join(f.name for f in dataclasses.fields(cls))}")
        return dataclasses.replace(PRESETS[name], **overrides)

    def replace(self, **overrides) -> "InferenceConfig":
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict:
        """Plain JSON-able values (stored with every output)."""
        d = dataclasses.asdict(self)
        d["solver_params"] = dataclasses.asdict(self.solver_params)
        return d

    def summary(self) -> str:
        """One line for logs."""
        s = (f"K = {self.steps} Euler steps, {self.hypotheses} hypothes{'is' if self.hypotheses == 1 else 'es'}, "
             f"N = {self.points if self.points else 'checkpoint'} points, select by {self.select}, solver {self.solver}")
        if self.refine:
            s += f", best {self.refine} refined{' with 180-degree turns' if self.flips else ''}"
        return s

    def matching_preset(self) -> str | None:
        """The name of the preset these settings equal (where they run: device, threads, aside), or None."""
        return next((k for k, v in PRESETS.items() if v.replace(device=self.device, threads=self.threads) == self), None)


#: The named presets, picked on the synthetic split with the packaged checkpoint over estimator seeds 0-2 and checked
#: on the held-out split (docs/results.md#presets). ``accurate``: within the seed spread of the most accurate
#: setting measured (16 hypotheses, refine 4), the fastest of them; ``paper``: the paper's inference; ``fast``: the
#: most accurate measured at <= 0.5 s per object on one thread.
PRESETS: dict[str, InferenceConfig] = {
    "accurate": InferenceConfig(),
    "paper": InferenceConfig(steps=10, hypotheses=1, points=None, select="fitness", refine=0),
    "fast": InferenceConfig(steps=2, hypotheses=8, points=64, select="depth+appearance", refine=3, refine_points=256),
}
