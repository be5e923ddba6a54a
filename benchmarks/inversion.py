"""Case 4 of the paper beam on the FE model: softscope's inversion against peer optimisers.

    python3 benchmarks/inversion.py              # 300 simulations per method, all peers
    python3 benchmarks/inversion.py --quick      # 150 simulations per method
    pip install smac scikit-optimize optuna      # the peers (the "bench" extra)

Same forward model for everyone (fem.forward.ForwardModel of the paper beam, E_b = 1e3 Pa,
E_a = 1e6 Pa, box [30, 50] mm, 3 lift levels, noise-free data, 12 x 4 x 2 hex8 by default),
same search space (moduli 1e2-1e10 Pa in log10, C in [0, 50] mm, W in [0, 25] mm), same
budget and batches of 10 simulations run on the same 2 worker processes. Peers minimise
log10(chi2) (the log-scaled loss softscope's forest sees too); a failed simulation is told
as the worst loss seen so far.

Methods: softscope (inversion.optimize: RF-BO with MGF, then the least-squares polish;
``softscope@150`` the same with the budget of 150, whose polish starts earlier;
``softscope-bo`` the forest BO alone, a scalar-loss optimiser like the peers),
SMAC3 (HyperparameterOptimizationFacade: random forest + log EI), scikit-optimize
``forest_minimize``'s optimiser (``Optimizer(base_estimator="RF")``, batch by constant liar),
Optuna TPE (constant liar), random search.

Prints, per method, the simulations needed until one evaluated point has E_b, E_a and
C - W all within 0.2 % of the truth (the identifiable parameters: W is not, the box touches
the end; the label-swapped beam, E_b = 1e6 with a box [0, 30] of E_a = 1e3, counts as well
and is flagged), and the optimiser overhead per batch of 10 at 500 evaluated points. The
last line is machine-readable:

    inversion: case=4 sims_to_0.2pct=<n> best_peer=<name> best_peer_sims=<n or none>
    overhead_s_per_batch=<x>
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from fem.forward import ForwardModel, paper_beam_problem
from inversion import (
    BayesOptimizer,
    ObservationBlock,
    Observations,
    Real,
    Space,
    make_executor,
    optimize,
)

TRUE = {"E_b": 1e3, "E_a": 1e6, "C": 40.0, "W": 10.0}
SPACE = Space([Real("E_b", 1e2, 1e10, log=True, unit="Pa"),
               Real("E_a", 1e2, 1e10, log=True, unit="Pa"),
               Real("C", 0.0, 50.0, unit="mm"), Real("W", 0.0, 25.0, unit="mm")])
TOL = 2e-3


def hit(p: dict[str, float]) -> str | None:
    """'direct' / 'swapped' when E_b, E_a and the inner edge are within 0.2 %, else None."""
    def rel(a, b):
        return abs(a / b - 1.0)
    if rel(p["E_b"], 1e3) < TOL and rel(p["E_a"], 1e6) < TOL and \
            rel(p["C"] - p["W"], 30.0) < TOL:
        return "direct"
    if rel(p["E_b"], 1e6) < TOL and rel(p["E_a"], 1e3) < TOL and \
            rel(p["C"] + p["W"], 30.0) < TOL:
        return "swapped"
    return None


def make_problem(mesh: tuple[int, int, int]) -> tuple[ForwardModel, Observations]:
    model = ForwardModel(paper_beam_problem(n_levels=3, mesh=mesh, **TRUE))
    y = model({})
    obs = Observations([ObservationBlock("pins", y["pins"], 0.01),
                        ObservationBlock("force", y["force"], 1e-5)])
    return model, obs


class Evaluator:
    """Runs batches on the shared executor; records every evaluation in order."""

    def __init__(self, executor: Any, obs: Observations):
        self.exe = executor
        self.obs = obs
        self.history: list[tuple[dict[str, float], float | None]] = []
        self.worst = 0.0

    def batch(self, params: list[dict[str, float]]) -> list[float]:
        """log10 chi2 per point (failed: the worst loss seen), in the given order."""
        out: dict[int, float | None] = {}
        for o in self.exe.run(list(enumerate(params))):
            chi2 = None
            if o.ok:
                try:
                    r = self.obs.residuals(o.value)
                    chi2 = float(r @ r)
                except Exception:  # noqa: BLE001 - a wrong-shaped prediction is a failure
                    chi2 = None
            out[o.key] = chi2
        losses = []
        for i, p in enumerate(params):
            c = out.get(i)
            self.history.append((p, c))
            if c is None:
                losses.append(self.worst)
            else:
                v = math.log10(max(c, 1e-30))
                self.worst = max(self.worst, v)
                losses.append(v)
        return losses

    def sims_to_hit(self) -> tuple[int | None, str | None]:
        for i, (p, c) in enumerate(self.history):
            if c is not None:
                h = hit(p)
                if h:
                    return i + 1, h
        return None, None


# --------------------------------------------------------------------------- methods
def run_softscope(ev: Evaluator, model, budget: int, seed: int, polish: bool = True) -> None:
    res = optimize(model, SPACE, ev.obs, budget=budget, batch_size=10, executor=ev.exe,
                   seed=seed, polish=polish, identify=polish)
    done = sorted((t for t in res.trials if t.status != "pending"),
                  key=lambda t: (t.t_end or 0.0, t.trial_id))
    ev.history = [(dict(t.params), t.loss if t.status == "ok" else None) for t in done]
    ev.result = res


def run_random(ev: Evaluator, budget: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    while len(ev.history) < budget:
        Z = SPACE.sample(min(10, budget - len(ev.history)), rng, method="random")
        ev.batch([SPACE.from_search(z) for z in Z])


def _smac(seed: int, budget: int):
    from ConfigSpace import ConfigurationSpace, Float
    from smac import HyperparameterOptimizationFacade, Scenario

    cs = ConfigurationSpace(seed=seed)
    cs.add([Float("E_b", (1e2, 1e10), log=True), Float("E_a", (1e2, 1e10), log=True),
            Float("C", (0.0, 50.0)), Float("W", (0.0, 25.0))])
    out = tempfile.mkdtemp(prefix="smac_")
    sc = Scenario(cs, deterministic=True, n_trials=budget + 600, seed=seed,
                  output_directory=out)

    def target(config, seed: int = 0) -> float:  # never called: we ask and tell
        raise RuntimeError("ask/tell only")

    return HyperparameterOptimizationFacade(sc, target, overwrite=True, logging_level=40)


def run_smac(ev: Evaluator, budget: int, seed: int) -> None:
    from smac.runhistory.dataclasses import TrialValue

    smac = _smac(seed, budget)
    while len(ev.history) < budget:
        infos = [smac.ask() for _ in range(min(10, budget - len(ev.history)))]
        losses = ev.batch([dict(i.config) for i in infos])
        for i, v in zip(infos, losses):
            smac.tell(i, TrialValue(cost=v))


def _skopt(seed: int):
    from skopt import Optimizer
    from skopt.space import Real as SkReal

    dims = [SkReal(1e2, 1e10, prior="log-uniform", name="E_b"),
            SkReal(1e2, 1e10, prior="log-uniform", name="E_a"),
            SkReal(0.0, 50.0, name="C"), SkReal(0.0, 25.0, name="W")]
    # forest_minimize's defaults: RF, EI, 10 initial points
    return Optimizer(dims, base_estimator="RF", acq_func="EI", n_initial_points=10,
                     random_state=seed)


def run_skopt(ev: Evaluator, budget: int, seed: int) -> None:
    opt = _skopt(seed)
    names = ("E_b", "E_a", "C", "W")
    while len(ev.history) < budget:
        xs = opt.ask(n_points=min(10, budget - len(ev.history)))
        losses = ev.batch([dict(zip(names, map(float, x))) for x in xs])
        opt.tell(xs, losses)


def _optuna(seed: int):
    import optuna
    from optuna.distributions import FloatDistribution

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=seed,
                                                                   constant_liar=True))
    dists = {"E_b": FloatDistribution(1e2, 1e10, log=True),
             "E_a": FloatDistribution(1e2, 1e10, log=True),
             "C": FloatDistribution(0.0, 50.0), "W": FloatDistribution(0.0, 25.0)}
    return study, dists


def run_optuna(ev: Evaluator, budget: int, seed: int) -> None:
    study, dists = _optuna(seed)
    while len(ev.history) < budget:
        trials = [study.ask(dists) for _ in range(min(10, budget - len(ev.history)))]
        losses = ev.batch([dict(t.params) for t in trials])
        for t, v in zip(trials, losses):
            study.tell(t, v)


# --------------------------------------------------------------------------- overhead
def _proxy_losses(n: int, seed: int = 0) -> tuple[np.ndarray, list[dict[str, float]],
                                                   np.ndarray]:
    """n random points and a smooth proxy log-loss (the overhead does not depend on it)."""
    rng = np.random.default_rng(seed)
    Z = SPACE.sample(n, rng, method="random")
    zt = SPACE.to_search(TRUE)
    u = (Z - zt) / (SPACE.upper - SPACE.lower)
    loss = np.log10(1e-12 + (u ** 2).sum(1) + 10 * (u[:, 2] - u[:, 3]) ** 2)
    return Z, [SPACE.from_search(z) for z in Z], loss


def overhead(n_points: int = 500) -> dict[str, float]:
    """Seconds to ask for (and tell) one batch of 10 with n_points already evaluated."""
    _, P, L = _proxy_losses(n_points)
    out: dict[str, float] = {}
    opt = BayesOptimizer(SPACE, batch_size=10, n_initial=n_points, seed=0)
    for t, v in zip(opt.ask(n_points), 10.0 ** L):
        opt.tell(t.trial_id, loss=float(v))
    t0 = time.perf_counter()
    for t in opt.ask():
        opt.tell(t.trial_id, loss=1.0)
    out["softscope"] = time.perf_counter() - t0
    peers = available_peers()
    if "smac" in peers:
        from ConfigSpace import Configuration
        from smac.runhistory.dataclasses import TrialInfo, TrialValue

        smac = _smac(0, n_points)
        for p, v in zip(P, L):
            cfg = Configuration(smac.scenario.configspace, values=p)
            smac.tell(TrialInfo(cfg, seed=0), TrialValue(cost=float(v)))
        t0 = time.perf_counter()
        infos = [smac.ask() for _ in range(10)]
        for i in infos:
            smac.tell(i, TrialValue(cost=1.0))
        out["smac"] = time.perf_counter() - t0
    if "skopt" in peers:
        opt2 = _skopt(0)
        opt2.tell([list(p.values()) for p in P], list(map(float, L)))
        t0 = time.perf_counter()
        xs = opt2.ask(n_points=10)
        opt2.tell(xs, [1.0] * 10)
        out["skopt"] = time.perf_counter() - t0
    if "optuna" in peers:
        import optuna

        study, dists = _optuna(0)
        study.add_trials([optuna.trial.create_trial(params=p, distributions=dists, value=float(v))
                          for p, v in zip(P, L)])
        t0 = time.perf_counter()
        trials = [study.ask(dists) for _ in range(10)]
        for t in trials:
            study.tell(t, 1.0)
        out["optuna"] = time.perf_counter() - t0
    return out


def available_peers() -> list[str]:
    found = []
    for name, mod in (("smac", "smac"), ("skopt", "skopt"), ("optuna", "optuna")):
        try:
            __import__(mod)
            found.append(name)
        except ImportError:
            pass
    return found


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="150 simulations per method")
    ap.add_argument("--budget", type=int, help="simulations per method (default 300)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mesh", default="12,4,2", help="FE cells NX,NY,NZ (default 12,4,2)")
    ap.add_argument("--methods", help="comma-separated subset of softscope,smac,skopt,"
                    "optuna,random")
    a = ap.parse_args(argv)
    budget = a.budget or (150 if a.quick else 300)
    mesh = tuple(int(v) for v in a.mesh.split(","))
    model, obs = make_problem(mesh)
    peers = available_peers()
    # softscope-bo: the forest BO alone (no least-squares polish), a scalar-loss optimiser
    # like the peers; the polish uses the residual vector, which the peers never see
    methods = ["softscope", "softscope-bo"] + peers + ["random"]
    if budget > 150:
        # optimize() gives the polish min(25 (p + 1), 0.6 budget) and the BO the rest, so a
        # larger budget starts the polish later: show the 150 split as well
        methods.insert(1, "softscope@150")
    if a.methods:
        methods = [m for m in a.methods.split(",") if m in methods]
    missing = sorted({"smac", "skopt", "optuna"} - set(peers))
    print(f"case 4, paper beam on {mesh[0]} x {mesh[1]} x {mesh[2]} hex8, 3 lift levels, "
          f"budget {budget}, batches of 10 on 2 worker processes, seed {a.seed}"
          + (f"; not installed: {', '.join(missing)}" if missing else ""))
    exe = make_executor(model, "processes", n_workers=2)
    results: dict[str, tuple[int | None, str | None, float, float]] = {}
    try:
        list(exe.run([(0, {})]))   # start the workers before any clock runs
        for m in methods:
            ev = Evaluator(exe, obs)
            t0 = time.perf_counter()
            if m == "softscope":
                run_softscope(ev, model, budget, a.seed)
            elif m == "softscope@150":
                run_softscope(ev, model, 150, a.seed)
            elif m == "softscope-bo":
                run_softscope(ev, model, budget, a.seed, polish=False)
            elif m == "random":
                run_random(ev, budget, a.seed)
            else:
                {"smac": run_smac, "skopt": run_skopt, "optuna": run_optuna}[m](
                    ev, budget, a.seed)
            wall = time.perf_counter() - t0
            n, kind = ev.sims_to_hit()
            ok = [c for _, c in ev.history if c is not None]
            best = min(ok) if ok else float("nan")
            results[m] = (n, kind, wall, best)
            extra = ""
            if m in ("softscope", "softscope@150"):
                res = ev.result
                extra = (f"; report: E_b {res.status['E_b']}, W {res.status['W']}"
                         f" ({res.n_evaluations} simulations of "
                         f"{150 if m == 'softscope@150' else budget})")
            print(f"  {m:13s}: {'not reached' if n is None else f'{n:4d} simulations'} to "
                  f"0.2 % on E_b, E_a, C - W{' (label-swapped beam)' if kind == 'swapped' else ''}"
                  f"; best chi2 {best:.3g} in {len(ev.history)}; {wall:.0f} s{extra}",
                  flush=True)
    finally:
        exe.close()
    ov = overhead(500)
    print("optimiser overhead, ask + tell of a batch of 10 with 500 evaluated points: "
          + ", ".join(f"{k} {v:.2f} s" for k, v in ov.items()))
    peer_hits = {m: r[0] for m, r in results.items()
                 if not m.startswith("softscope") and r[0] is not None}
    if peer_hits:
        best_peer = min(peer_hits, key=peer_hits.get)
        best_n: Any = peer_hits[best_peer]
    else:
        # nobody reached it: the peer with the lowest chi2
        cands = [m for m in results if not m.startswith("softscope")]
        best_peer = min(cands, key=lambda m: results[m][3]) if cands else "none"
        best_n = "none"
    n_soft = results.get("softscope", (None,))[0]
    print(f"inversion: case=4 sims_to_0.2pct={n_soft if n_soft is not None else 'none'} "
          f"best_peer={best_peer} best_peer_sims={best_n} "
          f"overhead_s_per_batch={ov['softscope']:.3f}")
    return {"results": results, "overhead": ov}


if __name__ == "__main__":
    main()
