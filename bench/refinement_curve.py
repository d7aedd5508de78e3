"""The refinement experiment: the paper's Table 2 in the simulated lab, with the simulated evaluator.

From the base primitive (fitted, as ``courtside-server primitives fit`` fits it, to demonstrations of the
engineered stroke recorded in the simulated lab), Algorithm 1 runs in rounds: the robot plays ``--round-size``
balls with the current version, exploring (each stroke a sample of the conditioned ProMP); the simulated evaluator
scores them (the ground-truth rubric level, reported as a neighbouring level with probability ``--confusion``); the
strokes are segmented as the server segments them; ``courtside.refinement.refine_primitive`` — the function the
server's refinement job calls, with the job's defaults (20 EM iterations, tol 1e-4) and the robot's limits — refines
the current version from all scored strokes executed with it; the candidate is published (becomes the current
version) only if it passes the safety gate. After 0, 20, 50 and 100 scored trajectories the current version is
evaluated on ``--eval-balls`` fresh balls with its conditioned mean (no exploration), scored exactly.

The loop runs in-process, without HTTP: the same functions the server and the robot use, minus the transport
(the end-to-end test covers the transport). Randomness: the lab's seed and each ball's index give the ball, its
noise, the exploration draw and the evaluator's confusion; every variant of a seed meets the same training and
evaluation balls, so differences between variants and against the base are paired. Seeds vary all of that; the base
primitive is the same for all (one product, one base).

Variants: the paper's (β = 1, N_eff = N) and β = 3 and 10; N_eff = Kish's 1/Σα² (with and without the empirical
prior, where N_eff matters); the paper's own protocol for Table 2 (``table2``: one refit of the base on its first
20 and first 50 scored strokes); and ours, labelled as such (``VARIANTS``): the weighted EM with the hold prior on
the recorded exploration (reward-weighted regression on the mean), and the search over the aim parameters and a
weight-space subspace (``search-*``, the server's default being ``search-rank``). ``NAME@cP`` runs a variant with
the simulated evaluator at confusion P. ``--ceiling-balls N`` adds the ceiling: the default search driven by the
exact reward for N training balls per seed, evaluated on the same balls.

Seeds: the next report's are 20-24 with evaluation balls from 7·10⁶ (``REPORT_SEEDS``); runs 3 and 4 reported on
seeds 10-14 with balls from 5·10⁶, which run 4's choice of the default spent; the search's settings were chosen on
seeds 100-102 with evaluation balls from 10⁶ (``TUNING_SEEDS``), and earlier runs used seeds 0-2. Intervals are
percentile intervals of a two-stage bootstrap that resamples seeds and then balls within each seed.

    .venv/bin/python bench/refinement_curve.py            # the report: 5 seeds, REPORT_VARIANTS and the ceiling
    .venv/bin/python bench/refinement_curve.py --quick    # a smoke run of the whole pipeline, the default included

Prints the table in the paper's layout, the comparison of variants and the diagnostics (what the weights, the
covariance and exploration do), writes an SVG learning curve to bench/out/, and ends with one JSON line.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: 7-joint matrices, two cores shared

import argparse
import hashlib
import json
import logging
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from courtside.bags import EVENT_STRIKE, Recording
from courtside.demonstrations import demonstration_from_recording, load_demonstrations
from courtside.frames import ARM_JOINT_NAMES
from courtside.kinematics import RobotModel
from courtside.primitive import StrokePrimitive
from courtside.refinement import (
    MAX_CONDITIONING_TARGETS,
    Demonstration,
    behaviour_log_densities,
    demonstration_from_exploration,
    fit_primitive,
    hit_configurations,
    importance_weights,
    kish_effective_sample_size,
    named_prior,
    refine_primitive,
    refine_search,
    start_search,
)
from courtside.rubric import HIT_THRESHOLD, SCORES, SUCCESS_THRESHOLD
from courtside.safety import check_primitive
from courtside.search import DEFAULT_WEIGHT_SCALE
from courtside.segment import SegmentationError

OUT = Path(__file__).resolve().parent / "out" / "refinement_curve"
EVAL_OFFSET = 1_000_000
"""Evaluation balls have indices from here on, training balls from 0: the two never meet."""
TUNING_SEEDS = (100, 101, 102)
"""The lab seeds the search's settings were chosen on (with evaluation balls from EVAL_OFFSET)."""
REPORT_SEEDS = (20, 21, 22, 23, 24)
REPORT_EVAL_OFFSET = 7_000_000
"""The next report's seeds and evaluation balls: none of them was played while any setting was chosen. Runs 3
and 4 reported on seeds 10-14 with balls from 5·10⁶; run 4 then chose the default between two settings on
them, so they are spent as held-out seeds (``--seeds 10,11,12,13,14 --eval-offset 5000000`` repeats them)."""
JOB_MAX_ITER = 20
JOB_TOL = 1e-4
"""The server's refinement job defaults (``courtside.schemas.RefineRequest``)."""
MAX_BALLS_FACTOR = 1.5
"""A variant stops after this many times its last checkpoint in balls played, scored or not: strokes the controller
aborts (a commanded trajectory beyond the limits is never executed) are not segmentable, the server refuses their
recordings, and a version whose strokes mostly abort would never reach its checkpoint."""
PAPER = {"hit_rate": (0.60, 0.40, 0.50), "success_rate": (0.40, 0.40, 0.40), "average_reward": (0.75, 0.85, 0.85)}
"""The paper's Table 2 at 0 (base), 20 and 50 trajectories, 10 balls each."""


@dataclass(frozen=True)
class Variant:
    """One way of running Algorithm 1.

    Attributes
    ----------
    name : str
    beta : float
        Softmax temperature of the importance weights.
    n_eff : str
        ``"n"`` or ``"kish"``.
    prior : str or None
        ``None`` (the server's job), ``"empirical"`` (the reference code's empirical-Bayes prior on Σ_w) or
        ``"hold"`` (ours: an inverse-Wishart prior with ν_0 = 10⁶ whose mode is the current version's Σ_w, so the
        weighted EM moves the mean and leaves the exploration covariance where it is).
    source : str
        ``"measured"``: the strokes as the server segments them, from the measured joint states (the paper's);
        ``"deconditioned"`` (ours): the stroke the robot commanded (``/joint_commands`` from the ``strike`` event's
        start for the primitive's duration, on the primitive's own phase), with the conditioning on that ball's
        hit configuration taken out again — τ − μ_c + μ, μ_c the mean conditioned at the ``strike`` event's
        ``hit_positions`` — so that what is refitted is the exploration around the primitive, not where the ball
        happened to be. ``"weights"`` (ours): exactly that, without the blend from the ready pose or the arm's
        tracking: the stroke Φ(μ + δ) of the primitive's mean weights plus the exploration the ``strike`` event
        records (``weight_deviation``, the sampled weights minus the conditioned mean's).
    origin : str
        ``"paper"`` for the published method and its parameter choices, ``"ours"`` for a variant of ours.
    gate : str
        ``"bands"``: the gate checks the mean ± 2σ positions and velocities (docs/design.md §6.3); ``"aim"`` (ours, the
        server's gate): also that the candidate can still be aimed at the hit configurations its strokes reached
        (``courtside.safety.check_conditioning``).
    """

    name: str
    beta: float
    n_eff: Literal["n", "kish"] = "n"
    prior: Literal["empirical", "hold"] | None = None
    source: str = "measured"
    origin: str = "paper"
    gate: str = "bands"
    method: str = "em"
    """``"em"``: Algorithm 1 in rounds (importance weights + weighted EM on the strokes, as above). ``"search"``
    (ours): the search distribution over the aim parameters and a weight-space subspace, adapted by the
    CMA-ES-style update of ``courtside.search`` (``weighting``, ``reuse``, ``kl_bound``). ``"table2"``: the
    paper's own protocol — one refit of the base on its first 20 and on its first 50 scored exploring strokes."""
    weighting: str = "rank"
    reuse: int = 3
    """Search: rounds whose strokes each update sees (the newest and ``reuse − 1`` before it, by importance)."""
    kl_bound: float = 1.0
    mean_rate: float = 1.0
    speed_scale: float | None = None
    """Search: the initial standard deviation of the swing speed (``courtside.search.DEFAULT_AIM_SCALES`` if None)."""
    weight_scale: float = DEFAULT_WEIGHT_SCALE
    """Search: the initial standard deviation of each weight-space coordinate (the server's by default)."""
    adapt_step: bool = True
    """Search: whether σ adapts (CSA) or stays at 1."""
    centred: bool = False
    """Search: zero-sum recombination weights (``courtside.search.update_search``'s ``centred``)."""


def _search(name: str, beta: float = 1.0, **settings: Any) -> Variant:
    """One of our search variants (the aiming gate): ``name``, β (used by softmax weights) and its settings."""
    return Variant(name, beta, origin="ours", gate="aim", method="search", **settings)


VARIANTS = {
    "b1": Variant("b1", 1.0),
    "b3": Variant("b3", 3.0),
    "b10": Variant("b10", 10.0),
    "b3-prior": Variant("b3-prior", 3.0, "n", "empirical"),
    "b3-prior-kish": Variant("b3-prior-kish", 3.0, "kish", "empirical"),
    "ours-hold": Variant("ours-hold", 3.0, "n", "hold", "measured", "ours"),
    "ours-decond": Variant("ours-decond", 1.0, "n", "hold", "deconditioned", "ours"),
    "ours-weights": Variant("ours-weights", 1.0, "n", "hold", "weights", "ours", "aim"),
    "ours-measured": Variant("ours-measured", 1.0, "n", "hold", "measured", "ours", "aim"),
    "b1-aim": Variant("b1-aim", 1.0, origin="ours", gate="aim"),
    "table2": Variant("table2", 1.0, "n", "empirical", "measured", "paper", "bands", "table2"),
    **{
        variant.name: variant
        for variant in (
            _search("search-rank", weighting="rank"),
            _search("search-reps", weighting="reps"),
            _search("search-softmax", 3.0, weighting="softmax"),
            _search("search-rank-1", reuse=1),
            _search("search-rank-wide", speed_scale=0.1),
            _search("search-rank-wide-1", speed_scale=0.1, reuse=1),
            _search("search-w1", weight_scale=1.0),
            _search("search-w1-fixed", weight_scale=1.0, adapt_step=False),
            _search("search-w1-fixed-1", weight_scale=1.0, adapt_step=False, reuse=1),
            _search("search-w1-softmax", weighting="softmax", weight_scale=1.0, adapt_step=False, reuse=1),
            _search("search-w1-rank-centred", weight_scale=1.0, adapt_step=False, reuse=1, centred=True),
            _search(
                "search-w1-softmax3-centred",
                3.0,
                weighting="softmax",
                weight_scale=1.0,
                adapt_step=False,
                reuse=1,
                centred=True,
            ),
            _search("search-rank-half", weighting="rank", mean_rate=0.5),
        )
    },
}
"""``ours-weights`` is what the server's refinement job does by default (β = 1, N_eff = N, prior ``hold``, strokes
from their recorded exploration, the aiming gate); ``ours-measured`` the same from the measured strokes."""
MAIN = "b1"
DEFAULT_VARIANT = "search-rank"
"""The server's default method, measured as this variant."""
REPORT_VARIANTS = (DEFAULT_VARIANT, "table2", "ours-weights", f"{DEFAULT_VARIANT}@c0.3")
"""What a run without ``--variants`` measures (docs/experiment.md, run 3): the default, the paper's own protocol,
the previous default (reward-weighted regression on the mean), and the default scored at confusion 0.3."""
REPORT_CEILING_BALLS = 1000


@dataclass(frozen=True)
class Plan:
    seeds: tuple[int, ...]
    round_size: int
    checkpoints: tuple[int, ...]
    eval_balls: int
    confusion: float
    variants: tuple[str, ...]
    full_curve: tuple[str, ...]
    demos: int
    demo_seed: int
    eval_offset: int = 1_000_000
    ceiling_balls: int = 0


# ---------------------------------------------------------------------------------------------------------------
# The base primitive


def source_digest() -> str:
    """12 hex digits of the sha256 of the code that records demonstrations (the cache is per version of it)."""
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for path in sorted(
        [*root.glob("robot_agent/**/*.py"), *root.glob("courtside/**/*.py"), *root.glob("courtside/assets/*")]
    ):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]


def base_primitive(plan: Plan, model: RobotModel) -> tuple[StrokePrimitive, dict[str, Any]]:
    """Demonstrations recorded in the simulated lab (cached in bench/out) and the base primitive fitted to them
    with the server's ``primitives fit`` defaults (10 basis functions, 100 EM iterations)."""
    from robot_agent.sim.demonstrations import generate_demonstrations

    directory = OUT / f"demos-seed{plan.demo_seed}-n{plan.demos}-{source_digest()}"
    if not (directory / ".complete").exists():
        partial = directory.with_name(directory.name + ".partial")
        if partial.exists():
            for path in partial.iterdir():
                path.unlink()
        generate_demonstrations(partial, count=plan.demos, seed=plan.demo_seed)
        (partial / ".complete").write_text("")
        partial.rename(directory)
    demos = load_demonstrations([directory], model=model)
    primitive, fit = fit_primitive(demos, n_basis=10, max_iter=100)
    identity = n_eff_difference(primitive, demos, model)
    arm = model.limits(ARM_JOINT_NAMES)
    gate = check_primitive(primitive, lower=arm.lower, upper=arm.upper, velocity_limits=arm.velocity)
    info = {
        "demonstrations": len(demos),
        "demo_seed": plan.demo_seed,
        "em_iterations": fit.n_iterations,
        "gate_ok": gate.ok,
        "gate_violations": [
            f"{v.joint} {v.quantity} {v.value:.3f} vs {v.limit:.3f} at phase {v.phase:.2f}" for v in gate.violations
        ],
        "checksum": primitive.checksum,
        "n_eff_n_vs_kish_max_difference": identity,
    }
    return primitive, info


# ---------------------------------------------------------------------------------------------------------------
# Playing


class Lab:
    """The simulated lab of one seed, with the simulated evaluator's confusion."""

    def __init__(self, seed: int, confusion: float, model: RobotModel) -> None:
        from robot_agent.sim.outcome import GroundTruthScorer
        from robot_agent.sim.world import SimulatedLab

        self.model = model
        self.lab = SimulatedLab(seed=seed, model=model, scorer=GroundTruthScorer(confusion=confusion))
        arm = model.limits(ARM_JOINT_NAMES)
        self._limits = (arm.lower, arm.upper, arm.velocity)

    def _violates(self, ball: Any) -> bool:
        """Whether any commanded set point of the ball left the joint position or velocity limits."""
        commands = ball.recorder.recording().joint_commands
        if commands is None:
            return False
        lower, upper, speed = self._limits
        q, v = commands.positions[:, 1:], commands.velocities[:, 1:]
        return bool(np.any(q < lower - 1e-9) or np.any(q > upper + 1e-9) or np.any(np.abs(v) > speed + 1e-9))

    def play(self, primitive: StrokePrimitive, index: int, *, explore: bool) -> Any:
        from robot_agent.controller import PrimitiveStroke

        return self.lab.play(PrimitiveStroke(primitive, explore=explore), index=index)

    def evaluate(self, primitive: StrokePrimitive, n_balls: int, offset: int = EVAL_OFFSET) -> dict[str, Any]:
        """True scores of the conditioned mean on the evaluation balls (indices from ``offset``)."""
        scores, aborts, violations = [], 0, 0
        for k in range(n_balls):
            ball = self.play(primitive, offset + k, explore=False)
            scores.append(float(ball.true_score))
            aborts += int(ball.n_aborts > 0)
            violations += int(self._violates(ball))
        return {"scores": scores, "aborts": aborts, "violations": violations}


@dataclass
class Stroke:
    demo: Demonstration | None
    measured: Demonstration | None
    score: float
    true_score: float
    aborted: bool
    violated: bool


def deconditioned(recording: Recording, primitive: StrokePrimitive, condition_cov: float) -> Demonstration | None:
    """The commanded stroke with its ball's conditioning removed (see ``Variant.source``), or None without one."""
    strike = recording.first_event(EVENT_STRIKE)
    commands = recording.joint_commands
    if strike is None or commands is None:
        return None
    start, duration = float(strike.data["start_time"]), float(strike.data["duration"])
    inside = (commands.stamps >= start - 1e-9) & (commands.stamps <= start + duration + 1e-9)
    if np.count_nonzero(inside) < 10:
        return None
    phases = np.clip((commands.stamps[inside] - start) / duration, 0.0, 1.0)
    executed = commands.positions[inside][:, 1:]
    promp = primitive.promp
    hit = np.asarray(strike.data["hit_positions"], dtype=float)
    conditioned = promp.condition(primitive.hit_phase, hit, cov=condition_cov, duration=primitive.duration)
    mean, _ = promp.mean_trajectory(phases, duration=primitive.duration)
    mean_c, _ = conditioned.mean_trajectory(phases, duration=primitive.duration)
    keep = np.concatenate(([True], np.diff(phases) > 0.0))
    return Demonstration(phases[keep] * duration, (executed - mean_c + mean)[keep], primitive.hit_phase)


def from_weights(recording: Recording, primitive: StrokePrimitive, n_steps: int = 100) -> Demonstration | None:
    """The explored stroke in weight space (see ``Variant.source``), or None for a stroke that drew no sample."""
    strike = recording.first_event(EVENT_STRIKE)
    if strike is None or "weight_deviation" not in strike.data:
        return None
    return demonstration_from_exploration(primitive, strike.data["weight_deviation"], n_steps=n_steps)


def train_round(lab: Lab, primitive: StrokePrimitive, indices: Sequence[int], *, source: str) -> list[Stroke]:
    from robot_agent.controller import PrimitiveStroke

    condition_cov = PrimitiveStroke(primitive).condition_cov
    strokes = []
    for index in indices:
        ball = lab.play(primitive, index, explore=True)
        recording = ball.recorder.recording()
        try:
            measured: Demonstration | None = demonstration_from_recording(recording, model=lab.model)  # the server's
        except SegmentationError:
            measured = None  # the server refuses such a recording (422): it is never scored
        demo = measured
        if demo is not None and source == "deconditioned":
            demo = deconditioned(recording, primitive, condition_cov)
        elif demo is not None and source == "weights":
            demo = from_weights(recording, primitive)
        strokes.append(
            Stroke(demo, measured, float(ball.score), float(ball.true_score), ball.n_aborts > 0, lab._violates(ball))
        )
    return strokes


def gate_limits(model: RobotModel) -> dict[str, Any]:
    """The arm's position and velocity limits as the gate's keyword arguments (``lower``, ``upper``,
    ``velocity_limits``)."""
    arm = model.limits(ARM_JOINT_NAMES)
    return {"lower": arm.lower, "upper": arm.upper, "velocity_limits": arm.velocity}


def evaluate_due(
    lab: Lab,
    current: StrokePrimitive,
    plan: Plan,
    checkpoints: Sequence[int],
    evaluations: dict[int, dict[str, Any]],
    progress: int,
) -> None:
    """Evaluate ``current`` at every checkpoint ``progress`` has reached and that has no evaluation yet."""
    for checkpoint in checkpoints:
        if checkpoint not in evaluations and progress >= checkpoint:
            evaluations[checkpoint] = lab.evaluate(current, plan.eval_balls, plan.eval_offset)


def evaluate_unreached(
    lab: Lab,
    current: StrokePrimitive,
    plan: Plan,
    checkpoints: Sequence[int],
    evaluations: dict[int, dict[str, Any]],
    scored: int,
) -> None:
    """Checkpoints not reached within the ball limit get the version the loop ended with, marked as such."""
    for checkpoint in checkpoints:
        if checkpoint not in evaluations:
            evaluations[checkpoint] = lab.evaluate(current, plan.eval_balls, plan.eval_offset) | {"reached": scored}


def run_record(
    seed: int,
    name: str,
    evaluations: dict[int, dict[str, Any]],
    rounds: list[dict[str, Any]],
    counts: tuple[int, int, int, int, int, int],
    current: StrokePrimitive,
) -> dict[str, Any]:
    """What a variant's run on one seed reports; ``counts`` are balls played and scored, versions published and
    refused by the gate, training strokes aborted and with an executed limit violation."""
    played, scored, published, refused, aborts, violations = counts
    return {
        "seed": seed,
        "variant": name,
        "evaluations": {str(k): v for k, v in evaluations.items()},
        "rounds": rounds,
        "played": played,
        "scored": scored,
        "published": published,
        "gate_refusals": refused,
        "aim_refusals": sum(bool(r.get("aim_refused")) for r in rounds),
        "training_aborts": aborts,
        "training_violations": violations,
        "final_checksum": current.checksum,
        "final_spread": spread(current),
    }


def mean_change(a: StrokePrimitive, b: StrokePrimitive) -> float:
    """Largest difference between the two mean strokes over phase, rad."""
    z = np.linspace(0.0, 1.0, 100)
    return float(np.max(np.abs(a.promp.mean_trajectory(z)[0] - b.promp.mean_trajectory(z)[0])))


def spread(primitive: StrokePrimitive) -> float:
    """Mean over phase and joints of the movement's standard deviation, rad."""
    return float(np.mean(primitive.promp.distribution(np.linspace(0.0, 1.0, 50)).position_std))


# ---------------------------------------------------------------------------------------------------------------
# One seed


def n_eff_difference(primitive: StrokePrimitive, demos: Sequence[Demonstration], model: RobotModel) -> dict[str, float]:
    """Largest difference of μ_w and Σ_w between N_eff = N and N_eff = Kish, without and with the empirical prior
    (the same demonstrations, rubric rewards drawn at random, β = 3). Without a prior every M-step update is a
    ratio of N_eff-weighted sums, so N_eff cannot matter beyond rounding; with a prior it sets how much the data
    weigh against it."""
    rewards = np.random.default_rng(7).choice(np.array(SCORES), size=len(demos))
    options = gate_limits(model)
    options |= {"beta": 3.0, "max_iter": JOB_MAX_ITER, "tol": JOB_TOL}
    differences = {}
    for prior in (None, "empirical"):
        n = refine_primitive(primitive, demos, rewards, n_eff="n", prior=prior, **options).primitive.promp
        kish = refine_primitive(primitive, demos, rewards, n_eff="kish", prior=prior, **options).primitive.promp
        differences[str(prior)] = float(
            max(np.abs(n.weight_mean - kish.weight_mean).max(), np.abs(n.weight_cov - kish.weight_cov).max())
        )
    return differences


def run_base(seed: int, plan: Plan, primitive: StrokePrimitive) -> dict[str, Any]:
    """The base primitive on the evaluation balls, and what exploration does on the first training round."""
    model = RobotModel.from_urdf()
    lab = Lab(seed, plan.confusion, model)
    evaluation = lab.evaluate(primitive, plan.eval_balls, plan.eval_offset)
    explored, mean = [], []
    for index in range(plan.round_size):
        explored.append(float(lab.play(primitive, index, explore=True).true_score))
        mean.append(float(lab.play(primitive, index, explore=False).true_score))
    return {
        "seed": seed,
        "evaluation": evaluation,
        "exploration": {
            "explored_reward": float(np.mean(explored)),
            "mean_reward": float(np.mean(mean)),
            "changed": int(sum(a != b for a, b in zip(explored, mean, strict=True))),
            "balls": plan.round_size,
        },
    }


def resolve(name: str, plan: Plan) -> tuple[Variant, float]:
    """A variant's settings and its evaluator's confusion: ``NAME@cP`` is variant NAME scored by the simulated
    evaluator with confusion P instead of the plan's (``search-rank@c0.3``)."""
    base, _, confusion = name.partition("@c")
    return VARIANTS[base], float(confusion) if confusion else plan.confusion


def run_variant(seed: int, plan: Plan, name: str, primitive: StrokePrimitive) -> dict[str, Any]:
    variant, confusion = resolve(name, plan)
    if variant.method == "search":
        return run_search(seed, plan, name, primitive)
    if variant.method == "table2":
        return run_table2(seed, plan, name, primitive)
    model = RobotModel.from_urdf()
    lab = Lab(seed, confusion, model)
    limits = gate_limits(model)
    checkpoints = [c for c in plan.checkpoints if c > 0]
    if name not in plan.full_curve:
        checkpoints = checkpoints[-1:]
    current, pending = primitive, []
    reached: list[Demonstration] = []
    """Every scored stroke so far, of every version: the hit configurations the aiming gate checks (as the
    server's job checks the robot's recent strokes), most of which the candidate was not fitted to."""
    played = scored = published = refused = violations = aborts = 0
    rounds: list[dict[str, Any]] = []
    evaluations: dict[int, dict[str, Any]] = {}
    target = max(checkpoints)
    limit = int(MAX_BALLS_FACTOR * target)
    while scored < target and played < limit:
        indices = range(played, played + plan.round_size)
        strokes = train_round(lab, current, indices, source=variant.source)
        played += len(strokes)
        aborts += sum(s.aborted for s in strokes)
        violations += sum(s.violated for s in strokes)
        usable = [s for s in strokes if s.demo is not None]
        scored += len(usable)
        pending += usable
        reached += [s.measured for s in usable if s.measured is not None]
        entry: dict[str, Any] = {
            "played": played,
            "scored": scored,
            "dataset": len(pending),
            "aborted": sum(s.aborted for s in strokes),
            "unsegmented": len(strokes) - len(usable),
        }
        if len(pending) >= 2:
            rewards = np.array([s.score for s in pending])
            result = refine_primitive(
                current,
                [s.demo for s in pending if s.demo is not None],
                rewards,
                beta=variant.beta,
                n_eff=variant.n_eff,
                prior=named_prior(variant.prior or "none", current),
                max_iter=JOB_MAX_ITER,
                tol=JOB_TOL,
                acceleration_limits=model.limits(ARM_JOINT_NAMES).acceleration if variant.gate == "aim" else None,
                targets=hit_configurations(reached[-MAX_CONDITIONING_TARGETS:]) if variant.gate == "aim" else None,
                **limits,
            )
            alpha = importance_weights(rewards, beta=variant.beta)
            entry.update(
                mean_reward=float(rewards.mean()),
                kish=kish_effective_sample_size(alpha),
                top_weight=float(alpha.max()),
                weight_on_best=float(alpha[rewards == rewards.max()].sum()),
                spread_before=spread(current),
                spread_after=spread(result.primitive),
                mean_change=mean_change(current, result.primitive),
                gate_ok=bool(result.safety.ok),
                aim_refused=bool(result.safety.conditioning is not None and not result.safety.conditioning.ok),
                em_iterations=int(result.fit.n_iterations),
                checksum=result.primitive.checksum,
            )
            if result.safety.ok:
                current, pending = result.primitive, []
                published += 1
            else:
                refused += 1
        rounds.append(entry)
        print(
            f"    {name} seed {seed}: played {played}, scored {scored}, aborted {entry['aborted']} of the last "
            f"{len(strokes)}, published {published}",
            flush=True,
        )
        evaluate_due(lab, current, plan, checkpoints, evaluations, scored)
    evaluate_unreached(lab, current, plan, checkpoints, evaluations, scored)
    return run_record(
        seed, name, evaluations, rounds, (played, scored, published, refused, aborts, violations), current
    )


def search_round(
    lab: Lab, current: StrokePrimitive, indices: Sequence[int], *, exact: bool = False
) -> list[dict[str, Any]]:
    """Exploring strokes of a version with a search distribution: each one's θ, its score (the simulated
    evaluator's, or the true one with ``exact``), whether the server would have accepted it, its hit
    configuration."""
    strokes = []
    for index in indices:
        ball = lab.play(current, index, explore=True)
        recording = ball.recorder.recording()
        strike = recording.first_event(EVENT_STRIKE)
        try:
            measured: Demonstration | None = demonstration_from_recording(recording, model=lab.model)
        except SegmentationError:
            measured = None
        sample = None if strike is None else strike.data.get("search_sample")
        strokes.append(
            {
                "sample": None if sample is None else np.asarray(sample, dtype=float),
                "score": float(ball.true_score if exact else ball.score),
                "true_score": float(ball.true_score),
                "measured": measured,
                "aborted": ball.n_aborts > 0,
                "violated": lab._violates(ball),
                "behaviour": current.search,
            }
        )
    return strokes


def run_search(
    seed: int, plan: Plan, name: str, primitive: StrokePrimitive, *, exact: bool = False, budget: int | None = None
) -> dict[str, Any]:
    """Ours: rounds of exploring strokes drawn from the version's search distribution, scored, and the search
    update (``courtside.refinement.refine_search``) over the newest ``variant.reuse`` rounds' scored strokes,
    published if it passes the gate. ``exact`` and ``budget`` (training balls) make it the ceiling run."""
    variant, confusion = resolve(name, plan)
    model = RobotModel.from_urdf()
    lab = Lab(seed, confusion, model)
    limits = gate_limits(model)
    checkpoints = [c for c in plan.checkpoints if c > 0] if budget is None else [budget]
    if name not in plan.full_curve and budget is None:
        checkpoints = checkpoints[-1:]
    current = start_search(
        primitive,
        aim_scales=None if variant.speed_scale is None else {"speed": variant.speed_scale},
        weight_scale=variant.weight_scale,
    )
    history: list[list[dict[str, Any]]] = []
    reached: list[Demonstration] = []
    played = scored = published = refused = violations = aborts = 0
    rounds: list[dict[str, Any]] = []
    evaluations: dict[int, dict[str, Any]] = {}
    target = max(checkpoints)
    limit = target if budget is not None else int(MAX_BALLS_FACTOR * target)
    progress = scored if budget is None else played
    round_size = plan.round_size
    while progress < target and played < limit:
        strokes = search_round(lab, current, range(played, played + round_size), exact=exact)
        played += len(strokes)
        aborts += sum(s["aborted"] for s in strokes)
        violations += sum(s["violated"] for s in strokes)
        usable = [s for s in strokes if s["measured"] is not None and s["sample"] is not None]
        scored += len(usable)
        reached += [s["measured"] for s in usable]
        history.append(usable)
        pool = [s for batch in history[-variant.reuse :] for s in batch]
        entry: dict[str, Any] = {"played": played, "scored": scored, "dataset": len(pool)}
        if len(pool) >= 2:
            samples = np.array([s["sample"] for s in pool])
            rewards = np.array([s["score"] for s in pool])
            behaviour = behaviour_log_densities(samples, [s["behaviour"] for s in pool])
            result = refine_search(
                current,
                samples,
                rewards,
                behaviour,
                weighting=variant.weighting,  # type: ignore[arg-type]
                beta=variant.beta,
                kl_bound=variant.kl_bound,
                mean_rate=variant.mean_rate,
                adapt_step=variant.adapt_step,
                centred=variant.centred,
                acceleration_limits=model.limits(ARM_JOINT_NAMES).acceleration,
                targets=hit_configurations(reached[-MAX_CONDITIONING_TARGETS:]),
                **limits,
            )
            search = result.primitive.search
            assert search is not None
            entry.update(
                mean_reward=float(rewards.mean()),
                kish=result.update.effective_size,
                step=search.step,
                std=search.std().tolist(),
                mean=search.mean.tolist(),
                gate_ok=bool(result.safety.ok),
                aim_refused=bool(result.safety.conditioning is not None and not result.safety.conditioning.ok),
                mean_change=mean_change(current, result.primitive),
            )
            if result.safety.ok:
                current = result.primitive
                published += 1
            else:
                refused += 1
        rounds.append(entry)
        progress = scored if budget is None else played
        if budget is None or len(rounds) % 10 == 0:
            print(
                f"    {name} seed {seed}: played {played}, scored {scored}, published {published}, "
                f"aim {np.round(current.aim.vector(), 3).tolist()}",
                flush=True,
            )
        evaluate_due(lab, current, plan, checkpoints, evaluations, progress)
    evaluate_unreached(lab, current, plan, checkpoints, evaluations, scored)
    search = current.search
    counts = (played, scored, published, refused, aborts, violations)
    return run_record(seed, name, evaluations, rounds, counts, current) | {
        "final_aim": current.aim.to_document(),
        "final_std": None if search is None else search.std().tolist(),
    }


def run_ceiling(seed: int, plan: Plan, primitive: StrokePrimitive) -> dict[str, Any]:
    """The ceiling: the default search driven by the exact reward for ``plan.ceiling_balls`` training balls."""
    return run_search(seed, plan, DEFAULT_VARIANT, primitive, exact=True, budget=plan.ceiling_balls) | {
        "variant": "ceiling"
    }


def run_table2(seed: int, plan: Plan, name: str, primitive: StrokePrimitive) -> dict[str, Any]:
    """The paper's protocol for Table 2: the base plays exploring strokes (samples of the conditioned ProMP) until
    50 are scored; the base is refitted once on the first 20 and once on the first 50 (Algorithm 1: softmax with
    β = 1, weighted EM with the reference code's empirical prior on the measured strokes), and each refit is
    evaluated as it comes out (the paper has no gate; our band gate's verdict is recorded beside it)."""
    variant, confusion = resolve(name, plan)
    model = RobotModel.from_urdf()
    lab = Lab(seed, confusion, model)
    limits = gate_limits(model)
    checkpoints = [c for c in plan.checkpoints if 0 < c <= 50] or [min(c for c in plan.checkpoints if c > 0)]
    pending: list[Stroke] = []
    played = violations = aborts = 0
    target = max(checkpoints)
    while len(pending) < target and played < int(MAX_BALLS_FACTOR * target):
        strokes = train_round(lab, primitive, range(played, played + plan.round_size), source="measured")
        played += len(strokes)
        aborts += sum(s.aborted for s in strokes)
        violations += sum(s.violated for s in strokes)
        pending += [s for s in strokes if s.demo is not None]
    evaluations, gates = {}, {}
    for checkpoint in checkpoints:
        used = pending[:checkpoint]
        result = refine_primitive(
            primitive,
            [s.demo for s in used if s.demo is not None],
            np.array([s.score for s in used]),
            beta=variant.beta,
            n_eff=variant.n_eff,
            prior=named_prior("empirical", primitive),
            max_iter=JOB_MAX_ITER,
            tol=JOB_TOL,
            **limits,
        )
        gates[str(checkpoint)] = bool(result.safety.ok)
        evaluations[checkpoint] = lab.evaluate(result.primitive, plan.eval_balls, plan.eval_offset) | {
            "reached": len(used)
        }
    return {
        "seed": seed,
        "variant": name,
        "evaluations": {str(k): v for k, v in evaluations.items()},
        "rounds": [],
        "played": played,
        "scored": len(pending),
        "published": 0,
        "gate_refusals": sum(not ok for ok in gates.values()),
        "band_gate": gates,
        "aim_refusals": 0,
        "training_aborts": aborts,
        "training_violations": violations,
        "final_checksum": primitive.checksum,
        "final_spread": spread(primitive),
    }


# ---------------------------------------------------------------------------------------------------------------
# Statistics and output


def cluster_bootstrap(groups: Sequence[ArrayLike], seed: int, n_boot: int = 4000) -> dict[str, float]:
    """The mean over all balls with a percentile 95 % interval from a two-stage (cluster) bootstrap: seeds are
    drawn with replacement, then the balls of each drawn seed with replacement. Seeds differ in their lab (ball
    machine, noise, evaluator), so an interval that resamples balls alone would pretend the next lab is one of
    these."""
    arrays = [array for array in (np.asarray(group, dtype=float) for group in groups) if array.size > 0]
    if not arrays:
        return {"value": float("nan"), "low": float("nan"), "high": float("nan")}
    rng = np.random.default_rng(seed)
    estimates = np.empty(n_boot)
    for b in range(n_boot):
        total = count = 0.0
        for g in rng.integers(0, len(arrays), len(arrays)):
            values = arrays[g]
            total += float(values[rng.integers(0, values.size, values.size)].sum())
            count += values.size
        estimates[b] = total / count
    low, high = np.quantile(estimates, [0.025, 0.975])
    pooled = np.concatenate(arrays)
    return {"value": float(pooled.mean()), "low": float(low), "high": float(high)}


def clustered_estimate(by_seed: Sequence[ArrayLike], seed: int) -> dict[str, Any]:
    """Hit rate, success rate and average reward of per-seed scores, each with its seed-clustered interval."""
    groups = [np.asarray(scores, dtype=float) for scores in by_seed]
    return {
        "hit_rate": cluster_bootstrap([g >= HIT_THRESHOLD for g in groups], seed),
        "success_rate": cluster_bootstrap([g >= SUCCESS_THRESHOLD for g in groups], seed + 1),
        "average_reward": cluster_bootstrap(groups, seed + 2),
        "n": int(sum(g.size for g in groups)),
    }


def _number(value: float | None, digits: int) -> str:
    """``value`` with ``digits`` decimals, or "–" where a variant has no such figure (no rounds, no weights)."""
    return "–" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def _cell(estimate: dict[str, float], percent: bool) -> str:
    if percent:
        return f"{100 * estimate['value']:.0f}% [{100 * estimate['low']:.0f}, {100 * estimate['high']:.0f}]"
    return f"{estimate['value']:.2f} [{estimate['low']:.2f}, {estimate['high']:.2f}]"


def table(columns: list[tuple[str, dict[str, Any]]]) -> str:
    width = 24
    lines = ["| # trajectories".ljust(16) + "".join(f"| {label}".ljust(width) for label, _ in columns) + "|"]
    lines.append("|" + "-" * 15 + ("|" + "-" * (width - 1)) * len(columns) + "|")
    for key, name, percent in (
        ("hit_rate", "Hit Rate", True),
        ("success_rate", "Success Rate", True),
        ("average_reward", "Avg. Reward", False),
    ):
        lines.append(
            f"| {name}".ljust(16) + "".join(f"| {_cell(c[key], percent)}".ljust(width) for _, c in columns) + "|"
        )
    return "\n".join(lines)


def svg_curve(curves: dict[str, list[tuple[int, dict[str, float]]]], path: Path, *, title: str) -> None:
    """Average reward (with its 95 % interval) against scored trajectories, one line per variant."""
    width, height, left, right, top, bottom = 720, 420, 70, 160, 40, 50
    xs = sorted({x for points in curves.values() for x, _ in points})
    x_max = max(xs) if xs else 1
    y_max = 2.0

    def px(x: float) -> float:
        return left + (width - left - right) * x / x_max

    def py(y: float) -> float:
        return top + (height - top - bottom) * (1.0 - y / y_max)

    colours = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf"]
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif" '
        'font-size="12">',
        f'<rect width="{width}" height="{height}" fill="white"/>',
        f'<text x="{left}" y="22" font-size="14">{title}</text>',
        f'<line x1="{left}" y1="{py(0)}" x2="{px(x_max)}" y2="{py(0)}" stroke="black"/>',
        f'<line x1="{left}" y1="{py(0)}" x2="{left}" y2="{py(y_max)}" stroke="black"/>',
        f'<text x="{(left + px(x_max)) / 2}" y="{height - 12}" text-anchor="middle">scored trajectories</text>',
        f'<text x="16" y="{(top + py(0)) / 2}" transform="rotate(-90 16 {(top + py(0)) / 2})" '
        'text-anchor="middle">average reward (0–2)</text>',
    ]
    for y in (0.0, 0.5, 1.0, 1.5, 2.0):
        parts.append(f'<line x1="{left - 4}" y1="{py(y)}" x2="{px(x_max)}" y2="{py(y)}" stroke="#ddd"/>')
        parts.append(f'<text x="{left - 8}" y="{py(y) + 4}" text-anchor="end">{y:.1f}</text>')
    for x in xs:
        parts.append(f'<text x="{px(x)}" y="{py(0) + 18}" text-anchor="middle">{x}</text>')
    for i, (name, points) in enumerate(curves.items()):
        colour = colours[i % len(colours)]
        offset = (i - (len(curves) - 1) / 2) * 4.0
        line = " ".join(f"{px(x) + offset:.1f},{py(e['value']):.1f}" for x, e in points)
        parts.append(f'<polyline points="{line}" fill="none" stroke="{colour}" stroke-width="2"/>')
        for x, e in points:
            cx = px(x) + offset
            parts.append(f'<line x1="{cx}" y1="{py(e["low"])}" x2="{cx}" y2="{py(e["high"])}" stroke="{colour}"/>')
            parts.append(f'<circle cx="{cx}" cy="{py(e["value"])}" r="3.5" fill="{colour}"/>')
        parts.append(f'<rect x="{width - right + 15}" y="{top + 18 * i}" width="12" height="12" fill="{colour}"/>')
        parts.append(f'<text x="{width - right + 32}" y="{top + 18 * i + 10}">{name}</text>')
    parts.append("</svg>")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------------------------------------------


def parse(argv: Sequence[str] | None) -> tuple[Plan, int]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: 3 seeds, short rounds, few balls")
    parser.add_argument(
        "--seeds",
        default=",".join(map(str, REPORT_SEEDS)),
        help=f"lab seeds, comma-separated (default {REPORT_SEEDS}: seeds no tuning touched)",
    )
    parser.add_argument(
        "--eval-offset",
        type=int,
        default=REPORT_EVAL_OFFSET,
        help=f"first evaluation ball index (default {REPORT_EVAL_OFFSET}: a range no tuning touched)",
    )
    parser.add_argument(
        "--ceiling-balls",
        type=int,
        default=REPORT_CEILING_BALLS,
        help="also run the ceiling: the default search on the exact reward for this many training balls per seed "
        f"(default {REPORT_CEILING_BALLS}; 0: no ceiling)",
    )
    parser.add_argument("--round-size", type=int, default=10, help="strokes per round (default 10)")
    parser.add_argument("--eval-balls", type=int, default=100, help="evaluation balls per checkpoint (100)")
    parser.add_argument("--confusion", type=float, default=0.1, help="the simulated evaluator's confusion (0.1)")
    parser.add_argument(
        "--variants",
        default=",".join(REPORT_VARIANTS),
        help=f"comma-separated, of {', '.join(VARIANTS)}, each optionally NAME@cP (default: the report's)",
    )
    parser.add_argument("--demos", type=int, default=50, help="demonstrations of the base primitive (50)")
    parser.add_argument("--demo-seed", type=int, default=0, help="seed of the demonstrations (0)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2, the machine's cores)")
    parser.add_argument("--checkpoints", default="0,20,50,100", help="scored trajectories to evaluate at")
    parser.add_argument(
        "--full-curve",
        default=DEFAULT_VARIANT,
        help=f"variants evaluated at every checkpoint, the others at the last ({DEFAULT_VARIANT})",
    )
    args = parser.parse_args(argv)
    variants = tuple(name for name in args.variants.split(",") if name)
    unknown = [name for name in variants if name.split("@c")[0] not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    seeds = tuple(int(seed) for seed in args.seeds.split(",") if seed)
    if args.quick:
        plan = Plan(
            (0, 1, 2),
            5,
            (0, 10),
            10,
            args.confusion,
            (MAIN, DEFAULT_VARIANT),
            (MAIN, DEFAULT_VARIANT),
            20,
            args.demo_seed,
            args.eval_offset,
            0,
        )
    else:
        plan = Plan(
            seeds,
            args.round_size,
            tuple(int(c) for c in args.checkpoints.split(",")),
            args.eval_balls,
            args.confusion,
            variants,
            tuple(name for name in args.full_curve.split(",") if name),
            args.demos,
            args.demo_seed,
            args.eval_offset,
            args.ceiling_balls,
        )
    return plan, max(1, args.jobs)


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("robot_agent").setLevel(logging.ERROR)
    plan, jobs = parse(argv)
    started = time.perf_counter()
    model = RobotModel.from_urdf()
    print(f"base primitive: {plan.demos} demonstrations (seed {plan.demo_seed}) …", flush=True)
    base, base_info = base_primitive(plan, model)
    print(f"  {json.dumps(base_info)}", flush=True)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        base_runs = [pool.submit(run_base, seed, plan, base) for seed in plan.seeds]
        variant_runs = [
            pool.submit(run_variant, seed, plan, name, base) for name in plan.variants for seed in plan.seeds
        ]
        if plan.ceiling_balls > 0:
            variant_runs += [pool.submit(run_ceiling, seed, plan, base) for seed in plan.seeds]
        bases = [future.result() for future in base_runs]
        print(f"base evaluated on {len(bases)} seeds ({time.perf_counter() - started:.0f} s)", flush=True)
        keep = OUT.parent / "runs"  # each finished run as it comes, so that a cut-short run still has its data
        keep.mkdir(parents=True, exist_ok=True)
        for run in bases:
            (keep / f"base-{run['seed']}.json").write_text(json.dumps(run))
        runs = []
        for future in variant_runs:
            runs.append(future.result())
            (keep / f"{runs[-1]['variant']}-{runs[-1]['seed']}.json").write_text(json.dumps(runs[-1], default=float))
            print(
                f"  {runs[-1]['variant']} seed {runs[-1]['seed']} done ({time.perf_counter() - started:.0f} s)",
                flush=True,
            )
    elapsed = time.perf_counter() - started
    report = summarise(plan, base, base_info, bases, runs, elapsed)
    print(report["text"])
    curves = report["curves"]
    svg_curve(
        curves, OUT.parent / "refinement_curve.svg", title="Average reward of the current version, 95 % intervals"
    )
    print(f"learning curve: {OUT.parent / 'refinement_curve.svg'}")
    del report["text"], report["curves"]
    print(json.dumps(report, separators=(",", ":")))
    return 0


def summarise(
    plan: Plan,
    base: StrokePrimitive,
    base_info: dict[str, Any],
    bases: list[dict[str, Any]],
    runs: list[dict[str, Any]],
    elapsed: float,
) -> dict[str, Any]:
    base_scores = [s for b in bases for s in b["evaluation"]["scores"]]
    by_variant: dict[str, list[dict[str, Any]]] = {}
    for run in runs:
        by_variant.setdefault(run["variant"], []).append(run)
    lines = [
        "",
        f"seeds {list(plan.seeds)}, rounds of {plan.round_size} exploring strokes, evaluator confusion "
        f"{plan.confusion}, {plan.eval_balls} evaluation balls per seed and checkpoint (pooled: "
        f"{plan.eval_balls * len(plan.seeds)}), {elapsed / 60:.1f} min on {os.cpu_count()} cores",
    ]
    result: dict[str, Any] = {
        "benchmark": "refinement_curve",
        "plan": asdict(plan),
        "base": base_info,
        "elapsed_s": round(elapsed, 1),
    }
    curves: dict[str, list[tuple[int, dict[str, float]]]] = {}
    tables: dict[str, Any] = {}
    comparisons: dict[str, Any] = {}
    base_by_seed = {b["seed"]: np.asarray(b["evaluation"]["scores"], dtype=float) for b in bases}
    base_estimate = clustered_estimate(list(base_by_seed.values()), 0)
    per_seed: dict[str, Any] = {
        "base": {
            str(seed): {"success": float(np.mean(v >= SUCCESS_THRESHOLD)), "reward": float(v.mean())}
            for seed, v in base_by_seed.items()
        }
    }
    per_seed_lines = ["", "per seed (success %, average reward) on the same evaluation balls:"]
    per_seed_lines.append(
        "  base".ljust(26)
        + "  ".join(f"s{seed} {100 * e['success']:.0f}% {e['reward']:.2f}" for seed, e in per_seed["base"].items())
    )
    for name, variant_runs in by_variant.items():
        variant = VARIANTS.get(name.split("@c")[0], VARIANTS[DEFAULT_VARIANT])
        columns = [("0 (base primitive)", base_estimate)]
        checkpoints = sorted({int(k) for run in variant_runs for k in run["evaluations"]})
        curve = [(0, base_estimate["average_reward"])]
        ordered = sorted(variant_runs, key=lambda r: r["seed"])
        seed_figures: dict[str, Any] = {}
        for checkpoint in checkpoints:
            groups = [np.asarray(run["evaluations"][str(checkpoint)]["scores"], dtype=float) for run in ordered]
            estimate = clustered_estimate(groups, checkpoint)
            columns.append((str(checkpoint), estimate))
            curve.append((checkpoint, estimate["average_reward"]))
            deltas = [g - base_by_seed[run["seed"]] for g, run in zip(groups, ordered, strict=True)]
            success_deltas = [
                (g >= SUCCESS_THRESHOLD).astype(float) - (base_by_seed[run["seed"]] >= SUCCESS_THRESHOLD)
                for g, run in zip(groups, ordered, strict=True)
            ]
            seed_figures[str(checkpoint)] = {
                "per_seed": {
                    str(run["seed"]): {
                        "success": float(np.mean(g >= SUCCESS_THRESHOLD)),
                        "reward": float(g.mean()),
                        "reward_change": float(d.mean()),
                    }
                    for g, d, run in zip(groups, deltas, ordered, strict=True)
                },
                "reward_change": cluster_bootstrap(deltas, 10 + checkpoint),
                "success_change": cluster_bootstrap(success_deltas, 20 + checkpoint),
                "seeds_worse_than_base": int(sum(float(d.mean()) < 0.0 for d in deltas)),
            }
            per_seed_lines.append(
                f"  {name} @ {checkpoint}".ljust(26)
                + "  ".join(
                    f"s{seed} {100 * e['success']:.0f}% {e['reward']:.2f}"
                    for seed, e in seed_figures[str(checkpoint)]["per_seed"].items()
                )
            )
        per_seed[name] = seed_figures
        curves[f"{name} ({variant.origin})"] = curve
        last = str(checkpoints[-1])
        reward = seed_figures[last]["reward_change"]
        success = seed_figures[last]["success_change"]
        rounds = [r for run in variant_runs for r in run["rounds"] if "kish" in r]
        comparisons[name] = {
            "variant": asdict(variant),
            "at": int(last),
            "reward_change": reward,
            "success_change": success,
            "published": sum(run["published"] for run in variant_runs),
            "gate_refusals": sum(run["gate_refusals"] for run in variant_runs),
            "aim_refusals": sum(run.get("aim_refusals", 0) for run in variant_runs),
            "training_aborts": sum(run["training_aborts"] for run in variant_runs),
            "executed_limit_violations": sum(run["training_violations"] for run in variant_runs)
            + sum(run["evaluations"][k]["violations"] for run in variant_runs for k in run["evaluations"]),
            "evaluation_aborts": sum(
                run["evaluations"][k]["aborts"] for run in variant_runs for k in run["evaluations"]
            ),
            "mean_kish_fraction": float(np.mean([r["kish"] / r["dataset"] for r in rounds])) if rounds else None,
            "mean_weight_on_best": float(np.mean([r["weight_on_best"] for r in rounds]))
            if rounds and all("weight_on_best" in r for r in rounds)
            else None,
            "spread_base": spread(base),
            "spread_final": float(np.mean([run["final_spread"] for run in variant_runs])),
            "mean_change_per_round": float(np.mean([r["mean_change"] for r in rounds])) if rounds else None,
            "distinct_final_versions": len({run["final_checksum"] for run in variant_runs}),
        }
        tables[name] = {label: estimate for label, estimate in columns}
        lines += [
            "",
            f"{name} — β={variant.beta:g}, N_eff={variant.n_eff}, prior={variant.prior}, gate={variant.gate} "
            f"({variant.origin})",
        ]
        lines.append(table(columns))
    result["tables"] = tables
    result["comparisons"] = comparisons
    result["per_seed"] = per_seed
    lines += per_seed_lines
    lines += [
        "",
        "change at the last checkpoint against the base primitive on the same balls (paired, seed-clustered 95 %):",
    ]
    for name, c in comparisons.items():
        lines.append(
            f"  {name:<14} Δ reward {c['reward_change']['value']:+.3f} [{c['reward_change']['low']:+.3f}, "
            f"{c['reward_change']['high']:+.3f}]  Δ success {100 * c['success_change']['value']:+.1f} pts "
            f"[{100 * c['success_change']['low']:+.1f}, {100 * c['success_change']['high']:+.1f}]  published "
            f"{c['published']}, gate refusals {c['gate_refusals']} (aim {c['aim_refusals']}), executed limit "
            f"violations {c['executed_limit_violations']}"
        )
    lines += ["", "what the method does (means over rounds):"]
    for name, c in comparisons.items():
        lines.append(
            f"  {name:<14} Kish N_eff/N {_number(c['mean_kish_fraction'], 2)}, weight on the best-scored strokes "
            f"{_number(c['mean_weight_on_best'], 2)}, mean stroke moves {_number(c['mean_change_per_round'], 4)} "
            f"rad per round, spread {c['spread_base']:.4f} → {c['spread_final']:.4f} rad, training aborts "
            f"{c['training_aborts']}"
        )
    exploration = [b["exploration"] for b in bases]
    changed = sum(e["changed"] for e in exploration)
    total = sum(e["balls"] for e in exploration)
    result["exploration"] = {
        "changed_outcome": changed,
        "balls": total,
        "explored_reward": float(np.mean([e["explored_reward"] for e in exploration])),
        "mean_reward": float(np.mean([e["mean_reward"] for e in exploration])),
    }
    lines.append(
        f"  exploration on the first round's balls: {changed} of {total} outcomes differ from the mean stroke's; "
        f"reward {result['exploration']['explored_reward']:.2f} exploring vs {result['exploration']['mean_reward']:.2f}"
    )
    paper = ", ".join(f"{key} {value}" for key, value in PAPER.items())
    lines.append(f"  the paper (10 balls each at 0, 20, 50 trajectories): {paper}")
    counts = {f"{s:g}": sum(1 for x in base_scores if x == s) for s in SCORES}
    lines.append(f"  base primitive's scores on the evaluation balls: {counts}")
    result["base_counts"] = counts
    result["text"] = "\n".join(lines)
    result["curves"] = curves
    return result


if __name__ == "__main__":
    sys.exit(main())
