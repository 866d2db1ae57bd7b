"""Where the trained critic's gap to the LQG is *not*: six probes, five on pre-training's held-out yardstick (issue 8).

    python benchmarks/critic_gap.py --weights W [--json] [--no-clone] [--residual [--observe-prior]]

``W/wac.npz`` as `wadc train` writes it. Every number is a held-out cost (:func:`wadc.control.training.heldout_cost`:
the 10 held-out disturbances at 50 ms, the report's 3 at 150 / 300 ms, the stage cost on R, learning off), split
at 50 ms into its speed part (the same runs scored with R -> 0) and its effort part. Lower is better.

1. ``gain``: the critic's decisions multiplied by c (clipped to +-u_max; the taps fed what is applied). If a
   higher gain were better on the objective, the actor's optimisation would have stopped short along the
   simplest direction there is.
2. ``lead``: each frame read ``lead`` seconds older than it is, so that the identifier predicts that much
   further ahead. If the prediction to the present lagged (the one-step identifier is sluggish: docs/critic-experiments.md,
   session 7), a lead would buy damping.
3. ``lqg_rate``: the LQG baseline designed at 60 Hz (as evaluated) and at 30 / 20 Hz, deciding once per its own
   period and holding its output in between (:class:`wadc.control.training.HeldLQG`; its instants are its own,
   not the critic's): whether deciding at the critic's 20 Hz costs the LQG its margin.
4. ``arx``: R^2 on held-out episodes of the best linear map from the critic's information state (its two speed
   frames and six action taps), with up to 12 speed frames, to the 20 Hz LQG's decisions along 40 episodes
   the LQG drives: whether the information state holds what the LQG acts on (0 frames: the action taps alone,
   the part an autoregression on the LQG's own past output explains).
5. ``clone``: that linear map as a controller (behaviour cloning of the 20 Hz LQG along 30 episodes it drives, on
   received frames: no prediction, no age), scored on the held-out yardstick *and* on the 26 nominal runs of
   `wadc evaluate` (IAE of omega_31, "better" = 1 % lower, as the suite counts it; an unstable run loses) beside
   the trained critic with learning off (`wac-frozen`, as the yardstick scores it) and the LQG, all without the
   latency schedule: whether pre-training's held-out objective ranks controllers as the evaluation does.
6. ``residual`` (``--residual``, about two minutes): the critic trained as a correction on the LQG
   (``train(prior=LQGController(...), init="zero")``: the LQG baseline as designed, 60 Hz, in the loop, the action
   network's output layer at zero, so that the initial policy is the LQG itself; the critic's taps, identifier
   and stage cost see only the correction, the LQG is part of the plant it learns), full budget, seed 0, scored
   like probe 5: whether the critic's training can improve on the LQG when it starts there. With
   ``--observe-prior`` (session 12, about eight minutes serially) the LQG's output at each decision is in the critic's x
   (its identifier predicts how the LQG reacts) and the stage cost charges the sum the plant is asked for, as
   the yardstick does (``train(..., observe_prior=True)``; online learning off, it is not compiled for that
   cost), trained as session 12's best variant: on the objective's R (``R_train=None``, the R the LQG is
   designed on), 30 iterations with a line search over 0.25 / 0.5 / 1 / 2 times the actor step.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from wadc.control.acd import AdaptiveCriticWAC
from wadc.control.loop import Supervisor
from wadc.control.lqr import LQGController, design_lqg
from wadc.control.training import (BUDGETS, LQG_OPERATING_POINT, TRAIN_STALE_AFTER, EpisodeTask, HeldLQG, SystemCache,
                                   heldout_cost, heldout_pmu, run_episode, run_episode_task, sample_disturbances, train)
from wadc.measurements.pmu import PMUConfig
from wadc.studies.evaluate import evaluate, suite
from wadc.studies.runner import Runner

ARX_SEED = 555          # disturbances of the ARX probe: neither training's nor the held-out seeds
CLONE_SEED = 777        # and of the clone's episodes


class LinearClone:
    """u = clip(K f) on f = (the newest ``frames`` scaled frames at the critic's decisions, its six action taps),
    deciding every ``decide_every`` frames as the critic does; with a ``labeller`` it also records (f, the
    labeller's decision) and, with ``drive``, lets the labeller act."""

    def __init__(self, wac: AdaptiveCriticWAC, frames: int = 2, K: np.ndarray | None = None):
        self.wac, self.frames, self.L = wac, frames, wac.config.u_taps
        self.channels = list(wac.channels)
        self.K = np.zeros((frames * wac.n_x + self.L * wac.n_u, wac.n_u)) if K is None else K
        self.labeller, self.drive, self.rows = None, False, []
        self.reset()

    def reset(self):
        self.calls, self.u = 0, np.zeros(self.wac.n_u)
        self.X, self.U = np.zeros((self.frames, self.wac.n_x)), np.zeros((self.L, self.wac.n_u))
        if self.labeller is not None:
            self.labeller.reset()

    def act(self, state):
        u_max = self.wac.config.u_max
        self.calls += 1
        if (self.calls - 1) % self.wac.config.decide_every:
            return self.u * u_max
        self.X = np.vstack([self.wac.scale_x(state), self.X[:-1]])
        f = np.concatenate([self.X.ravel(), self.U.ravel()])
        u = np.clip(f @ self.K, -1.0, 1.0)
        if self.labeller is not None:
            label = np.clip(self.labeller.act(state) / u_max, -1.0, 1.0)
            self.rows.append((f, label))
            u = label if self.drive else u
            self.labeller.applied(u * u_max)
        self.U = np.vstack([u, self.U[:-1]])
        self.u = u
        return u * u_max


def fit_clone(wac: AdaptiveCriticWAC, design, cache: SystemCache, n: int = 30) -> LinearClone:
    rows = []
    for d in sample_disturbances(n, CLONE_SEED):
        c = LinearClone(wac)
        c.labeller, c.drive = HeldLQG(design), True
        c.reset()
        run_episode(cache.get(d.wind, d.load), d, c, 8.0, heldout_pmu(0.05, 0),
                    supervisor=Supervisor(stale_after=TRAIN_STALE_AFTER, harm=None))
        rows += c.rows
    F, Y = np.array([f for f, _ in rows]), np.array([u for _, u in rows])
    K = np.linalg.solve(F.T @ F + 1e-4 * np.trace(F.T @ F) / F.shape[1] * np.eye(F.shape[1]), F.T @ Y)
    return LinearClone(wac, K=K)


def nominal_suite(controllers: dict) -> dict:
    """IAE of omega_31 on the 26 nominal runs of `wadc evaluate`, per controller (a name -> controller, 'lqr', or
    a critic run as `wac-frozen`: learning off); an unstable run's IAE is infinite."""
    cases = [c for c in suite() if c.group == "nominal"]
    out = {}
    for name, ctrl in controllers.items():
        key, weights = ("lqr", {}) if ctrl == "lqr" else ("wac-frozen", {"wac": ctrl})
        # no latency schedule (the clone has no linear realisation to certify); for the critic and the LQG it is 1
        # at the nominal 50-67 ms frame ages (summary.json of session 8's full `wadc evaluate`)
        ev = evaluate(controllers=[key], weights=weights, cases=cases, runner=Runner(serial=True), schedule=False)
        out[name] = {r["scenario"]: r["iae_omega31"] if r["stable"] else math.inf for r in ev.rows}
    return out


def against_lqr(iae: dict, name: str) -> dict:
    """``name``'s runs of :func:`nominal_suite` against the LQG's by the suite's rule (stable and 1 % lower, or
    against an unstable run; at least 1 % higher is worse, an unstable run against a stable one included)."""
    def better(v, ref):
        return v < math.inf and (ref == math.inf or v <= 0.99 * ref)

    def worse(v, ref):
        return ref < math.inf and v >= 1.01 * ref
    runs = iae[name]
    return {"better_than_lqr": sum(better(v, iae["lqr"][s]) for s, v in runs.items()),
            "worse_than_lqr": sum(worse(v, iae["lqr"][s]) for s, v in runs.items()),
            "unstable": sum(v == math.inf for v in runs.values()),
            "median_iae_to_lqr": float(np.median([v / iae["lqr"][s] for s, v in runs.items()])),
            "runs": len(runs)}


class GainWAC(AdaptiveCriticWAC):
    gain = 1.0

    def correction(self, state):
        super().correction(state)
        if (self.calls - 1) % self.config.decide_every == 0:
            self.last_u = np.clip(self.last_u * self.gain, -1.0, 1.0)
        return self.last_u * self.config.u_max


class LeadWAC(AdaptiveCriticWAC):
    lead = 0.0

    def correction(self, state):
        return super().correction(dataclasses.replace(state, timestamp=state.timestamp - self.lead))


def variant(ctrl: AdaptiveCriticWAC, cls, **attrs) -> AdaptiveCriticWAC:
    out = copy.deepcopy(ctrl)
    out.__class__ = cls
    out.learning = False
    for k, v in attrs.items():
        setattr(out, k, v)
    return out


def costs(controller, yardstick: AdaptiveCriticWAC, speed_only: AdaptiveCriticWAC, cache: SystemCache) -> dict:
    total = heldout_cost(controller, yardstick, cache=cache)
    speed = heldout_cost(controller, speed_only, cache=cache)
    return {"objective": total, "speed": speed, "effort": total - speed,
            "150ms": heldout_cost(controller, yardstick, latency=0.15, cache=cache),
            "300ms": heldout_cost(controller, yardstick, latency=0.3, cache=cache)}


def arx_r2(wac: AdaptiveCriticWAC, design, cache: SystemCache, frames=(0, 1, 2, 4, 12), n: int = 40) -> dict:
    rows = []
    for d in sample_disturbances(n, ARX_SEED):
        task = EpisodeTask(d, copy.deepcopy(wac), heldout_pmu(0.05, 0), 8.0, record=True, behaviour=HeldLQG(design))
        rows += [(S, U) for S, U, _, _ in run_episode_task(task, cache).rows]
    nx, nu, L = wac.n_x, wac.n_u, wac.config.u_taps

    def features(S, m):
        X = [S[:, :nx], S[:, nx:2 * nx]] + [np.vstack([np.zeros((j - 1, nx)), S[:-(j - 1), nx:2 * nx]])
                                            for j in range(2, m)]
        return np.hstack(X[:m] + [S[:, 2 * nx:2 * nx + L * nu]])
    fit_rows, test_rows = rows[:len(rows) * 7 // 10], rows[len(rows) * 7 // 10:]
    out = {}
    for m in frames:
        A = np.vstack([features(S, m) for S, _ in fit_rows])
        Y = np.vstack([U for _, U in fit_rows])
        K = np.linalg.solve(A.T @ A + 1e-6 * np.trace(A.T @ A) / A.shape[1] * np.eye(A.shape[1]), A.T @ Y)
        At = np.vstack([features(S, m) for S, _ in test_rows])
        Yt = np.vstack([U for _, U in test_rows])
        r2 = 1 - ((Yt - At @ K) ** 2).sum(0) / ((Yt - Yt.mean(0)) ** 2).sum(0)
        out[m] = dict(zip(wac.channels, np.round(r2, 3).tolist()))
    return out


def residual_probe(wac: AdaptiveCriticWAC, speed_only: AdaptiveCriticWAC, cache: SystemCache,
                   observe: bool = False) -> dict:
    from wadc.studies.paper import acd_config
    config, _ = acd_config("wac", 0)
    budget = dict(BUDGETS["full"])
    if observe:
        config.learn_online, config.R_train = False, None     # online learning is not built for it
        budget.update(n_iter=30, step_scales=(0.25, 0.5, 1.0, 2.0))
    design = design_lqg(cache.get(*LQG_OPERATING_POINT), PMUConfig(rate=60.0, latency=0.05))
    ctrl, rep = train(config, init="zero", seed=0, cache=cache, prior=LQGController(design), observe_prior=observe,
                      **budget)
    ctrl.learning = False
    out = {"heldout_cost_init": rep.heldout_cost_init, "heldout_cost_trained": rep.heldout_cost_trained,
           "rejected": rep.rejected, **costs(ctrl, wac, speed_only, cache)}
    out.update(against_lqr(nominal_suite({"residual": ctrl, "lqr": "lqr"}), "residual"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, required=True, help="folder with wac.npz (wadc train)")
    ap.add_argument("--gains", default="0.8,1,1.25,1.5,2")
    ap.add_argument("--leads", default="-0.025,0,0.025,0.05,0.1", help="seconds")
    ap.add_argument("--no-clone", dest="clone", action="store_false", help="skip probe 5 (about a minute)")
    ap.add_argument("--residual", action="store_true", help="run probe 6 (about two minutes)")
    ap.add_argument("--observe-prior", action="store_true", help="probe 6 with the LQG's output in the critic's "
                    "state and its cost on the sum")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.observe_prior and not args.residual:
        ap.error("--observe-prior is a variant of probe 6: give --residual too")
    t0, load0 = time.perf_counter(), os.getloadavg()[0]
    wac = AdaptiveCriticWAC.load(args.weights / "wac.npz")
    wac.learning = False
    speed_only = copy.deepcopy(wac)
    speed_only.config.R, speed_only.config.R_train = 1e-12, None
    cache = SystemCache()
    out = {"gain": {}, "lead": {}, "lqg_rate": {}}
    for g in map(float, args.gains.split(",")):
        out["gain"][g] = costs(variant(wac, GainWAC, gain=g), wac, speed_only, cache)
    for lead in map(float, args.leads.split(",")):
        out["lead"][lead] = costs(variant(wac, LeadWAC, lead=lead), wac, speed_only, cache)
    plant = cache.get(*LQG_OPERATING_POINT)
    for rate in (60.0, 30.0, 20.0):
        design = design_lqg(plant, PMUConfig(rate=rate, latency=0.05))
        out["lqg_rate"][rate] = costs(LQGController(design) if rate == 60.0 else HeldLQG(design), wac, speed_only,
                                      cache)
        if rate == 20.0:
            out["arx"] = arx_r2(wac, design, cache)
            if args.clone:
                clone = fit_clone(wac, design, cache)
                clone.learning = False
                out["clone"] = costs(clone, wac, speed_only, cache)
                iae = nominal_suite({"wac": wac, "clone": clone, "lqr": "lqr"})
                out["nominal_suite"] = {name: against_lqr(iae, name) for name in ("wac", "clone")}
    if args.residual:
        out["residual"] = residual_probe(wac, speed_only, cache, observe=args.observe_prior)
    out["wall_s"], out["load"] = time.perf_counter() - t0, [load0, os.getloadavg()[0]]
    if args.json:
        print(json.dumps(out, indent=1))
        return
    for probe in ("gain", "lead", "lqg_rate"):
        for k, c in out[probe].items():
            print(f"{probe} {k:>6}: objective {c['objective']:.4f} (speed {c['speed']:.4f}, effort {c['effort']:.4f}) "
                  f"150 ms {c['150ms']:.4f} 300 ms {c['300ms']:.4f}")
    for m, r2 in out["arx"].items():
        print(f"arx, {m:2d} speed frames: R^2 {r2}")
    if "clone" in out:
        c = out["clone"]
        print(f"clone: objective {c['objective']:.4f} (speed {c['speed']:.4f}, effort {c['effort']:.4f}) "
              f"150 ms {c['150ms']:.4f} 300 ms {c['300ms']:.4f}")
        for name, r in out["nominal_suite"].items():
            print(f"nominal suite, {name}: better than the LQG in {r['better_than_lqr']} of {r['runs']}, "
                  f"median IAE / LQG {r['median_iae_to_lqr']:.3f}, unstable {r['unstable']}")
    if "residual" in out:
        r = out["residual"]
        print(f"residual on the LQG{' (observing it)' if args.observe_prior else ''}: held-out {r['heldout_cost_init']:.4f} -> {r['heldout_cost_trained']:.4f} "
              f"(iterations rejected {r['rejected']}); objective {r['objective']:.4f} (speed {r['speed']:.4f}, "
              f"effort {r['effort']:.4f}); nominal suite: better than the LQG in {r['better_than_lqr']} of {r['runs']}, "
              f"worse in {r['worse_than_lqr']}, median IAE / LQG {r['median_iae_to_lqr']:.3f}")
    print(f"{out['wall_s']:.0f} s, load {out['load'][0]:.2f} -> {out['load'][1]:.2f}")


if __name__ == "__main__":
    main()
