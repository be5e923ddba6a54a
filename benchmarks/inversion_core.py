"""Benchmarks of the inversion core; prints figures (no asserts).

    python3 benchmarks/inversion_core.py            # everything (~2-4 min on 2 busy cores)
    python3 benchmarks/inversion_core.py --quick    # overhead + 3 seeds per case

1. Optimiser overhead: one ``ask()`` of a batch of 10 (forest fit + acquisition search) with
   500 evaluated points, for every acquisition.
2. Beam-like problem (inversion.problems.BeamLike, noise-free data, budget 150): fraction of
   seeds reaching < 0.2 % relative error on E_b, E_a and the inner edge C - W, with and
   without the box touching the free end; without the force, the fraction whose report says
   E_b is not identifiable while giving E_a/E_b.
3. Parallel Jacobian: wall time of one finite-difference Jacobian (p + 1 = 5 simulations of
   0.3 s) serially and on 2 worker processes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from inversion import BayesOptimizer, ProcessExecutor, SerialExecutor, optimize  # noqa: E402
from inversion.api import Runner  # noqa: E402
from inversion.polish import finite_difference_jacobian  # noqa: E402
from inversion.problems import BeamLike, beam_space  # noqa: E402


def overhead(n_points: int = 500, repeats: int = 3) -> None:
    sp = beam_space()
    model = BeamLike()
    obs = model.observations(dict(E_b=2e5, E_a=4e4, C=30.0, W=8.0))
    rng = np.random.default_rng(0)
    Z = sp.sample(n_points, rng, method="random")
    losses = [float((lambda r: r @ r)(obs.residuals(model(sp.from_search(z))))) for z in Z]
    print(f"1. optimiser overhead: ask() of a batch of 10 with {n_points} evaluated points "
          f"(4 parameters, 64 trees)")
    for acq in ("mgf", "ei", "lcb"):
        times, fits = [], []
        for r in range(repeats):
            opt = BayesOptimizer(sp, acquisition=acq, batch_size=10, n_initial=n_points, seed=r)
            for t, loss in zip(opt.ask(n_points), losses):
                opt.tell(t.trial_id, loss=loss)
            t0 = time.perf_counter()
            opt.ask()
            times.append(time.perf_counter() - t0)
            fits.append(opt.last_fit_seconds)
        print(f"   {acq:4s}: {np.median(times):.3f} s per batch "
              f"(forest fit {np.median(fits):.3f} s; median of {repeats})")


def beam(seeds: range) -> None:
    cases = [("with force, interior box", True, dict(E_b=2e5, E_a=4e4, C=30.0, W=8.0)),
             ("with force, box at the free end", True, dict(E_b=2e5, E_a=4e4, C=40.0, W=15.0)),
             ("with force, stiff interior box", True, dict(E_b=2e5, E_a=1e6, C=30.0, W=8.0))]
    print(f"2. beam-like problem, budget 150, batch 10, seeds {seeds.start}..{seeds.stop - 1}")
    for name, force, truth in cases:
        model = BeamLike(with_force=force)
        obs = model.observations(truth)
        ok, evals, wall = 0, [], []
        for s in seeds:
            t0 = time.perf_counter()
            res = optimize(model, beam_space(), obs, budget=150, executor="serial", seed=s)
            wall.append(time.perf_counter() - t0)
            b = res.best_params
            err = max(abs(b["E_b"] / truth["E_b"] - 1), abs(b["E_a"] / truth["E_a"] - 1),
                      abs((b["C"] - b["W"]) / (truth["C"] - truth["W"]) - 1))
            ok += err < 2e-3
            evals.append(res.n_evaluations)
        print(f"   {name}: {ok}/{len(seeds)} seeds < 0.2 % error; simulations median "
              f"{int(np.median(evals))} (max {max(evals)}); optimiser wall time median "
              f"{np.median(wall):.1f} s")
    model = BeamLike(with_force=False)
    truth = dict(E_b=2e5, E_a=4e4, C=40.0, W=15.0)
    obs = model.observations(truth)
    said, ratio_ok = 0, 0
    for s in seeds:
        res = optimize(model, beam_space(), obs, budget=150, executor="serial", seed=s)
        said += "E_b: not identifiable" in res.summary()
        ratio_ok += abs(res.best_params["E_a"] / res.best_params["E_b"] / 0.2 - 1) < 2e-3
    print(f"   without force, box at the end: {said}/{len(seeds)} report 'E_b: not identifiable'; "
          f"{ratio_ok}/{len(seeds)} recover E_a/E_b within 0.2 % (the others found the "
          f"label-swapped or a local optimum)")


class Slow:
    def __init__(self, pause: float):
        self.pause = pause
        self.model = BeamLike()

    def __call__(self, p):
        time.sleep(self.pause)
        return self.model(p)


def parallel_jacobian(pause: float = 0.3) -> None:
    sp = beam_space()
    obs = BeamLike().observations(dict(E_b=2e5, E_a=4e4, C=30.0, W=8.0))
    z = sp.to_search(dict(E_b=2.1e5, E_a=4.2e4, C=29.0, W=8.5))
    print(f"3. one finite-difference Jacobian = p + 1 = 5 simulations of {pause} s")
    for name, exe in (("serial", SerialExecutor(Slow(pause))),
                      ("2 worker processes", ProcessExecutor(Slow(pause), n_workers=2))):
        with exe:
            opt = BayesOptimizer(sp)
            runner = Runner(opt, exe, obs, budget=100)
            evaluate, _ = runner.evaluator("polish")
            if hasattr(exe, "_ensure_pool"):
                exe._ensure_pool()  # start the workers outside the timing
            t0 = time.perf_counter()
            finite_difference_jacobian(evaluate, z, np.arange(4), sp.lower, sp.upper)
            print(f"   {name}: {time.perf_counter() - t0:.2f} s")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 seeds per beam case")
    args = ap.parse_args(argv)
    overhead()
    beam(range(3) if args.quick else range(8))
    parallel_jacobian()


if __name__ == "__main__":
    main()
