"""Experiment variants and presets (plain frozen objects; numpy-free so the CLI stays light).

A *variant* is one way of bootstrapping a library (selection rule + transfer mode + exploration after burn-in);
the originals-only nearest-neighbour baseline [21] is evaluated once per run and shared by every variant.
Note: with greedy selection `selection_only` and `eq2` pick the same root and execute the same fresh root->test
transfer (argmin over entries of cost, then take its root == argmin over roots of min over S_t); both are offered
because they differ once exploration or ties enter, and `eq2` keeps the paper's Eq. (2) explicit.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal, get_args

from ttviz.engine.registrations import RegistrationMethod, check_name
from ttviz.errors import InvalidInputError

SelectionRule = Literal["nn", "eq2"]
TransferMode = Literal["iterated", "warp_root", "selection_only"]
Exploration = Literal["greedy", "softmax", "ucb"]
VariantName = Literal[
    "iterated",
    "warp_root",
    "selection_only",
    "eq2",
    "softmax",
    "ucb",
    "rope",
    "known",
    "stage",
    "pooled",
    "progress",
    "stage_progress",
    "stage_demonstrated",
]
Growth = Literal["all", "progress", "demonstrated"]
CellWeights = Literal["uniform", "samples", "both"]
CELL_WEIGHTS: tuple[CellWeights, ...] = get_args(CellWeights)
CostWeights = Literal["uniform", "both"]
COST_WEIGHTS: tuple[CostWeights, ...] = get_args(CostWeights)
StageReader = Literal["order", "fit"]
STAGE_READERS: tuple[StageReader, ...] = get_args(StageReader)
PresetName = Literal["smoke", "quick", "local", "paper"]
RrdMode = Literal["all", "train", "none"]
VARIANT_NAMES: tuple[VariantName, ...] = get_args(VariantName)


@dataclass(frozen=True)
class Policy:
    """How one step picks a library entry and transfers its trajectory.

    selection: "nn" = argmin cost over entries; "eq2" = argmin over original trajectories t of min over S_t.
    transfer: "iterated" = fresh TPS-RPM chosen entry -> test applied to the entry's stored trajectory;
    "warp_root" = one TPS root -> test fitted on the composed, row-renormalised correspondence; "selection_only" =
    fresh TPS-RPM root -> test applied to the root's trajectory. explore: "greedy"; "softmax" samples among the
    top_k cheapest candidates with p ∝ exp(-(c / c_min - 1) / temperature); "ucb" takes the argmin of
    c / c_min - ucb_weight * (s + 1) / (n + 2) - ucb_c * sqrt(ln(1 + N) / (1 + n)) over the top_k cheapest, with n,
    s an entry's training choices and successes and N all choices so far. originals_only restricts candidates to
    the original demonstrations (burn-in, baseline). registration: the execution registration of the transfer,
    "tps_rpm" (the paper's), "rope" (`rope_registration`: arc-length correspondences that do not slide, the
    entry's rope nodes giving its order) or "known" (`known_registration`: the true correspondences from the
    simulated test rope's nodes; an oracle for benchmarks, the paper's Fig. 4(c) in attempts). grids: the
    execution warp is the mean of the warps onto the observation downsampled on grids x grids offset voxel grids
    (1, the default: one grid, as the paper; 2: four grids, method §10). stages: an extension beyond the paper;
    candidates are the entries whose state has the rope stage (`rope_stage`) read off the observed cloud
    (`cloud_stage`), all of them when the cloud cannot be read as one rope or no entry has that stage.
    stage_reader: how the stage rule reads the observed cloud: "order" (the default: the curve `order_rope` traces
    through the cloud; method §10) or "fit" (the rope `fit_rope_to_cloud` walks along it, which fails on a third of
    the looped clouds; what records from before the field ran with).
    cost_grids: an extension beyond the paper; the selection cost is the mean of the costs against the observation
    downsampled on cost_grids x cost_grids offset voxel grids (1, the default: one grid, the paper's cost; with
    grids > 1 it must be 1 or grids, the same clouds).
    shortlist: how many candidates the exact TPS-RPM scores per step, the cheapest by a coarse first pass
    (`ttviz.engine.selection`; more where exploration needs top_k groups); None (the default, and what records
    from before the field ran with) scores every entry exactly. 64 is the measured setting (method §11).
    growth: which executed steps of a successful training attempt become library entries: "all" (Alg. 1, the
    paper's), "progress" (an extension beyond the paper: only the steps that advanced the rope's stage, straight <
    loop < tucked < knot; method §12) or "demonstrated" (an extension: only the steps that advanced it along the
    demonstrations' path, with no tucked rope before or after: straight -> loop, loop -> knot, straight -> knot;
    method §13). Selection and transfer do not read it.
    cell_weights: how much each cell of a cloud weighs in the execution registration: "both" (the default, a
    remedy of our pipeline adopted by rule 9, method §10: the test cloud's and the library cloud's cells weigh their
    counts of sensed points, scaled to mean 1, in the Sinkhorn columns and rows, so a cell the rope only grazes
    weighs little and which such cells the sensor's samples fill moves the warp less; the entries need
    `LibraryEntry.cell_counts`), "samples" (the test cloud's alone) or "uniform" (the paper's: every cell one point;
    what records from before the field ran with). The weighted ones need the "tps_rpm" registration and one grid
    (the counts are the first grid's; `cell_weights_for`).
    cost_weights: how much each cell weighs in the selection cost: "both" (the default, a remedy of our pipeline
    adopted by rule 10, method §10: both clouds' cells weigh their counts, as in the execution registration under
    cell_weights "both"; needs cost_grids 1 and the entries' `LibraryEntry.cell_counts`) or "uniform" (the paper's:
    every cell one point; what records from before the field ran with).
    """

    selection: SelectionRule = "nn"
    transfer: TransferMode = "iterated"
    explore: Exploration = "greedy"
    temperature: float = 0.1
    ucb_c: float = 0.3
    ucb_weight: float = 0.5
    top_k: int = 5
    originals_only: bool = False
    registration: RegistrationMethod = "tps_rpm"
    grids: int = 1
    stages: bool = False
    stage_reader: StageReader = "order"
    cost_grids: int = 1
    shortlist: int | None = None
    growth: Growth = "all"
    cell_weights: CellWeights = "both"
    cost_weights: CostWeights = "both"

    def __post_init__(self) -> None:
        if not self.temperature > 0:
            raise InvalidInputError(f"temperature: expected > 0, got {self.temperature}")
        if self.ucb_c < 0 or self.ucb_weight < 0:
            raise InvalidInputError(f"ucb_c, ucb_weight: expected >= 0, got {self.ucb_c}, {self.ucb_weight}")
        if self.top_k < 1:
            raise InvalidInputError(f"top_k: expected >= 1, got {self.top_k}")
        if isinstance(self.grids, bool) or not isinstance(self.grids, int) or not 1 <= self.grids <= 4:
            raise InvalidInputError(f"grids: expected an integer from 1 to 4, got {self.grids!r}")
        if isinstance(self.cost_grids, bool) or not isinstance(self.cost_grids, int) or not 1 <= self.cost_grids <= 4:
            raise InvalidInputError(f"cost_grids: expected an integer from 1 to 4, got {self.cost_grids!r}")
        if self.grids > 1 and self.cost_grids not in (1, self.grids):
            raise InvalidInputError(f"cost_grids: expected 1 or grids ({self.grids}), got {self.cost_grids}")
        if self.shortlist is not None and (
            isinstance(self.shortlist, bool) or not isinstance(self.shortlist, int) or self.shortlist < 1
        ):
            raise InvalidInputError(f"shortlist: expected None or an integer >= 1, got {self.shortlist!r}")
        check_name(self.registration)
        if self.cell_weights not in CELL_WEIGHTS:
            raise InvalidInputError(f"cell_weights: expected one of {CELL_WEIGHTS}, got {self.cell_weights!r}")
        if self.cell_weights != "uniform" and (self.registration != "tps_rpm" or self.grids != 1):
            raise InvalidInputError(
                f'cell_weights: "{self.cell_weights}" needs registration "tps_rpm" and grids 1 (the counts are the '
                f"first grid's), got registration {self.registration!r}, grids {self.grids}"
            )
        if self.stage_reader not in STAGE_READERS:
            raise InvalidInputError(f"stage_reader: expected one of {STAGE_READERS}, got {self.stage_reader!r}")
        if self.cost_weights not in COST_WEIGHTS:
            raise InvalidInputError(f"cost_weights: expected one of {COST_WEIGHTS}, got {self.cost_weights!r}")
        if self.cost_weights != "uniform" and self.cost_grids != 1:
            raise InvalidInputError(
                f'cost_weights: "{self.cost_weights}" needs cost_grids 1 (the counts are the first grid\'s), got '
                f"{self.cost_grids}"
            )

    @property
    def observed_grids(self) -> int:
        """Voxel grids per axis an observation is downsampled on (the execution warp's and the cost's)."""
        return max(self.grids, self.cost_grids)

    def greedy(self) -> Policy:
        """The same selection and transfer without exploration (used for evaluation)."""
        return replace(self, explore="greedy")

    def burn_in(self) -> Policy:
        """Burn-in: greedy selection among the originals only (SPEC §6)."""
        return replace(self, explore="greedy", originals_only=True)


VARIANTS: dict[VariantName, Policy] = {
    "iterated": Policy(transfer="iterated"),
    "warp_root": Policy(transfer="warp_root"),
    "selection_only": Policy(transfer="selection_only"),
    "eq2": Policy(selection="eq2", transfer="selection_only"),
    "softmax": Policy(transfer="iterated", explore="softmax"),
    "ucb": Policy(transfer="iterated", explore="ucb"),
    "rope": Policy(transfer="iterated", registration="rope", cell_weights="uniform"),
    "known": Policy(transfer="iterated", registration="known", cell_weights="uniform"),
    "stage": Policy(transfer="iterated", stages=True),
    "pooled": Policy(transfer="iterated", cost_grids=2, cost_weights="uniform"),
    "progress": Policy(transfer="iterated", growth="progress"),
    "stage_progress": Policy(transfer="iterated", stages=True, growth="progress"),
    "stage_demonstrated": Policy(transfer="iterated", stages=True, growth="demonstrated"),
}
BASELINE = Policy(originals_only=True)


def cell_weights_for(registration: RegistrationMethod, grids: int) -> CellWeights:
    """The default cell weights where they apply (registration "tps_rpm", one grid), else "uniform"."""
    return Policy().cell_weights if registration == "tps_rpm" and grids == 1 else "uniform"


def runs_baseline_on_originals(policy: Policy) -> bool:
    """Whether `policy`, greedy on the original demonstrations alone, makes the baseline's choices and warps: the
    transfer modes and eq2 coincide there (each original is its own root); a registration, grids, cell or cost
    weights or stage rule of its own does not, and such a variant gets its own baseline (its rule on the originals)
    to read its gain."""
    keys = ("registration", "grids", "stages", "cost_grids", "cell_weights", "cost_weights")
    return all(getattr(policy, k) == getattr(BASELINE, k) for k in keys)


@dataclass(frozen=True)
class Preset:
    """Sizes of one experiment.

    n_sets training sets (train_00, train_01, ... of the task directory; the first n_burn_in + n_boot states of
    each), snapshots: post-burn-in attempt counts after which the library is frozen and evaluated (the last one
    is n_boot), n_eval: how many states of the evaluation set, from state eval_first on (keys and seeds use the
    state's index, so runs evaluating different ranges agree on the states they share). max_steps per attempt.
    record_fps: frame rate of the executions kept for the Rerun recordings (None: no frames). rrd: which attempts
    get a recording.
    """

    name: str
    n_sets: int
    n_burn_in: int
    snapshots: tuple[int, ...]
    n_eval: int
    variants: tuple[VariantName, ...]
    max_steps: int = 5
    top_k_logged: int = 5
    record_fps: float | None = 10.0
    rrd: RrdMode = "all"
    eval_chunk: int = 4
    eval_first: int = 0
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if self.n_sets < 1 or self.n_burn_in < 0 or self.n_eval < 0 or self.max_steps < 1:
            raise InvalidInputError(
                f"preset {self.name!r}: expected n_sets >= 1, n_burn_in >= 0, n_eval >= 0, max_steps >= 1"
            )
        if not self.snapshots or list(self.snapshots) != sorted(set(self.snapshots)) or self.snapshots[0] < 1:
            raise InvalidInputError(f"preset {self.name!r}: snapshots must be increasing positive counts")
        for v in self.variants:
            if v not in VARIANTS:
                raise InvalidInputError(f"variants: unknown variant {v!r}; expected one of {', '.join(VARIANTS)}")
        if len(set(self.variants)) != len(self.variants) or not self.variants:
            raise InvalidInputError(f"variants: expected a non-empty list without repeats, got {self.variants}")
        if self.eval_chunk < 1:
            raise InvalidInputError(f"eval_chunk: expected >= 1, got {self.eval_chunk}")
        if self.eval_first < 0:
            raise InvalidInputError(f"eval_first: expected >= 0, got {self.eval_first}")

    @property
    def own_baselines(self) -> tuple[VariantName, ...]:
        """Variants also evaluated on the originals with their own rule (`runs_baseline_on_originals` is False)."""
        return tuple(v for v in self.variants if not runs_baseline_on_originals(VARIANTS[v]))

    @property
    def n_boot(self) -> int:
        return self.snapshots[-1]

    @property
    def n_train(self) -> int:
        """Training attempts per set (burn-in + bootstrapping)."""
        return self.n_burn_in + self.n_boot

    @property
    def eval_indices(self) -> range:
        """Indices of the evaluation states, in the evaluation task set."""
        return range(self.eval_first, self.eval_first + self.n_eval)

    def n_attempts(self) -> int:
        """Total attempts of the run: training, the baselines and every snapshot's evaluation."""
        n_var = len(self.variants)
        n_evals = 1 + len(self.own_baselines) + n_var * self.n_sets * len(self.snapshots)
        return n_var * self.n_sets * self.n_train + self.n_eval * n_evals


PRESETS: dict[PresetName, Preset] = {
    "smoke": Preset(
        name="smoke",
        n_sets=1,
        n_burn_in=2,
        snapshots=(2,),
        n_eval=2,
        variants=("iterated",),
        max_steps=3,
        record_fps=5.0,
        eval_chunk=1,
        description="CI check of the whole pipeline: 1 set x (2 + 2) attempts, 2 evaluation states, 3 steps max",
    ),
    "quick": Preset(
        name="quick",
        n_sets=2,
        n_burn_in=10,
        snapshots=(30,),
        n_eval=30,
        variants=("iterated", "warp_root", "selection_only", "ucb"),
        record_fps=5.0,
        rrd="train",
        description=(
            "scaled-down protocol: 2 sets x (10 + 30), one snapshot, 30 evaluation states, the three transfer "
            "variants and UCB exploration side by side (590 attempts)"
        ),
    ),
    "local": Preset(
        name="local",
        n_sets=3,
        n_burn_in=50,
        snapshots=(120,),
        n_eval=300,
        variants=("iterated", "ucb"),
        record_fps=5.0,
        rrd="train",
        eval_chunk=10,
        # One snapshot: each evaluated snapshot costs 1 800 attempts on the grown (~300-entry) libraries; a second
        # (60) would take the run past 2 hours here (measured 2 528 attempts/h at 108 entries, 2 workers).
        description=(
            "Fig. 3 sized for one 2-core machine: 3 sets x (50 burn-in + 120), the snapshot at 120, all 300 "
            "evaluation states, iterated TPS and iterated + UCB (the quick run's best) (3 120 attempts)"
        ),
    ),
    "paper": Preset(
        name="paper",
        n_sets=10,
        n_burn_in=50,
        snapshots=(30, 60, 90, 120),
        n_eval=300,
        variants=("iterated", "warp_root", "selection_only", "softmax", "ucb"),
        record_fps=5.0,
        rrd="train",
        eval_chunk=10,
        description="SPEC §6: 10 sets x (50 burn-in + 120), snapshots 30/60/90/120, the shared 300-state evaluation",
    ),
}
