"""The paper's metrics (PAPER.md), without the official code's bugs (notes/unilcd.md), and the
books they are computed from.

They live on the car's side because the car keeps them too: a run on the car, on the twin through
its buses, and ``sim run`` all count decisions, energy and time with ``DecisionBook`` and score
episodes with ``episode_metrics``.

- RC is progress along the route / route length (the official code never advanced its index).
- Per-metre figures divide by the distance actually driven (the official code summed distances
  to the nearest waypoint); the distance is floored at ``MIN_DISTANCE_M`` so that a car that never
  moves gets a finite, very bad rate instead of a division by zero.
- Route deviation RD is the largest lateral distance from the route during the episode.
- N_E = m_e * N, with m_e the cost of a cloud step with the run's payload, so cloud-only ENS is 0
  exactly as in the paper and ENS <= (1 - E_local / m_e) * NS for any router.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

from onboard.score.energy import EnergyModel
from onboard.types import Command

NOMINAL_LOCAL_S = 0.010  # modelled time of one local decision in simulated time

P_I = 0.5
P_RD_PENALTY = 0.8
RD_THRESHOLD_M = 1.5
MIN_DISTANCE_M = 1.0


@dataclass(frozen=True)
class EpisodeStats:
    """Raw counts of one episode, as the runner accumulates them."""

    route_length_m: float
    progress_m: float
    distance_m: float
    collisions: int
    max_deviation_m: float
    success: bool
    n_local: int
    n_cloud: int
    energy_J: float
    max_step_J: float
    decision_s: float  # summed per-step model + communication time (for FPS)


@dataclass(frozen=True)
class EpisodeMetrics:
    RC: float
    SR: float
    infractions_per_m: float
    NS: float
    energy_J_per_m: float
    ENS: float
    fps: float
    cloud_fraction: float


def route_completion(progress_m: float, route_length_m: float) -> float:
    if route_length_m <= 0:
        raise ValueError("route length must be positive")
    return 100.0 * min(max(progress_m / route_length_m, 0.0), 1.0)


def navigation_score(rc: float, infractions_per_m: float, max_deviation_m: float) -> float:
    p_rd = P_RD_PENALTY if max_deviation_m > RD_THRESHOLD_M else 1.0
    return rc * P_I**infractions_per_m * p_rd


def energy_penalty(energy_J: float, max_step_J: float, steps: int) -> float:
    """P_E = 1 - Energy / N_E with N_E = m_e * N; clipped to [0, 1]."""
    if steps == 0:
        return 1.0
    return min(max(1.0 - energy_J / (max_step_J * steps), 0.0), 1.0)


def episode_metrics(s: EpisodeStats) -> EpisodeMetrics:
    steps = s.n_local + s.n_cloud
    distance = max(s.distance_m, MIN_DISTANCE_M)
    rc = route_completion(s.progress_m, s.route_length_m)
    ic = s.collisions / distance
    ns = navigation_score(rc, ic, s.max_deviation_m)
    return EpisodeMetrics(
        RC=rc,
        SR=100.0 if s.success else 0.0,
        infractions_per_m=ic,
        NS=ns,
        energy_J_per_m=s.energy_J / distance,
        ENS=energy_penalty(s.energy_J, s.max_step_J, steps) * ns,
        fps=steps / s.decision_s if s.decision_s > 0 else 0.0,
        cloud_fraction=s.n_cloud / steps if steps else 0.0,
    )


def summarize(stats: Sequence[EpisodeStats]) -> dict[str, float | int]:
    """Means over episodes for the scores; per-metre rates pooled over all metres driven."""
    if not stats:
        raise ValueError("no episodes to summarize")
    per = [episode_metrics(s) for s in stats]
    n = len(per)
    distance = sum(max(s.distance_m, MIN_DISTANCE_M) for s in stats)
    steps = sum(s.n_local + s.n_cloud for s in stats)
    decision_s = sum(s.decision_s for s in stats)
    return {
        "ENS": sum(m.ENS for m in per) / n,
        "NS": sum(m.NS for m in per) / n,
        "SR": sum(m.SR for m in per) / n,
        "RC": sum(m.RC for m in per) / n,
        "infractions_per_m": sum(s.collisions for s in stats) / distance,
        "energy_J_per_m": sum(s.energy_J for s in stats) / distance,
        "fps": steps / decision_s if decision_s > 0 else 0.0,
        "cloud_fraction": sum(s.n_cloud for s in stats) / steps if steps else 0.0,
        "episodes": n,
    }


def as_dict(m: EpisodeMetrics) -> dict[str, float]:
    return asdict(m)


@dataclass(frozen=True)
class Decision:
    """What a policy did this tick. ``new_decision`` is False on ticks that only hold the
    previous command while a blocking cloud reply is on its way: the paper counts decisions
    (N_local + N_cloud), not ticks, in energy and FPS. ``wait_s`` is how long the car sat
    waiting for the cloud this tick (it still draws its idle power meanwhile)."""

    command: Command
    cloud: bool = False
    bytes_sent: int = 0
    decision_s: float = NOMINAL_LOCAL_S
    new_decision: bool = True
    source: str = "local"
    wait_s: float = 0.0


@dataclass
class DecisionBook:
    """Counts decisions, energy and decision time the paper's way (decisions, not ticks)."""

    energy: EnergyModel = field(default_factory=EnergyModel)
    n_local: int = 0
    n_cloud: int = 0
    energy_J: float = 0.0
    decision_s: float = 0.0

    def add(self, d: Decision, wall_s: float | None = None) -> float:
        """Book one tick; returns the energy it cost (J)."""
        self.decision_s += d.decision_s if wall_s is None else wall_s
        joules = self.energy.wait_J(d.wait_s)
        if d.new_decision:
            self.n_cloud += d.cloud
            self.n_local += not d.cloud
            joules += self.energy.step_J(d.cloud, d.bytes_sent)
        self.energy_J += joules
        return joules

    def stats(self, *, route_length_m: float, progress_m: float, distance_m: float,
              collisions: int, max_deviation_m: float, success: bool, payload_bytes: int
              ) -> EpisodeStats:
        return EpisodeStats(
            route_length_m=route_length_m, progress_m=progress_m, distance_m=distance_m,
            collisions=collisions, max_deviation_m=max_deviation_m, success=success,
            n_local=self.n_local, n_cloud=self.n_cloud, energy_J=self.energy_J,
            max_step_J=self.energy.max_step_J(payload_bytes), decision_s=self.decision_s)
