"""The router's per-step reward: the paper's multiplicative reward and the additive ablation.

PAPER.md (Eq. 2-6): r = (r_geo * r_speed * r_energy * r_action)^(1/4) - r_collision, with
- r_geo = 1 - tanh(d_geo), d_geo the distance from the car to the nearest point of the route;
- r_speed = v / m_v, m_v = 1.5 m/s (the car's measured speed);
- r_energy = 1 - e / m_e, e this step's energy and m_e "the maximum energy of one step";
- r_action = 1(|v / m_v| < 0.97) * 1(|d / d_m| < 0.97): zero for saturated actions, with v and
  d the executed command's speed and steering (PAPER.md: the action's; the official code too),
  d_m the steering limit;
- r_collision: ``COLLISION_PENALTY`` on the step of a collision, which also ends the episode.

Decisions, documented (the paper leaves them open; notes/unilcd.md has the official code's):
- The collision penalty is 10, not the official code's 50: a step's reward lies in [0, 1] and
  an episode runs ~700 steps, so 10 already outweighs the rest of a typical crash-free stretch
  while keeping PPO's value targets on a scale its [256, 256] critic fits; the official code
  replaced the reward by -50 instead of subtracting. The penalty is subtracted, as the paper
  says, and the episode ends (the environment's job).
- m_e, "the maximum energy of one step", is a cloud step whose reply comes at the end of the
  control period: the cloud step's energy plus the idle power over one period
  (``energy_cap_J``; 1.80 J with the paper's constants, 3 W idle and 20 Hz). A longer wait has
  already lost its tick (r_energy clips at 0). Two other readings were measured and rejected
  (docs/router.md): m_e = the cloud step itself zeroes every cloud step's product whatever it
  buys, so a rule asking the cloud only while the local head stalls (ENS 2x local's at Crowd)
  earned barely more than local-only; the official code's 4.25 J (2.6x a cloud step) lets a
  cloud step keep 0.89 of a local step's reward, cloud-only then out-earns local-only, and PPO
  drifted to sending most frames (ENS falling). The fourth root makes the reward that sensitive
  to m_e.
- r_action reads the command, not the measured speed: saturation is a property of the action,
  and the car knows its command exactly, so its own reward and the twin's agree on it.
- Terms are clipped to [0, 1] before the product (a car reversing, or a step costing more than
  m_e with a long idle wait, would otherwise make the fourth root undefined).
- The additive "standard reward" ablation: r = a_g r_geo + a_s r_speed + a_e r_energy
  - a_c r_collision with (a_g, a_s, a_e, a_c) = (0.4, 0.3, 0.3, 10): equal scale to the paper's.
- The "paper-goal" variant (docs/router.md): the paper's reward plus ``GOAL_BONUS`` on the step
  that reaches the goal. The paper's reward pays only while driving: reaching the goal ends the
  payments (terminated, no value after it), while a car still short of the goal at the time limit
  is truncated and its critic counts on more reward to come. Arriving is then worth less than
  lingering on the route. The bonus is the discounted value of the best reward (1 per step)
  forever, 1 / (1 - gamma) with the router's gamma 0.99, so no way of staying on the road pays
  more than arriving.
- The "ens" variant (docs/router.md; beyond the paper): ``ENS_SCALE`` x the change this step
  made to the episode's ENS had it ended here (P_E x NS of the counts so far), minus the
  collision penalty. Undiscounted, the return is the episode's ENS: every cloud step is charged
  as the metric charges it. The paper's product cannot charge a cloud step while the car stands
  (r_speed = 0 zeroes it, local or cloud), so to it a blind probe of a stalled car is free; to
  ENS it costs about 0.9 NS / N points. The environment supplies the change (``ens_delta``).

Both the twin (privileged terms) and the car (terms from its own LiDAR and odometry) call these
functions, so twin training and on-car fine-tuning optimise the same thing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

M_V = 1.5  # m/s, the paper's speed normaliser
EPS = 0.97  # the paper's saturation threshold
ALPHA = 0.25
COLLISION_PENALTY = 10.0
ADDITIVE_WEIGHTS = (0.4, 0.3, 0.3, 10.0)  # geo, speed, energy, collision
GOAL_BONUS = 100.0  # 1 / (1 - 0.99): offboard.train_router's gamma (a test ties them)
ENS_SCALE = 5.0  # "ens": reward per ENS point (a moving step ~0.1 point -> ~0.5, the paper's scale)
REWARDS = ("paper", "additive", "paper-goal", "ens")


# readings of m_e a router can be trained with: period is the twin training's default, step
# on-car fine-tuning's (onboard.learn.finetune.ENERGY_CAP)
ENERGY_CAPS = ("period", "step")


def energy_cap_J(energy, payload_bytes: int, period_s: float, cap: str = "period") -> float:
    """The reward's m_e (``energy`` an ``onboard.score.energy.EnergyModel``): with ``cap``
    "period", a cloud step with this payload plus idle power over one period; with "step", the
    cloud step alone (the metric's N_E per step: a cloud step then earns no energy reward)."""
    if cap not in ENERGY_CAPS:
        raise ValueError(f"energy cap must be one of {', '.join(ENERGY_CAPS)}, got {cap!r}")
    return energy.max_step_J(payload_bytes) + (energy.wait_J(period_s) if cap == "period" else 0.0)


@dataclass(frozen=True)
class RewardTerms:
    """One step's terms (logged) and the reward they make."""

    geo: float
    speed: float
    energy: float
    action: float
    collision: float  # the penalty applied this step (0 or the penalty)
    reward: float

    def as_dict(self) -> dict[str, float]:
        return {"r_geo": self.geo, "r_speed": self.speed, "r_energy": self.energy,
                "r_action": self.action, "r_collision": self.collision, "reward": self.reward}


def _unit(x: float) -> float:
    return min(max(x, 0.0), 1.0)


def terms(d_geo_m: float, speed_mps: float, energy_J: float, max_energy_J: float,
          steering_norm: float, command_speed_mps: float, collided: bool
          ) -> tuple[float, float, float, float, float]:
    """(r_geo, r_speed, r_energy, r_action, r_collision) of one step: ``speed_mps`` is the
    car's speed, ``steering_norm`` and ``command_speed_mps`` the executed command."""
    r_geo = _unit(1.0 - math.tanh(max(d_geo_m, 0.0)))
    r_speed = speed_mps / M_V
    r_action = float(abs(command_speed_mps / M_V) < EPS and abs(steering_norm) < EPS)
    r_energy = _unit(1.0 - energy_J / max_energy_J) if max_energy_J > 0 else 1.0
    return r_geo, _unit(r_speed), r_energy, r_action, COLLISION_PENALTY if collided else 0.0


def paper_product(geo: float, speed: float, energy: float, action: float) -> float:
    """The paper's multiplicative reward of a step's terms, before the collision penalty."""
    return (geo * speed * energy * action) ** ALPHA


def step_reward(kind: str, d_geo_m: float, speed_mps: float, energy_J: float,
                max_energy_J: float, steering_norm: float, command_speed_mps: float,
                collided: bool, *, reached_goal: bool = False,
                ens_delta: float | None = None) -> RewardTerms:
    """The reward ``kind`` (one of REWARDS) of one step, with its terms; ``reached_goal`` is
    read by "paper-goal" alone, ``ens_delta`` (this step's change of the episode's ENS) by
    "ens" alone, which needs it."""
    geo, speed, energy, action, collision = terms(d_geo_m, speed_mps, energy_J, max_energy_J,
                                                  steering_norm, command_speed_mps, collided)
    if kind == "ens":
        if ens_delta is None or not math.isfinite(ens_delta):
            raise ValueError(f"the ens reward needs this step's finite ENS change, got "
                             f"{ens_delta!r}")
        r = ENS_SCALE * ens_delta - collision
    elif kind in ("paper", "paper-goal"):
        r = paper_product(geo, speed, energy, action) - collision
        if kind == "paper-goal" and reached_goal:
            r += GOAL_BONUS
    elif kind == "additive":
        a_g, a_s, a_e, a_c = ADDITIVE_WEIGHTS
        r = a_g * geo + a_s * speed + a_e * energy - (a_c if collided else 0.0)
        collision = a_c if collided else 0.0
    else:
        raise ValueError(f"unknown reward {kind!r}; choose one of {', '.join(REWARDS)}")
    return RewardTerms(geo, speed, energy, action, collision, r)


def navigation_reward(t: RewardTerms) -> float:
    """The part of a paper reward that the car senses for itself and the twin knows from its
    state, (r_geo * r_speed)^(1/2) - r_collision. Energy and action come from the car's books
    and its command, the same numbers on both sides of reward-check, so a correlation over the
    whole reward credits the car's sensing with their agreement."""
    return math.sqrt(t.geo * t.speed) - t.collision
