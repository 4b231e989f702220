"""``python -m onboard finetune``: fine-tune the router online with CrossQ, inside the car's loop.

The car's own ``ControlLoop`` drives (the safety supervisor stays on); the router is a CrossQ
actor (``GaussianRouter``: exploration drawn here, on the car, from its mu and log_std) whose
ONNX session the learner thread (``onboard.learn.learner``) replaces every few hundred updates. Each
tick hands the learner one transition (observation, action, reward, next observation); the
reward is the car's own (``--reward onboard``: LiDAR, odometry, its route and books; see
``onboard.learn.self_reward``) or, on the twin, the twin's truth (``--reward privileged``), the same
formula either way. The loop never waits for the learner.

A guard (``onboard.learn.swap_guard``) puts each new router on trial for ``--guard-window``
ticks, taking turns of ``--guard-block`` ticks with the best router kept so far, and keeps it
only if its mean reward is no more than ``--guard-margin`` below that router's beside it; a
rejected one (or one with NaN or Inf in its weights, outputs, losses or rewards) hands the car
back to the best router, rolls the learner back to its weights, and is explained in
``/events/revert``. The learner checkpoints the model and the replay buffer every
``--checkpoint-s`` seconds; after a crash or SIGKILL, ``--resume DIR`` continues from the last
checkpoint, with its step counters and episode index.

On the twin (lockstep), ``ens_before`` and ``ens_after`` are measured by this command on the
same held-out episodes (``--split evaluation``, the default: seeds 90000 + i; ``validation``:
80000 + i, for choosing settings; exploration and learning off); between them it
fine-tunes for ``--minutes`` of wall-clock time on other episodes, paced at ``--rate`` Hz (the
car's rate, so the loop's jitter is measured as on the car). The minutes count from when the
learner can swap routers (``TrainingClock``: its snapshot worker has booted). On a car there
are no episodes to replay: it fine-tunes for ``--minutes`` at the profile's rate and reports
the running reward.

``--json`` prints ``{"ens_before", "ens_after", "steps", "updates", "swaps", "reverts",
"wall_s"}`` and more: ``ns_before``/``ns_after``/``sr_before``/``sr_after``, ``held_out`` (each
held-out episode's before and after, paired), updates/s, the learner's last losses, and the training loop's schedule
(``lateness_ms``: each tick's start against its deadline, p50 / p99 / max; ``overruns_by_cause``:
learner, twin, reset, cloud, other; ``jitter_ms``: the spread of the achieved period).

With ``--reward onboard`` on the twin, the goal input and the episode ends are the car's own
(``onboard.learn.own_episode``): its dead-reckoned pose on its route, its contact, stuck and
arrival verdicts; the twin's truth and end flags never reach what is learned.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from onboard.learn.swap_guard import BLOCK, MARGIN, WINDOW, GuardStep, RouterSnapshot, SwapGuard
from onboard.learn.transitions import Decided, DecisionLog, transition

# the held-out plans, disjoint from training (TRAIN_SEED + i) and from each other: choose every
# setting on validation, and read evaluation only for the final figures
HELD_OUT_SEEDS = {"validation": 80000, "evaluation": 90000}
SPLIT = "evaluation"  # the default plan: the one reported figures come from
TRAIN_SEED = 100
# the reward's m_e while fine-tuning: the cloud step alone, chosen over "period" (the twin
# training's) on validation episodes (BENCHMARKS.md, "bench_finetune with --energy-cap step")
ENERGY_CAP = "step"


READY_WAIT_S = 120.0  # the longest the training time waits for the snapshot worker to boot


class TrainingClock:
    """``minutes`` of fine-tuning, counted from when the learner can swap routers (its
    snapshot worker booted: tens of seconds for a niced process on a busy core). Until then
    the car drives and the learner trains on what it sees; after ``wait_s`` the time counts
    anyway."""

    def __init__(self, minutes: float, ready: threading.Event, start: float,
                 wait_s: float = READY_WAIT_S) -> None:
        self.seconds, self.ready, self.wait_until = 60.0 * minutes, ready, start + wait_s
        self.end: float | None = None

    def running(self, now: float) -> bool:
        if self.end is None and (self.ready.is_set() or now >= self.wait_until):
            self.end = now + self.seconds
        return self.end is None or now < self.end


def router_layout(parts, args):
    """The CrossQ router's input layout for this bundle and agent."""
    from onboard.loop.routers import ObservationLayout

    agent = parts.agent
    features = agent.bundle.model("local_head").output("router_features").shape[-1]
    return ObservationLayout(features, agent.cfg.history, True, args.network)


def load_start_model(parts, args):
    """The CrossQ model to fine-tune (``--resume`` DIR, ``--warm-start`` FILE or the bundle's),
    and the counters to continue from; raises one ``ValueError`` naming what is wrong. Called
    before the car is armed."""
    from onboard.learn.learner import Learner, load_crossq

    width = router_layout(parts, args).width
    if args.resume:
        model = Learner.resume(args.resume, width)
        return model, Learner.read_mark(args.resume)
    path = Path(args.warm_start) if args.warm_start else \
        parts.agent.bundle.root / "checkpoints" / "router_crossq.zip"
    if not path.is_file():
        raise ValueError(f"no CrossQ router to start from at {path}: train one with "
                         "`python -m offboard train-router --algo crossq --install`, or "
                         "give --warm-start FILE")
    return load_crossq(path, width), {}


class Finetune:
    """The pieces of one run: loop, router, learner, guard, rewards, recorder."""

    def __init__(self, parts, ports, args, out: Path, start=None) -> None:
        from onboard.learn.learner import Learner, LearnerConfig, model_weights
        from onboard.loop.routers import GaussianRouter
        from onboard.loop.schedule import LoopSlack

        self.parts, self.ports, self.args, self.out = parts, ports, args, out
        agent = parts.agent
        self.layout = router_layout(parts, args)
        width = self.layout.width
        model, mark = start if start is not None else load_start_model(parts, args)
        # where a resumed run goes on from: its steps and the next training episode
        self.progress = {"steps": int(mark.get("steps", 0)),
                         "episode": int(mark.get("episode", 0))}
        cfg = LearnerConfig(checkpoint_s=args.checkpoint_s, swap_every=args.swap_every)
        self.router = GaussianRouter(None, self.layout, band=args.band, explore=True,
                                     seed=args.seed)
        # the learner updates between ticks; unpaced (--rate 0 on the twin) there is no slack
        paced = not parts.profile.is_twin or args.rate > 0
        self.slack = LoopSlack() if paced else None
        self.learner = Learner(model, width, out / "learner", self._on_swap, cfg,
                               slack=self.slack, counters=lambda: dict(self.progress))
        self.learner.restore_stats(mark)
        self.start_transitions = int(model.replay_buffer.size())
        self._last_rec: tuple[float, int] | None = None  # (time, updates) at the last record
        from onboard.learn.actor import SessionModel, export_actor

        data, worst = export_actor(model, width)
        start_router = RouterSnapshot(0, SessionModel(data), model_weights(model))
        self.router.swap(start_router.model)
        self.start_parity = worst
        agent.swap_router(self.router)
        self.guard = SwapGuard(start_router, args.guard_margin, args.guard_window,
                               args.guard_block)
        self.driving = 0  # the snapshot the car drives
        self.trials = 0  # snapshots the car has driven on trial
        self.dropped_transitions: dict[str, int] = {}  # not stored, by why (NaN, Inf)
        self.recorder = parts.open_recorder(out / "run.mcap")
        self.loop = parts.loop(ports, self.recorder)
        self._lock = threading.Lock()
        self._pending: list = []  # snapshots the learner made, judged between ticks
        self._said_error: str | None = None

    def _on_swap(self, snap: RouterSnapshot, fault: str | None) -> None:  # the learner thread
        with self._lock:
            self._pending.append((snap, fault))

    def apply_swap(self, t: float) -> None:
        """Between ticks: hand the learner's new snapshots to the guard."""
        with self._lock:
            pending, self._pending = self._pending, []
        for snap, fault in pending:
            self._follow(t, self.guard.offer(snap, fault))

    def observe_reward(self, t: float, reward: float, decided: Decided) -> None:
        """The reward of a decision, for the guard: only if the router now driving made it."""
        if decided.router_version == self.router.version:
            self._follow(t, self.guard.observe(reward, bool(np.isfinite(decided.action))))

    def decided(self, t: float, decisions: DecisionLog) -> Decided | None:
        """The decision of the tick just run (None: none was made); a non-finite output of a
        router on trial is rejected at once, not a tick later with its reward."""
        d = decisions.after_tick(self.loop)
        if d is not None and d.router_version == self.router.version:
            self._follow(t, self.guard.output(bool(np.isfinite(d.action))))
        return d

    def _follow(self, t: float, step: GuardStep) -> None:
        """Do what the guard says: drive its router, roll the learner back, explain."""
        for v in step.verdicts:
            if v.kind != "rejected":
                self.recorder.scalars("/events/guard", t, v.as_dict())
                continue
            self.learner.rollback(step.drive.weights, self.guard.generation)
            self.recorder.scalars("/events/revert", t, {
                **v.as_dict(), "reverts": self.guard.reverts,
                "learner": f"rolled back to the weights of snapshot {step.drive.id}"})
            print(f"finetune: rejected snapshot {v.snapshot} ({v.reason}); driving snapshot "
                  f"{step.drive.id} again, the learner rolls back to its weights",
                  file=sys.stderr, flush=True)
        if step.drive is not None and step.drive.id != self.driving:
            self.router.swap(step.drive.model)
            self.driving = step.drive.id
            if step.trial_begins:  # not its later turns, nor a return to a kept router
                self.trials += 1
                self.recorder.scalars("/events/swap", t, {
                    "swap": step.drive.id, "updates": self.learner.stats.updates})

    def end_training(self, t: float) -> None:
        """After the last tick: a router still on trial is not what the run keeps (nor what
        ``ens_after`` measures); the last kept router drives again."""
        self._follow(t, self.guard.end())

    def store(self, t: float, prev: Decided, reward: float, next_obs: np.ndarray,
              terminated: bool, truncated: bool) -> None:
        """One transition to the learner (unless NaN or Inf is in it: counted and said) and
        its reward to the guard."""
        tr = transition(prev, reward, next_obs, terminated, truncated)
        bad = tr.nonfinite()
        if bad is None:
            self.learner.offer(tr.obs, tr.action, tr.reward, tr.next_obs, tr.terminated,
                               tr.truncated)
        else:
            n = self.dropped_transitions[bad] = self.dropped_transitions.get(bad, 0) + 1
            if n == 1:
                print(f"finetune: a transition with a non-finite {bad} is not stored (each "
                      "is counted in the JSON's dropped_transitions)", file=sys.stderr,
                      flush=True)
        self.observe_reward(t, reward, prev)

    def vector(self, sensors) -> np.ndarray:
        ri = self.parts.agent.observe(sensors.t, sensors.image.rgb, sensors.goal, sensors.scan)
        return self.layout.vector(ri)

    # -- the twin ------------------------------------------------------------------------------

    def evaluate(self, plan) -> list[dict]:
        """Each episode of ``plan`` driven by the deterministic router (no learning): route,
        seed, ENS, NS, SR (``held_out_mean`` averages them)."""
        from onboard.loop.episodes import LoopDriver, run_episode
        from onboard.score.metrics import episode_metrics

        self.router.explore = False
        rows = []
        driver = LoopDriver(self.loop)
        for route, seed in plan:
            o = run_episode(self.ports, driver, route, seed, self.args.pedestrians)
            m = episode_metrics(o.stats)
            rows.append({"route": route, "seed": seed, "reason": o.reason, "ENS": m.ENS,
                         "NS": m.NS, "SR": m.SR})
        self.router.explore = True
        return rows

    def train_on_twin(self, minutes: float) -> dict:
        """Fine-tune on training episodes for ``minutes`` of wall-clock time, paced at
        ``--rate``; returns the steps and the loop's jitter."""
        from onboard.learn.own_episode import OwnEpisode, OwnGoalPorts, twin_end
        from onboard.learn.reward import energy_cap_J, step_reward
        from onboard.learn.self_reward import SelfReward
        from onboard.loop.episodes import Episode, LoopDriver
        from onboard.loop.route import Polyline
        from onboard.loop.schedule import RateLoop, TickPhases

        a, ports, loop = self.args, self.ports, self.loop
        welcome = ports.link.welcome
        energy = self.parts.energy
        max_step_J = energy_cap_J(energy, self.parts.agent.cloud.bytes_per_request,
                                  welcome.period_s, a.energy_cap)
        steer_max = self.parts.agent.bundle.steering_max_rad
        clock = TrainingClock(minutes, self.learner.ready, time.monotonic())
        phases = TickPhases()
        sched = RateLoop(a.rate, slack=self.slack, phases=phases) if a.rate > 0 else None
        state: dict = {"steps": 0}
        own = a.reward == "onboard"  # goal input and episode ends: the car's own knowledge
        progress = self.progress
        decisions = DecisionLog(self.router)

        driver = LoopDriver(loop)

        def new_episode():
            routes = list(welcome.routes)
            i = progress["episode"]
            route = routes[i % len(routes)]
            state["episode"] = Episode(ports, driver, route, TRAIN_SEED + i, a.pedestrians)
            progress["episode"] = i + 1
            sr = SelfReward(Polyline(np.asarray(welcome.waypoints[route])), max_step_J,
                            self.parts.profile.car)
            state.update(self_reward=sr, own=OwnEpisode(sr) if own else None)
            if own:
                loop.ports = OwnGoalPorts(ports, state["own"])

        def settle(last: bool = False) -> None:
            """The twin's answer to the last tick's command completes that tick's transition:
            its reward, and the observation the router sees at the next tick."""
            with phases("twin"):
                s = state["episode"].settle()
            prev = state.pop("prev")  # None: the last tick made no decision, stores nothing
            cmd, energy_J = state.pop("sent")
            steer = cmd.steering_rad / steer_max
            if a.reward == "privileged":
                hit = s.done and s.reason == "collision"
                terms = step_reward("paper", s.progress.deviation_m, s.truth.speed_mps,
                                    energy_J, max_step_J, steer, cmd.speed_mps, hit)
                ended, seen = twin_end(s), s
            else:
                terms, evidence = state["self_reward"].step(s.t, s.odom.pose, s.scan,
                                                            s.odom.speed_mps, cmd.speed_mps,
                                                            steer, energy_J)
                ended, seen = state["own"].end(s, evidence), state["own"].view(s)
            self.recorder.scalars("/reward", s.t, terms.as_dict())
            if prev is not None:
                self.store(s.t, prev, terms.reward, self.vector(seen), ended.terminated,
                           ended.truncated)
            if ended.over and not last:
                with phases("reset"):
                    new_episode()

        def step(k_global: int, now: float) -> bool:
            if "prev" in state:
                settle()
            self.apply_swap(now)
            ep = state["episode"]
            ep.decide()  # the loop's tick; the frame is on the bus when it returns
            phases.add("cloud", cloud_wait_s(loop))
            with phases("twin"):
                ep.send()  # the twin simulates this period while the learner has the slack
            state["prev"] = self.decided(ports.now, decisions)  # None: stale, failed, holding
            state["sent"] = (loop.sent, loop.energy_J)
            state["steps"] += 1
            progress["steps"] += 1
            if state["steps"] % 100 == 0:
                self._record_learner(ports.now)
            return clock.running(time.monotonic())

        new_episode()
        try:
            if sched is not None:
                sched.run(step)
            else:
                k = 0
                while step(k, time.monotonic()):
                    k += 1
            settle(last=True)
        finally:
            loop.ports = ports  # evaluation measures on the twin's own terms
        return {"steps": state["steps"], "episodes": progress["episode"],
                **schedule_report(sched)}

    # -- a car ---------------------------------------------------------------------------------

    def train_on_car(self, minutes: float, clock=time.monotonic, sleep=time.sleep) -> dict:
        """Fine-tune on ``clock`` at the profile's rate until ``minutes`` pass, the route ends
        or the run is stopped. A tick's reward is only known from the next tick's reading, so
        each transition is stored one tick late, with the observation the router decides on
        in that next tick as its next observation."""
        from onboard.learn.reward import energy_cap_J
        from onboard.learn.self_reward import SelfReward
        from onboard.loop.schedule import RateLoop, TickPhases

        loop, agent, energy = self.loop, self.parts.agent, self.parts.energy
        max_step_J = energy_cap_J(energy, agent.cloud.bytes_per_request,
                                  1.0 / self.parts.rate_hz, self.args.energy_cap)
        sr = SelfReward(self.ports.tracker.line, max_step_J, self.parts.profile.car)
        steer_max = agent.bundle.steering_max_rad
        training = TrainingClock(minutes, self.learner.ready, clock())
        state: dict = {"prev": None, "steps": 0, "rewards": []}
        decisions = DecisionLog(self.router)

        phases = TickPhases(clock)
        if self.slack is not None:  # the loop's clock is the slack's and the learner's
            self.slack.clock = self.learner.clock = clock

        def step(k: int, now: float) -> bool:
            self.apply_swap(now)
            loop.tick(k, now)
            phases.add("cloud", cloud_wait_s(loop))
            snap = loop.snapshot
            decided = self.decided(now, decisions)  # None: stale or failed, the car stopped
            prev, state["prev"] = state["prev"], decided
            if prev is not None and decided is not None:
                terms, _ = sr.step(now, snap.pose, snap.scan, snap.speed_mps or 0.0,
                                   prev.command.speed_mps,
                                   prev.command.steering_rad / steer_max, prev.energy_J)
                self.store(now, prev, terms.reward, decided.obs, snap.done, False)
                self.recorder.scalars("/reward", now, terms.as_dict())
                state["rewards"].append(terms.reward)
            state["steps"] += 1
            self.progress["steps"] += 1
            if state["steps"] % 100 == 0:
                self._record_learner(now)
            return training.running(clock()) and not (snap is not None and snap.done)

        sched = RateLoop(self.parts.rate_hz, clock=clock, sleep=sleep, slack=self.slack,
                         phases=phases)
        sched.run(step)
        r = state["rewards"]
        third = max(len(r) // 3, 1)
        return {"steps": state["steps"], "episodes": 1, **schedule_report(sched),
                "reward_first_third": float(np.mean(r[:third])) if r else None,
                "reward_last_third": float(np.mean(r[-third:])) if r else None}

    def _say_learner_error(self, t: float) -> None:
        """A learner or snapshot-worker error (a failed export or checkpoint, a dead worker),
        once each: on stderr and in ``/events/learner``; the loop goes on with its router."""
        err = self.learner.stats.error
        if err is None or err == self._said_error:
            return
        self._said_error = err
        self.recorder.scalars("/events/learner", t, {"error": err})
        print(f"finetune: learner: {err}", file=sys.stderr, flush=True)

    def _record_learner(self, t: float) -> None:
        """Learner figures: updates (and per second), losses, the entropy coefficient, and the
        entropy of the router's Gaussian (before the tanh) on the last decision."""
        self._say_learner_error(t)
        st = self.learner.stats
        now = time.monotonic()
        last = self._last_rec
        rate = (st.updates - last[1]) / (now - last[0]) if last and now > last[0] else 0.0
        self._last_rec = (now, st.updates)
        entropy = 0.5 * np.log(2 * np.pi * np.e) + self.router.last_log_std
        self.recorder.scalars("/learner", t, {"updates": st.updates, "updates_per_s": rate,
                                              "swaps": st.swaps, "transitions": st.transitions,
                                              "dropped": st.dropped, "entropy": entropy,
                                              **st.losses})


def cloud_wait_s(loop) -> float:
    """How long the tick just run waited for the cloud (0: none asked, or a stopped tick)."""
    out = loop.output
    return float(out.timings.get("cloud", 0.0)) if out is not None else 0.0


def schedule_report(sched) -> dict:
    """The loop's schedule in the JSON: jitter (spread of the achieved period), lateness
    against the schedule, overruns and their causes; None each when unpaced."""
    if sched is None:
        return {"jitter_ms": None, "lateness_ms": None, "overruns": None,
                "overruns_by_cause": None, "learner_overruns_by_piece": None}
    return sched.report()


def cmd_finetune(args: argparse.Namespace) -> int:
    from onboard.assemble import assemble
    from onboard.drive import STAMP_FORMAT, twin_run_profile
    from onboard.twin.protocol import DENSITIES

    if args.pedestrians is None and args.density is not None:
        args.pedestrians = DENSITIES[args.density]
    # the agent needs its cloud client; its router is then replaced by the CrossQ one
    profile = twin_run_profile(args, {"router.kind": "cloud"})
    if profile.is_twin and not profile.twin.lockstep:
        raise ValueError("finetune on the twin runs in lockstep (before/after on the same "
                         "episodes): use a lockstep twin profile, or --twin")
    out = Path(args.out or Path(profile.telemetry.dir) / ("finetune-" +
                                                            time.strftime(STAMP_FORMAT)))
    out.mkdir(parents=True, exist_ok=True)
    # the learner is a thread: let the loop take the interpreter back within 1 ms of waking
    # (Python's default hand-off interval, 5 ms, would be the loop's jitter by itself)
    sys.setswitchinterval(0.001)
    parts = assemble(profile)
    start = load_start_model(parts, args)  # a bad checkpoint or warm start: before arming
    from onboard.learn.worker import SnapshotWorker

    # the snapshot worker is spawned before the car is armed: starting a process blocks this
    # thread a second or more, which after arming left the bridge without commands against a
    # twin frozen at its last speed (the watchdog's neutral, then the overspeed e-stop)
    spawned = SnapshotWorker()
    ports = parts.open_ports()
    t0 = time.monotonic()
    run = None
    try:
        parts.vehicle.connect()
        parts.vehicle.arm()
        run = Finetune(parts, ports, args, out, start)
        run.learner.start_worker(spawned)
        if profile.is_twin:
            held_out = held_out_plan(list(ports.link.welcome.routes), args.eval_episodes,
                                     args.split)
            rows_before = run.evaluate(held_out)
            before = held_out_mean(rows_before, "ENS")
            print(f"finetune: ENS before {before:.2f} on {len(held_out)} held-out episodes",
                  file=sys.stderr, flush=True)
            run.learner.start()
            trained = run.train_on_twin(args.minutes)
            # the learner's last checkpoint (its worker's round trip) runs while the car drives
            # the held-out episodes: waiting for it here left the lockstep twin's bridge
            # without commands long enough for its watchdog and overspeed guard to trip
            run.learner.halt()
            run.end_training(ports.now)
            rows_after = run.evaluate(held_out)
            after = held_out_mean(rows_after, "ENS")
            run.learner.stop()
            print(f"finetune: ENS after {after:.2f}", file=sys.stderr, flush=True)
        else:  # a car: no episodes to replay, the running reward tells
            before = after = float("nan")
            rows_before = rows_after = []
            run.learner.start()
            trained = run.train_on_car(args.minutes)
            run.learner.stop()
            run.end_training(time.monotonic())
    finally:
        if run is not None:
            if run.learner.is_alive():
                run.learner.stop()
            run.recorder.close()
        parts.vehicle.close()
        ports.close()
        spawned.close()  # (the learner closed it already, unless it never started)
    st = run.learner.stats
    learn_s = 60.0 * args.minutes
    result = {"ens_before": None if np.isnan(before) else round(before, 4),
              "ens_after": None if np.isnan(after) else round(after, 4),
              **{f"{k.lower()}_{when}": (round(held_out_mean(rows, k), 4) if rows else None)
                 for k in ("NS", "SR") for when, rows in (("before", rows_before),
                                                          ("after", rows_after))},
              "held_out": paired_rows(rows_before, rows_after),
              "steps": trained["steps"], "updates": st.updates, "swaps": run.trials,
              "reverts": run.guard.reverts, "wall_s": round(time.monotonic() - t0, 1),
              "snapshots": st.swaps, "kept": run.guard.kept, "rollbacks": st.rollbacks,
              "snapshot_faults": st.faults, "dropped_transitions": run.dropped_transitions,
              "nonfinite_rewards": run.guard.nonfinite_rewards,
              "driving_snapshot": run.driving, "total_steps": run.progress["steps"],
              "episode_index": run.progress["episode"],
              "updates_per_s": round(st.rate(learn_s), 2), "episodes": trained["episodes"],
              "jitter_ms": trained["jitter_ms"], "overruns": trained["overruns"],
              "lateness_ms": trained["lateness_ms"],
              "overruns_by_cause": trained["overruns_by_cause"],
              "learner_overruns_by_piece": trained["learner_overruns_by_piece"],
              "slack_timeouts": st.slack_timeouts, "worker_failures": st.worker_failures,
              "reward": args.reward, "transitions": st.transitions, "dropped": st.dropped,
              "learner_error": st.error,
              "losses": st.losses, "eval_episodes": args.eval_episodes, "split": args.split,
              "energy_cap": args.energy_cap, "out": str(out),
              "resumed_from": args.resume, "start_transitions": run.start_transitions,
              **{k: v for k, v in trained.items() if k.startswith("reward_")}}
    (out / "finetune.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result) if args.json else
          f"ENS {result['ens_before']} -> {result['ens_after']}; {st.updates} updates, "
          f"{run.trials} swaps, {run.guard.reverts} reverts in {result['wall_s']} s; wrote {out}")
    return 0


def held_out_plan(routes: list, episodes: int, split: str) -> list[tuple]:
    """The (route, seed) episodes ``ens_before`` and ``ens_after`` are measured on."""
    from onboard.loop.episodes import episode_plan

    return list(episode_plan(routes, episodes, HELD_OUT_SEEDS[split]))


def held_out_mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows])) if rows else float("nan")


def paired_rows(before: list[dict], after: list[dict]) -> list[dict]:
    """The held-out episodes, each with the warm start's and the fine-tuned router's scores
    (the same plan, so a paired comparison reads them side by side)."""
    if [(r["route"], r["seed"]) for r in before] != [(r["route"], r["seed"]) for r in after]:
        raise ValueError("before and after drove different held-out episodes")
    def scores(r: dict) -> dict:
        return {"reason": r["reason"], **{k: round(r[k], 4) for k in ("ENS", "NS", "SR")}}

    return [{"route": b["route"], "seed": b["seed"], "before": scores(b), "after": scores(a)}
            for b, a in zip(before, after, strict=True)]


def register(sub) -> None:
    from onboard.drive import add_twin_args
    from onboard.learn.reward import ENERGY_CAPS
    from onboard.twin.protocol import DENSITIES

    p = sub.add_parser("finetune", help="fine-tune the router online with CrossQ in the loop",
                       description=__doc__.split("\n\n")[0])
    add_twin_args(p)
    p.add_argument("--minutes", type=float, default=5.0,
                   help="wall-clock fine-tuning time, from when the learner's worker is up")
    p.add_argument("--reward", choices=["onboard", "privileged"], default="onboard")
    p.add_argument("--energy-cap", choices=list(ENERGY_CAPS), default=ENERGY_CAP,
                   help="the reward's m_e: step (default, chosen on validation episodes: the "
                        "cloud step alone, so a cloud tick earns no energy reward, as ENS "
                        "charges it) or period (a cloud step plus a period's idle power, the "
                        "twin training's); onboard/learn/reward.py")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue from the learner checkpoint in DIR (its learner/ folder)")
    p.add_argument("--warm-start", default=None, metavar="FILE",
                   help="CrossQ model to start from (default: the bundle's "
                        "checkpoints/router_crossq.zip)")
    p.add_argument("--out", default=None, help="run folder (default telemetry.dir/finetune-*)")
    p.add_argument("--eval-episodes", type=int, default=6, help="held-out episodes, before "
                                                                "and after")
    p.add_argument("--split", choices=list(HELD_OUT_SEEDS), default=SPLIT,
                   help=f"the held-out plan: evaluation (seeds {HELD_OUT_SEEDS['evaluation']} + "
                        f"i, for final figures) or validation ({HELD_OUT_SEEDS['validation']} + i, "
                        "for choosing settings)")
    p.add_argument("--rate", type=float, default=20.0,
                   help="pace the lockstep loop at this rate, Hz (0: as fast as it goes)")
    p.add_argument("--density", choices=list(DENSITIES), default=None)
    p.add_argument("--pedestrians", type=int, default=None)
    p.add_argument("--network", action="store_true", help="the router sees RTT and misses")
    p.add_argument("--band", type=float, default=0.1, help="hysteresis band of the decision")
    p.add_argument("--swap-every", type=int, default=500, metavar="UPDATES")
    p.add_argument("--checkpoint-s", type=float, default=30.0)
    p.add_argument("--guard-margin", type=float, default=MARGIN,
                   help="how far below the best kept router's mean reward beside it a snapshot "
                        "may be and still be kept (default 0, chosen on validation episodes)")
    p.add_argument("--guard-window", type=int, default=WINDOW, metavar="TICKS",
                   help="ticks a snapshot drives on trial, and the best kept router beside it")
    p.add_argument("--guard-block", type=int, default=BLOCK, metavar="TICKS",
                   help="their turns during a trial: the comparison is paired over the same "
                        "stretch of road")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_finetune)
