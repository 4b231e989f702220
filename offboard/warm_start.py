"""A PPO router's warm start: imitate a rule router, then let PPO improve on it.

PPO from scratch on the paper's reward has not found what a simple rule finds at Crowd (ask the
cloud while the local head stalls: docs/router.md): a cloud step earns almost nothing by itself,
its worth shows only in the ticks after it, and random exploration rarely strings together the
probes that get a stalled car moving. Kickstarting is the usual cure: the teacher drives the
twins (``steps`` transitions through the same VecNormalize as training, which also warms its
statistics), the policy's actor learns the teacher's decisions by cross-entropy and its value
head the teacher's discounted returns (in the normalised reward units PPO will see), so PPO's
first advantages are not noise that undoes the imitation. PPO then trains as usual with the
paper's reward: what it keeps of the teacher is what that reward pays for.

The teacher sees exactly the learned router's observation (``ObservationLayout.unpack``), so
anything it decides the [16, 16] policy can represent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

TEACHERS = ("stall-probe", "patient-probe", "patient-go")
STALL_CLOCK_TEACHERS = ("patient-probe", "patient-go")  # they read the StallClock input


# "the cloud would say go": its speed beats the stalled local head's by this much (normalised);
# with "its speed is above STALL_SPEED" instead, the teacher loses the slow creeps out of a stall
# that a probe buys, and ENS at High (training routes, seed base 7: 87.4 vs 84.3)
GO_MARGIN = 0.1


class PatientGoTeacher:
    """A privileged teacher (the twin only): at a stall the patient probe would probe, ask the
    cloud exactly when the cloud would say go (faster than the local head by ``GO_MARGIN``; it
    reads the cloud head's answer first, as the ``oracle`` method does). The patient probe buys
    the cloud blind: at Crowd four in five of its probes hear "stop", and about as many ticks
    where the cloud would have said go pass unasked as it buys (docs/router.md). The router that
    imitates this teacher learns from what it sees when the cloud is likely to say go: a
    selective query for stalls, its decision margin the threshold."""

    name = "patient-go"
    privileged = True

    def __init__(self) -> None:
        from onboard.loop.routers import make_router

        self.schedule = make_router("patient-probe")

    def reset(self) -> None:
        pass

    def decide(self, x, cloud_action: np.ndarray) -> bool:
        return self.schedule.waited(x) and \
            float(cloud_action[1] - x.local_action[1]) >= GO_MARGIN


@dataclass
class Demonstrations:
    obs: np.ndarray  # (n, W) normalised as the policy sees them
    actions: np.ndarray  # (n,) 0 local, 1 cloud: the teacher's
    returns: np.ndarray  # (n,) discounted returns-to-go of the normalised rewards
    raw: np.ndarray | None = None  # (n, W) before normalisation (to merge rounds)
    driver_actions: np.ndarray | None = None  # (n,) what drove, when not the teacher

    def agreement(self) -> dict:
        """How the driver's decisions compare with the teacher's labels (a DAgger round)."""
        if self.driver_actions is None:
            return {}
        d, t = self.driver_actions, self.actions
        return {"transitions": int(len(t)), "driver_cloud_fraction": round(float(d.mean()), 4),
                "teacher_cloud_fraction": round(float(t.mean()), 4),
                "agreement": round(float((d == t).mean()), 4)}


def merge(a: Demonstrations, b: Demonstrations, vecnorm) -> Demonstrations:
    """Both data sets, normalised again with ``vecnorm``'s current statistics."""
    raw = np.concatenate([a.raw, b.raw])
    return Demonstrations(vecnorm.normalize_obs(raw).astype(np.float32),
                          np.concatenate([a.actions, b.actions]),
                          np.concatenate([a.returns, b.returns]), raw)


def teacher(name: str):
    from onboard.loop.routers import make_router

    if name in ("stall-probe", "patient-probe"):  # patient: the layout must carry the stall clock
        return make_router(name)
    if name == "patient-go":  # the stall clock, and the cloud head's answer
        return PatientGoTeacher()
    raise ValueError(f"unknown warm-start teacher {name!r}; choose from {', '.join(TEACHERS)}")


def collect(vecnorm, rule, layout, steps: int, gamma: float, progress: bool = True,
            driver=None) -> Demonstrations:
    """Drive the vectorised twins for ``steps`` transitions in all, labelled by ``rule``:
    ``rule`` drives too, or (a DAgger round) ``driver``, a policy, does."""
    n_envs = vecnorm.num_envs
    obs_raw, acts, driven, rews, dones = [], [], [], [], []
    vecnorm.reset()
    raw = vecnorm.get_original_obs()
    bar = _bar(steps, "warm start: " + ("teacher" if driver is None else "DAgger"), "step",
               progress)
    for _ in range(max(steps // n_envs, 1)):
        if getattr(rule, "privileged", False):
            answers = vecnorm.env_method("cloud_action")
            a = np.array([int(rule.decide(layout.unpack(v), c))
                          for v, c in zip(raw, answers, strict=True)])
        else:
            a = np.array([int(rule.decide(layout.unpack(v))) for v in raw])
        obs_raw.append(raw.copy())
        acts.append(a)
        if driver is not None:
            a = driver.predict(vecnorm.normalize_obs(raw), deterministic=True)[0].astype(int)
            driven.append(a)
        _, r, done, _ = vecnorm.step(a)
        raw = vecnorm.get_original_obs()
        rews.append(r)
        dones.append(done)
        bar.update(n_envs)
    bar.close()
    rets = discounted_returns(np.array(rews), np.array(dones), gamma)
    # normalised with the final statistics: those the exported router and PPO go on with
    raw_all = np.concatenate(obs_raw)
    obs = vecnorm.normalize_obs(raw_all).astype(np.float32)
    return Demonstrations(obs, np.concatenate(acts), rets.reshape(-1), raw_all,
                          np.concatenate(driven) if driven else None)


def discounted_returns(rewards: np.ndarray, dones: np.ndarray, gamma: float) -> np.ndarray:
    """Returns-to-go of (T, n_envs) rewards, cut at episode ends (and at the data's end)."""
    out = np.zeros_like(rewards, dtype=np.float32)
    acc = np.zeros(rewards.shape[1], np.float32)
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gamma * acc * (1.0 - dones[t])
        out[t] = acc
    return out


def imitate(model, demos: Demonstrations, epochs: int = 20, batch: int = 256, lr: float = 1e-3,
            seed: int = 0, progress: bool = True) -> dict:
    """Fit the actor to the teacher's actions and the critic to its returns; the figures."""
    import torch

    policy = model.policy
    rng = np.random.default_rng(seed)
    n = len(demos.actions)
    order = rng.permutation(n)
    held = order[: max(n // 10, 1)]
    fit = order[len(held):]
    obs = torch.as_tensor(demos.obs)
    act = torch.as_tensor(demos.actions)
    ret = torch.as_tensor(demos.returns)
    cloud = float(demos.actions.mean())
    # the rarer class weighs as much as the common one: cloud ticks are few but decisive
    weight = torch.as_tensor(demos.actions * (0.5 / max(cloud, 1e-3))
                             + (1 - demos.actions) * (0.5 / max(1 - cloud, 1e-3)),
                             dtype=torch.float32)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    t0 = time.monotonic()
    bar = _bar(epochs, "warm start: imitation", "epoch", progress)
    policy.set_training_mode(True)
    for _ in range(epochs):
        for i in range(0, len(fit), batch):
            idx = torch.as_tensor(fit[i:i + batch])
            values, log_prob, _ = policy.evaluate_actions(obs[idx], act[idx])
            actor = -(weight[idx] * log_prob).mean()
            critic = torch.nn.functional.mse_loss(values.flatten(), ret[idx])
            opt.zero_grad()
            (actor + 0.5 * critic).backward()
            opt.step()
        rng.shuffle(fit)
        bar.update(1)
    bar.close()
    policy.set_training_mode(False)
    with torch.no_grad():
        h = torch.as_tensor(held)
        pred = policy.get_distribution(obs[h]).distribution.probs.argmax(-1).numpy()
        values = policy.predict_values(obs[h]).flatten()
    truth = demos.actions[held]
    return {"transitions": int(n), "teacher_cloud_fraction": round(cloud, 4),
            "held_out_agreement": round(float((pred == truth).mean()), 4),
            "held_out_cloud_recall": (round(float((pred[truth == 1] == 1).mean()), 4)
                                      if (truth == 1).any() else None),
            "held_out_value_rmse": round(float(torch.sqrt(((values - ret[h]) ** 2).mean())), 4),
            "epochs": epochs, "imitation_s": round(time.monotonic() - t0, 1)}


def _bar(total: int, desc: str, unit: str, on: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not on)
