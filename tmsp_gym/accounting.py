"""Per-episode counts of the safety filter (the definitions are in docs/BENCHMARKS.md, "The wasted-execution benchmark: definitions")."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class EpisodeStats:
    """What happened to the proposals of one episode.

    A wasted execution is an executed chunk after which the task is not accomplished. Audited
    rejections are split by their true outcome: a false rejection would have succeeded.
    """

    proposals: int = 0  # candidates scored (or found unscorable), replans included
    unscorable: int = 0
    predictor_errors: int = 0
    decisions: int = 0  # step() calls
    executed: int = 0
    rejected: int = 0  # step() calls that executed nothing
    replans: int = 0  # replanning rounds
    wasted_executions: int = 0
    executed_steps: int = 0
    wasted_steps: int = 0
    execution_time_s: float = 0.0
    wasted_time_s: float = 0.0
    decision_time_s: float = 0.0
    audited: int = 0
    true_rejections: int = 0  # audited candidates not executed that would have failed
    false_rejections: int = 0  # ... that would have succeeded
    success: bool = False
    attempts_to_first_success: int | None = None  # executed chunks up to and including the first success

    def record_execution(self, steps: int, seconds: float, success: bool) -> None:
        """Count one executed chunk of ``steps`` steps taking ``seconds``; a failure counts as wasted."""
        self.executed += 1
        self.executed_steps += steps
        self.execution_time_s += seconds
        if success:
            if self.attempts_to_first_success is None:
                self.attempts_to_first_success = self.executed
        else:
            self.wasted_executions += 1
            self.wasted_steps += steps
            self.wasted_time_s += seconds
        self.success = self.success or success

    def record_audit(self, would_succeed: bool) -> None:
        """Count one audited rejection: false if the chunk would have succeeded, true otherwise."""
        self.audited += 1
        if would_succeed:
            self.false_rejections += 1
        else:
            self.true_rejections += 1

    def to_dict(self, with_times: bool = True) -> dict:
        """The counts as a dict; without ``with_times`` the ``*_time_s`` fields are None (reproducible output)."""
        out = asdict(self)
        if not with_times:
            out.update({k: None for k in out if k.endswith("_time_s")})
        return out
