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

TEACHERS = ("stall-probe", "patient-probe")


@dataclass
class Demonstrations:
    obs: np.ndarray  # (n, W) normalised as the policy sees them
    actions: np.ndarray  # (n,) 0 local, 1 cloud
    returns: np.ndarray  # (n,) discounted returns-to-go of the normalised rewards


def teacher(name: str):
    from onboard.routers import StallProbeRouter, patient_probe

    if name == "stall-probe":
        return StallProbeRouter()
    if name == "patient-probe":  # decides on the stall clock: the layout must carry it
        return patient_probe()
    raise ValueError(f"unknown warm-start teacher {name!r}; choose from {', '.join(TEACHERS)}")


def collect(vecnorm, rule, layout, steps: int, gamma: float, progress: bool = True
            ) -> Demonstrations:
    """Drive the vectorised twins with ``rule`` for ``steps`` transitions in all."""
    n_envs = vecnorm.num_envs
    obs_raw, acts, rews, dones = [], [], [], []
    vecnorm.reset()
    raw = vecnorm.get_original_obs()
    bar = _bar(steps, "warm start: teacher", "step", progress)
    for _ in range(max(steps // n_envs, 1)):
        a = np.array([int(rule.decide(layout.unpack(v))) for v in raw])
        obs_raw.append(raw.copy())
        acts.append(a)
        _, r, done, _ = vecnorm.step(a)
        raw = vecnorm.get_original_obs()
        rews.append(r)
        dones.append(done)
        bar.update(n_envs)
    bar.close()
    rets = discounted_returns(np.array(rews), np.array(dones), gamma)
    # normalised with the final statistics: those the exported router and PPO go on with
    obs = vecnorm.normalize_obs(np.concatenate(obs_raw)).astype(np.float32)
    return Demonstrations(obs, np.concatenate(acts), rets.reshape(-1))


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
