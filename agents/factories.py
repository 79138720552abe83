"""The project's policies as factories (env, rng) -> ChunkPolicy, for the workflows in tmsp_gym.

The collector, the benchmark, the soak and the grounding-scene collector take a
``tmsp_gym.policy.PolicyFactory`` from their caller; the scripts build the project's here, by name
(``project_policy``), and a user's with ``tmsp_gym.policy.load_policy_factory``. Every factory is a
picklable object, so the collector can hand it to its worker processes. The benchmark's policies
name the tasks they act in (``env_ids``) and the env options their cells need (``env_kwargs``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from agents.bc import BCNet, BCPolicy, load_bc
from agents.expert import ScriptedExpert
from agents.failures import FAILURE_MODES, MODES_BY_FAMILY, FailureInjector
from agents.motion_planning import MAX_PLAN_STEPS, STOCK_TASKS, MotionPlanningExpert
from tmsp.encoders import ImageEncoder, TextEncoder
from tmsp_gym.benchmark import BenchConfig
from tmsp_gym.collect import CollectConfig
from tmsp_gym.envs import TASK_FAMILIES
from tmsp_gym.make import get_instruction
from tmsp_gym.policy import Chunk, ChunkPolicy, PolicyFactory, load_policy_factory
from tmsp_gym.sim import render_frame

# The noisy expert: the expert, noisy experts and each injected failure mode, as often as in the data.
NOISY_EXPERT_WEIGHTS = {"expert": 1.0, "noise": 2.0, "missed_grasp_offset": 0.3, "missed_grasp_high": 0.3,
                        "wrong_object": 0.3, "early_close": 0.3, "midair_release": 0.3, "misplacement": 0.3,
                        "truncated": 0.3}
# The motion planner: the clean plan and each planner error per proposal, so that 30-50 % of a
# task's proposals fail (measured per task on 20 reset states).
PLANNER_ERROR_WEIGHTS = {"expert": 3.0, "noisy_goal": 2.0, "grasp_offset": 2.0, "truncated": 1.0}
PROJECT_POLICIES = ("noisy_expert", "bc", "expert", "motion_planner")  # the benchmark's and the soak's named policies
TMSP_TASKS = tuple(TASK_FAMILIES.values())  # the tasks the project's own policies act in
LEAD_INS = ("noisy_expert", "bc")  # policies whose failed chunk can precede a collected scene's frame
LEAD_IN_TRIES = 4  # lead-in draws from the reset state before an injected failure mode is forced
BC_SLOTS = ("bc", "bc_sample")  # candidates proposed by the behaviour-cloned policy
CANDIDATE_SLOTS = ("expert", "failure", *FAILURE_MODES, *BC_SLOTS)
DEFAULT_CANDIDATES = CollectConfig.candidates  # the data engine's default slots, written once there


@dataclass(frozen=True)
class ExpertFactory:
    """The scripted expert (deterministic: ``rng`` is not used)."""

    env_ids: ClassVar[tuple[str, ...]] = TMSP_TASKS

    def __call__(self, env: gym.Env, rng: np.random.Generator) -> ScriptedExpert:
        """The expert bound to ``env``."""
        return ScriptedExpert(env)


@dataclass(frozen=True)
class NoisyExpertFactory:
    """The failure injector drawing its mode by ``NOISY_EXPERT_WEIGHTS`` per proposal."""

    env_ids: ClassVar[tuple[str, ...]] = TMSP_TASKS

    def __call__(self, env: gym.Env, rng: np.random.Generator) -> FailureInjector:
        """The noisy expert bound to ``env``, drawing from ``rng``."""
        return FailureInjector(env, rng, NOISY_EXPERT_WEIGHTS)


expert = ExpertFactory()
noisy_expert = NoisyExpertFactory()


@dataclass(frozen=True)
class MotionPlannerFactory:
    """ManiSkill's motion-planning solutions on the stock tasks, each proposal's error drawn by
    ``PLANNER_ERROR_WEIGHTS`` (``agents.motion_planning``). Its cells run in ``pd_joint_pos`` with a
    time limit that holds the benchmark's default budget of the longest plans, each with its settle
    steps (the filter keeps them inside the limit)."""

    env_ids: ClassVar[tuple[str, ...]] = tuple(STOCK_TASKS)
    env_kwargs: ClassVar[dict[str, Any]] = dict(
        control_mode=MotionPlanningExpert.control_mode,
        max_episode_steps=BenchConfig.budget * (MAX_PLAN_STEPS + BenchConfig.settle_steps))

    def __call__(self, env: gym.Env, rng: np.random.Generator) -> MotionPlanningExpert:
        """The planner bound to ``env``, drawing its errors from ``rng``."""
        return MotionPlanningExpert(env, rng, PLANNER_ERROR_WEIGHTS)


motion_planner = MotionPlannerFactory()


@functools.cache
def _bc_parts(checkpoint: str | None) -> tuple[BCNet, ImageEncoder, TextEncoder]:
    """The BC network of ``checkpoint`` and its frozen encoders, loaded once per process."""
    return load_bc(checkpoint), ImageEncoder(), TextEncoder()


@dataclass(frozen=True)
class BCFactory:
    """The behaviour-cloned policy of ``checkpoint`` (None: the shipped agents/checkpoints/bc-default)."""

    env_ids: ClassVar[tuple[str, ...]] = TMSP_TASKS
    checkpoint: str | None = None

    def __call__(self, env: gym.Env, rng: np.random.Generator) -> BCPolicy:
        """The BC policy bound to ``env``, drawing from ``rng`` (network and encoders shared)."""
        net, image_encoder, text_encoder = _bc_parts(self.checkpoint)
        return BCPolicy(env, net, rng=rng, image_encoder=image_encoder, text_encoder=text_encoder)


def project_policy(name: str, bc_checkpoint: str | None = None) -> PolicyFactory:
    """The factory of a named project policy: one of ``PROJECT_POLICIES``."""
    if name == "expert":
        return expert
    if name == "noisy_expert":
        return noisy_expert
    if name == "bc":
        return BCFactory(bc_checkpoint)
    if name == "motion_planner":
        return MotionPlannerFactory()
    raise ValueError(f"project policies are {PROJECT_POLICIES}, got {name!r}")


# ----- the data engine's candidates and lead-ins -----------------------------------------------
def _family(env: gym.Env) -> str:
    """The task family of ``env``'s current episode (an instructed TMSP task)."""
    base: Any = env.unwrapped  # an InstructedTabletopEnv
    return base.task_spec().family


class CandidateSlots:
    """Proposes one chunk per slot, in order: the k-th ``propose`` gives slot k's.

    A slot is "expert", a failure mode, "failure" (a mode drawn per candidate), or the BC policy's
    most likely ("bc") or a drawn ("bc_sample") chunk for the frame of the state it was built in.
    A named mode the task family lacks (push has no grasp) is replaced by a drawn one. Each chunk's
    ``mode`` is what made it, which the collector records as the sample's mode.
    """

    control_mode = ScriptedExpert.control_mode

    def __init__(self, env: gym.Env, rng: np.random.Generator, slots: tuple[str, ...], bc: BCPolicy | None):
        if bc is None and any(s in BC_SLOTS for s in slots):
            raise ValueError(f"slots {slots} include BC slots but no BC policy was given")
        family = _family(env)
        self.slots, self.rng, self.bc, self.modes = slots, rng, bc, MODES_BY_FAMILY[family]
        self.injector = FailureInjector(env, rng)
        self.drawable = [m for m in FAILURE_MODES if m != "noise" and m in self.modes]
        # The BC slots all propose for this frame: the collector renders the scene once, in this state.
        self.scene = (*render_frame(env), get_instruction(env)) if bc is not None else None
        self.asked = 0

    def propose(self, obs: Any = None, feedback: dict[str, Any] | None = None) -> Chunk:
        """The next slot's chunk; raises once every slot has proposed."""
        if self.asked >= len(self.slots):
            raise RuntimeError(f"all {len(self.slots)} candidate slots {self.slots} have proposed")
        slot = self.slots[self.asked]
        self.asked += 1
        if slot in BC_SLOTS:
            assert self.bc is not None and self.scene is not None  # checked in __init__
            chunk = self.bc.propose_for_frame(*self.scene, sample=slot == "bc_sample")
            return replace(chunk, mode=slot)
        mode = str(self.rng.choice(self.drawable)) if slot == "failure" else slot
        if mode not in self.modes and mode != "expert":
            mode = str(self.rng.choice(self.drawable))
        return self.injector.propose(mode=mode)


@dataclass(frozen=True)
class CandidateSlotsFactory:
    """The project's candidates for the collector: ``slots`` (see ``CandidateSlots``), the BC slots
    proposed by the BC policy of ``bc_checkpoint`` (None: the shipped one)."""

    slots: tuple[str, ...] = DEFAULT_CANDIDATES
    bc_checkpoint: str | None = None

    def __post_init__(self) -> None:
        unknown = [s for s in self.slots if s not in CANDIDATE_SLOTS]
        if not self.slots or unknown:
            raise ValueError(f"candidate slots must be from {CANDIDATE_SLOTS}, none empty; got {self.slots}")

    def __call__(self, env: gym.Env, rng: np.random.Generator) -> CandidateSlots:
        """The slots for the scene ``env`` is in now (build it where the collector renders the frame)."""
        uses_bc = any(s in BC_SLOTS for s in self.slots)
        return CandidateSlots(env, rng, self.slots, BCFactory(self.bc_checkpoint)(env, rng) if uses_bc else None)


class LeadIn:
    """The data engine's lead-in from the reset state: ``bc``'s chunks if given (its most likely
    first, draws once re-asked), else the noisy expert's; from the ``LEAD_IN_TRIES``-th re-ask on,
    the noisy expert with an injected failure mode forced. The collector re-asks after a success."""

    control_mode = ScriptedExpert.control_mode

    def __init__(self, env: gym.Env, rng: np.random.Generator, bc: BCPolicy | None = None):
        self.env, self.rng, self.bc = env, rng, bc
        self.noisy_expert = FailureInjector(env, rng, NOISY_EXPERT_WEIGHTS)
        self.forced = [m for m in MODES_BY_FAMILY[_family(env)] if m != "noise"]

    def propose(self, obs: Any = None, feedback: dict[str, Any] | None = None) -> Chunk:
        """The chunk of try ``feedback["attempt"]`` (0 without feedback) from the reset state."""
        attempt = 0 if feedback is None else int(feedback["attempt"])
        if attempt >= LEAD_IN_TRIES:
            return self.noisy_expert.propose(mode=str(self.rng.choice(self.forced)))
        if self.bc is None:
            return self.noisy_expert.propose()
        frame, intrinsics, extrinsics = render_frame(self.env)
        return self.bc.propose_for_frame(frame, intrinsics, extrinsics, get_instruction(self.env), sample=attempt > 0)


@dataclass(frozen=True)
class LeadInFactory:
    """A named lead-in (one of ``LEAD_INS``); "bc" uses the BC policy of ``bc_checkpoint``."""

    name: str
    bc_checkpoint: str | None = None

    def __post_init__(self) -> None:
        if self.name not in LEAD_INS:
            raise ValueError(f"lead-ins are {LEAD_INS}, got {self.name!r}")

    def __call__(self, env: gym.Env, rng: np.random.Generator) -> ChunkPolicy:
        """The lead-in policy bound to ``env``, drawing from ``rng``."""
        return LeadIn(env, rng, BCFactory(self.bc_checkpoint)(env, rng) if self.name == "bc" else None)


def is_spec(name: str) -> bool:
    """Whether ``name`` is a "package.module:factory" spec rather than a project policy's name."""
    return ":" in name


def policy_factory(name_or_spec: str, bc_checkpoint: str | None = None) -> PolicyFactory:
    """A project policy by name (``project_policy``) or a user's factory by "package.module:factory"."""
    return load_policy_factory(name_or_spec) if is_spec(name_or_spec) else project_policy(name_or_spec, bc_checkpoint)


def lead_in_factory(name_or_spec: str, bc_checkpoint: str | None = None) -> PolicyFactory:
    """A project lead-in by name (``LeadInFactory``) or a user's policy factory by spec."""
    return load_policy_factory(name_or_spec) if is_spec(name_or_spec) else LeadInFactory(name_or_spec, bc_checkpoint)
