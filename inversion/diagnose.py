"""Diagnose model discrepancy: is the misfit noise or missing physics; where; which physics;
add it, refit, and show the fit improve.

The method (see docs/inversion.md, "Diagnosis"):

1. **Detect**: normalised residuals r = (y - m) / sigma at the base fit. Two tests at a
   false-alarm rate ``alpha`` (split between them): chi-square with n - p degrees of
   freedom, and a structure test (the lag-1 autocorrelation of the residuals in time, per
   pin and axis, which pure noise does not have). sigma is checked against the data: the
   noise is also estimated from second differences in time (MAD / sqrt(6)) and the larger
   of the two is used; both are reported.
2. **Locate**: per pin, per phase of the load (loading, hold, unloading) and per axis RMS,
   and the SVD modes of the (pin x axis, frame) residual matrix.
3. **Rank** the library of candidate effects by a score (Rao / Lagrange multiplier) test at
   each candidate's null value, with its sensitivity projected orthogonal to what the base
   parameters can absorb: S~ = (I - J J^+) S, T = U^T (S~^T S~)^-1 U, U = S~^T r. T is the
   chi-square drop a linearised effect would buy; |S~| / |S| near 0 means the moduli can
   mimic the effect, and it is not named.
4. **Refit** the best few with base + effect parameters (trust-region least squares from
   the Gauss-Newton step) and accept by a likelihood-ratio test at alpha / K and a lower BIC;
   then detect again, allowing a second effect. If nothing passes: "unexplained", with where.

A candidate is a small :class:`Candidate`: a name, the forward-model parameters it adds with
their null values and bounds, and a one-line physical explanation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy import optimize, stats

from softscope.errors import ComputationError, InputError

from .observations import Observations
from .space import Space


@dataclass(frozen=True)
class EffectParameter:
    """One parameter of a candidate: forward-model name, null value, bounds, FD step."""

    name: str
    null: float
    lower: float
    upper: float
    step: float
    unit: str = ""


@dataclass(frozen=True)
class Candidate:
    """A model extension: parameters with null values at which it is the base model.

    ``one_sided``: the null sits on a bound (density >= 0, slip >= 0 ...) and only one
    direction is physical; the score test is then one-sided.
    """

    name: str
    parameters: tuple[EffectParameter, ...]
    explanation: str
    one_sided: bool = False

    @property
    def dim(self) -> int:
        return len(self.parameters)

    def null(self) -> dict[str, float]:
        return {p.name: p.null for p in self.parameters}


#: The library of named candidate effects (parameters of :class:`fem.forward.ForwardModel`).
LIBRARY: tuple[Candidate, ...] = (
    Candidate("gravity", (EffectParameter("density", 0.0, 0.0, 5000.0, 100.0, "kg/m^3"),),
              "the specimen sags under its own weight before and during the test", True),
    Candidate("clamp_slip", (EffectParameter("clamp_slip", 0.0, -3.0, 3.0, 0.05, "mm"),),
              "the clamped ends slide towards the centre as the specimen is pulled"),
    Candidate("viscoelastic", (EffectParameter("visco_g", 0.0, 0.0, 5.0, 0.05, ""),),
              "the matrix relaxes in time (loading and unloading differ)", True),
    Candidate("compressibility", (EffectParameter("nu", 0.5, 0.3, 0.5, -0.01, ""),),
              "the material is compressible (Poisson's ratio below 0.5)", True),
    Candidate("actuator_error", (EffectParameter("lift_scale", 1.0, 0.7, 1.3, 0.01, ""),
                                 EffectParameter("lift_offset", 0.0, -3.0, 3.0, 0.05, "mm")),
              "the actuator's real motion differs from the reported one (scale, offset)"),
    Candidate("camera_time_offset", (EffectParameter("time_offset", 0.0, -0.2, 0.2, 0.005,
                                                     "s"),),
              "the recording is shifted in time against the reported load history"),
    Candidate("membrane_offset", (EffectParameter("membrane_dz", 0.0, 0.0, 2.0, 0.05, "mm"),),
              "the stiff membrane sits above the bottom face (material flowed under it)", True),
)


def library(exclude: Sequence[str] = ()) -> tuple[Candidate, ...]:
    unknown = set(exclude) - {c.name for c in LIBRARY}
    if unknown:
        raise InputError(f"unknown candidate effect(s) {sorted(unknown)}; the library has "
                         f"{[c.name for c in LIBRARY]}")
    return tuple(c for c in LIBRARY if c.name not in exclude)


# ---------------------------------------------------------------------- evaluation
class _Evaluator:
    """Residual vectors for parameter dicts, run in batches (parallel through an executor)."""

    def __init__(self, simulate, observations: Observations, fixed: Mapping[str, float],
                 executor=None):
        self.simulate = simulate
        self.obs = observations
        self.fixed = dict(fixed)
        self.executor = executor
        self.count = 0
        self.last_error: str | None = None

    def batch(self, params_list: Sequence[Mapping[str, float]]) -> list[np.ndarray | None]:
        jobs = [(i, {**self.fixed, **p}) for i, p in enumerate(params_list)]
        self.count += len(jobs)
        out: list[np.ndarray | None] = [None] * len(jobs)
        if self.executor is None:
            for i, p in jobs:
                try:
                    out[i] = self.obs.residuals(self.simulate(p))
                except Exception as exc:  # noqa: BLE001 - a failed simulation is a None
                    self.last_error = f"{type(exc).__name__}: {exc}"
            return out
        for o in self.executor.run(jobs):
            if o.ok:
                try:
                    out[o.key] = self.obs.residuals(o.value)
                except Exception as exc:  # noqa: BLE001
                    self.last_error = f"{type(exc).__name__}: {exc}"
            else:
                self.last_error = o.error
        return out


# ---------------------------------------------------------------------- detect / locate
def estimate_noise(y_pins: np.ndarray) -> float:
    """Noise per coordinate from second differences in time (MAD / sqrt(6)), mm.

    y_pins : (T, P, 3). Smooth motion cancels in the second difference; white noise of
    sigma gives a second difference of sigma * sqrt(6)."""
    d2 = np.diff(np.asarray(y_pins, float), n=2, axis=0)
    d2 = d2[np.isfinite(d2)]
    if d2.size < 10:
        return float("nan")
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0))


def structure_statistic(R: np.ndarray) -> tuple[float, float]:
    """Lag-1 autocorrelation in time of residuals R (T, P, 3) and its one-sided p-value
    under white noise (z = rho sqrt(N))."""
    a, b = R[1:], R[:-1]
    ok = np.isfinite(a) & np.isfinite(b)
    num = float(np.sum(a[ok] * b[ok]))
    den = float(np.sum(R[np.isfinite(R)] ** 2))
    n = int(ok.sum())
    if n < 10 or den == 0:
        return 0.0, 1.0
    rho = num / den
    return rho, float(stats.norm.sf(rho * np.sqrt(n)))


def phases(lift: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """Label each frame loading / hold / unloading / rest from the lift (T,)."""
    lift = np.asarray(lift, float)
    d = np.gradient(lift)
    span = max(np.ptp(lift), 1e-12)
    lab = np.where(d > tol * span, "loading", np.where(d < -tol * span, "unloading", "hold"))
    lab = np.where(np.abs(lift - lift.min()) < tol * span, "rest", lab)
    return lab


def locate(R: np.ndarray, lift: np.ndarray | None = None, n_modes: int = 2) -> dict[str, Any]:
    """Where the normalised pin residuals R (T, P, 3) are: per pin, phase, axis, SVD modes."""
    T, P, _ = R.shape
    Rz = np.nan_to_num(R)
    per_pin = np.sqrt(np.mean(Rz ** 2, axis=(0, 2)))
    per_axis = {a: float(np.sqrt(np.mean(Rz[:, :, i] ** 2))) for i, a in enumerate("xyz")}
    out: dict[str, Any] = {"rms_per_pin": per_pin.tolist(), "rms_per_axis": per_axis}
    if lift is not None:
        lab = phases(lift)
        out["rms_per_phase"] = {ph: float(np.sqrt(np.mean(Rz[lab == ph] ** 2)))
                                for ph in ("loading", "hold", "unloading", "rest")
                                if np.any(lab == ph)}
    M = Rz.transpose(1, 2, 0).reshape(P * 3, T)
    U, s, Vt = np.linalg.svd(M, full_matrices=False)
    share = s ** 2 / max(np.sum(s ** 2), 1e-300)
    out["modes"] = [{"share": float(share[k]), "space": U[:, k].reshape(P, 3).tolist(),
                     "time": Vt[k].tolist()} for k in range(min(n_modes, len(s)))]
    thr = per_pin.max() * 0.5
    hot = np.flatnonzero(per_pin >= thr)
    out["pins"] = hot.tolist()
    if lift is not None:
        ph = max(out["rms_per_phase"], key=out["rms_per_phase"].get)
        out["phase"] = ph
    out["axis"] = max(per_axis, key=per_axis.get)
    return out


def _describe_location(loc: Mapping[str, Any]) -> str:
    pins = loc.get("pins", [])
    if pins:
        runs, start = [], pins[0]
        for a, b in zip(pins, pins[1:] + [None]):
            if b != a + 1:
                runs.append(f"{start}" if start == a else f"{start}-{a}")
                start = b
        where = "pin" + ("s " if len(pins) > 1 else " ") + ", ".join(runs)
    else:
        where = "everywhere"
    ph = loc.get("phase")
    return f"concentrated in {where}" + (f" during {ph}" if ph else "") + \
        f", mostly along {loc.get('axis', '?')}"


# ---------------------------------------------------------------------- the diagnosis
@dataclass
class Diagnosis:
    """The answer: adequate, explained (effects found) or unexplained, with the figures."""

    verdict: str
    alpha: float
    chi2_before: float
    dof_before: int
    chi2_after: float
    dof_after: int
    sigma_reported: float | None
    sigma_estimated: float | None
    location: dict[str, Any]
    ranking: list[dict[str, Any]]
    found: list[dict[str, Any]]
    params_before: dict[str, float]
    params_after: dict[str, float]
    simulations: int
    message: str
    tests: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def summary(self) -> str:
        lines = [self.message,
                 f"chi2/dof before {self.chi2_before / max(self.dof_before, 1):.3g} "
                 f"({self.dof_before} dof), after {self.chi2_after / max(self.dof_after, 1):.3g}"
                 f" ({self.dof_after} dof); false-alarm rate {self.alpha:g}"]
        for f in self.found:
            vals = ", ".join(f"{k} = {v:.4g} +- {f['sigma'].get(k, float('nan')):.2g}"
                             for k, v in f["values"].items())
            lines.append(f"found {f['effect']}: {vals} (delta chi2 {f['delta_chi2']:.4g})")
        if self.ranking:
            lines.append("candidates (score test): " + "; ".join(
                f"{r['effect']} T={r['score']:.3g} p={r['p_value']:.2g} "
                f"kept {r['unconfounded']:.2f}" for r in self.ranking))
        return "\n".join(lines)


def _jacobian(ev: _Evaluator, base: dict[str, float], names: Sequence[str],
              steps: Sequence[float], r0: np.ndarray, transform) -> np.ndarray:
    pts = []
    for n, h in zip(names, steps):
        p = dict(base)
        p[n] = transform(n, p[n], h)
        pts.append(p)
    res = ev.batch(pts)
    J = np.empty((r0.size, len(names)))
    for k, (rk, h) in enumerate(zip(res, steps)):
        if rk is None:
            raise ComputationError(f"the sensitivity to {names[k]} could not be computed "
                                   f"(the simulation failed: {ev.last_error})")
        J[:, k] = (rk - r0) / h
    return J


def diagnose(simulate: Callable[[Mapping[str, float]], Any], observations: Observations,
             space: Space, fit: Mapping[str, float], *, fixed: Mapping[str, float] | None = None,
             candidates: Sequence[Candidate] | None = None, alpha: float = 0.01,
             lift: np.ndarray | None = None, refit_top: int = 2, max_effects: int = 2,
             executor=None, pins_block: str = "pins", max_nfev: int = 10) -> Diagnosis:
    """Diagnose the misfit of a base fit (see the module docstring).

    Parameters
    ----------
    simulate : forward model ``params -> {block: prediction}`` (accepts the candidates'
        parameters, e.g. :class:`fem.forward.ForwardModel`).
    observations : the data (its ``pins_block`` block (T, P, 3) is localised).
    space : the base parameters that were fitted (their search coordinates are used).
    fit : the base fit's parameter values.
    fixed : parameters held at known values (given to every simulation).
    alpha : false-alarm rate of the detection (default 1 %).
    lift : the reported lift per frame (T,), to name the load phases.
    """
    if not 0 < alpha < 0.5:
        raise InputError(f"alpha (false-alarm rate) must be in (0, 0.5), got {alpha}")
    cands = tuple(candidates) if candidates is not None else LIBRARY
    names = list(space.names) if hasattr(space, "names") else [p.name for p in space.parameters]
    base = {n: float(fit[n]) for n in names}
    ev = _Evaluator(simulate, observations, fixed or {}, executor)

    def to_z(n, v):
        return space[n].to_search(v)

    def from_z(n, z):
        return space[n].from_search(z)

    def shift(n, v, h):  # a step h in search coordinates for base params, plain otherwise
        if n in names:
            return from_z(n, to_z(n, v) + h)
        return v + h

    r0 = ev.batch([base])[0]
    if r0 is None:
        raise ComputationError("the simulation at the base fit failed")
    n_obs, p = r0.size, len(names)
    # base-parameter steps in search coordinates (1e-4 of the range)
    zsteps = []
    for n in names:
        lo, hi = space[n].bounds
        zsteps.append(1e-4 * (hi - lo))
    J = _jacobian(ev, base, names, zsteps, r0, shift)

    # ---------------- noise and detection
    blk = observations.split(observations.y)[pins_block] if pins_block in observations.names \
        else None
    sig_rep = None
    sig_est = None
    scale = 1.0
    if blk is not None:
        b = observations.blocks[observations.names.index(pins_block)]
        sig_rep = float(np.median(b.sigma))
        # from the residuals, so that the smooth motion (and a smooth misfit) cancels
        full = np.full(observations.size, np.nan)
        full[observations.observed] = r0
        sig_est = estimate_noise(observations.split(full)[pins_block] * b.sigma)
        if np.isfinite(sig_est) and sig_est > sig_rep:
            scale = sig_rep / sig_est  # residuals in units of the larger sigma
    r = r0 * scale
    Js = J * scale

    def split_pins(vec):
        full = np.full(observations.size, np.nan)
        full[observations.observed] = vec
        return observations.split(full)[pins_block] if blk is not None else None

    def detect(res, n_par):
        chi2 = float(res @ res)
        dof = max(res.size - n_par, 1)
        p_chi2 = float(stats.chi2.sf(chi2, dof))
        R = split_pins(res)
        rho, p_struct = structure_statistic(R) if R is not None else (0.0, 1.0)
        alarm = p_chi2 < alpha / 2 or p_struct < alpha / 2
        return alarm, chi2, dof, {"p_chi2": p_chi2, "autocorrelation": rho,
                                  "p_structure": p_struct}

    alarm, chi2_0, dof_0, tests0 = detect(r, p)
    R0 = split_pins(r)
    loc = locate(R0, lift) if R0 is not None else {}
    if not alarm:
        return Diagnosis("adequate", alpha, chi2_0, dof_0, chi2_0, dof_0, sig_rep, sig_est, loc,
                         [], [], base, base, ev.count,
                         "model adequate: the residuals are consistent with noise "
                         f"(chi2/dof {chi2_0 / dof_0:.3g}, p = {tests0['p_chi2']:.2g}; "
                         f"lag-1 autocorrelation {tests0['autocorrelation']:.3f}, "
                         f"p = {tests0['p_structure']:.2g}); nothing changed", {"before": tests0})

    current = dict(base)
    current_names = list(names)
    found: list[dict[str, Any]] = []
    ranking: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    chi2_cur, dof_cur, tests_cur = chi2_0, dof_0, tests0
    r_cur, J_cur = r, Js
    remaining = list(cands)
    for _round in range(max_effects):
        # ---------------- rank by the projected score test
        Q, _ = np.linalg.qr(J_cur) if J_cur.size else (np.zeros((r_cur.size, 0)), None)
        rows = []
        for c in remaining:
            null = c.null()
            try:
                S = _jacobian(ev, {**current, **null}, [q.name for q in c.parameters],
                              [q.step for q in c.parameters], r_cur / scale,
                              lambda n, v, h: v + h)
            except ComputationError as exc:
                skipped.append({"effect": c.name, "reason": str(exc)})
                continue
            S = S * scale
            St = S - Q @ (Q.T @ S)
            # S = dr/dphi with r = (y - m) / sigma: the chi2 falls along -S^T r
            U = -St.T @ r_cur
            G = St.T @ St
            try:
                T = float(U @ np.linalg.solve(G, U))
            except np.linalg.LinAlgError:
                T = 0.0
            kept = float(np.linalg.norm(St) / max(np.linalg.norm(S), 1e-300))
            if c.one_sided and c.dim == 1 and U[0] < 0:
                T = 0.0  # the data ask for the unphysical direction
            pval = float(stats.chi2.sf(T, c.dim))
            if c.one_sided and c.dim == 1:
                pval = 0.5 * pval if T > 0 else 1.0
            step = np.linalg.lstsq(St, -r_cur, rcond=None)[0]  # the Gauss-Newton step
            rows.append({"effect": c.name, "score": T, "p_value": pval, "unconfounded": kept,
                         "gauss_newton": {q.name: q.null + float(s) * 1.0
                                          for q, s in zip(c.parameters, step)},
                         "explanation": c.explanation, "_c": c})
        rows.sort(key=lambda d: -d["score"])
        ranking = [{k: v for k, v in d.items() if k != "_c"} for d in rows]
        # ---------------- refit the best few, accept by LR and BIC
        K = len(rows)
        best = None
        for row in rows[:refit_top]:
            c = row["_c"]
            if row["unconfounded"] < 0.05:
                continue  # the base parameters can mimic it: do not name it
            res = _refit(ev, space, current_names, current, c, row["gauss_newton"], scale,
                         max_nfev)
            if res is None:
                continue
            d_chi2 = chi2_cur - res["chi2"]
            crit = stats.chi2.ppf(1 - alpha / max(K, 1), c.dim)
            bic_gain = d_chi2 - c.dim * np.log(r_cur.size)
            # it must also explain at least half of the misfit beyond noise: a candidate
            # that only nibbles at a residual it cannot shape is not the missing physics
            excess = max(chi2_cur - dof_cur, 0.0)
            row_ok = d_chi2 > crit and bic_gain > 0 and d_chi2 >= 0.5 * excess
            ranking[[x["effect"] for x in ranking].index(c.name)].update(
                refit_delta_chi2=float(d_chi2), refit_accepted=bool(row_ok))
            if row_ok and (best is None or res["chi2"] < best[1]["chi2"]):
                best = (c, res, d_chi2)
        if best is None:
            break
        c, res, d_chi2 = best
        found.append({"effect": c.name, "values": res["effect_values"],
                      "sigma": res["sigma"], "delta_chi2": float(d_chi2),
                      "explanation": c.explanation,
                      "base_moved": {n: (current[n], res["params"][n]) for n in current_names}})
        current = dict(res["params"])
        current_names = current_names + [q.name for q in c.parameters]
        remaining = [x for x in remaining if x.name != c.name]
        r_cur, J_cur = res["r"], res["J"]
        alarm, chi2_cur, dof_cur, tests_cur = detect(r_cur, len(current_names))
        if not alarm:
            break
    R_after = split_pins(r_cur)
    if not found:
        msg = ("unexplained: the misfit is not noise (chi2/dof "
               f"{chi2_0 / dof_0:.3g}) and no candidate in the library explains it; it is "
               + _describe_location(loc))
        verdict = "unexplained"
    else:
        named = ", ".join(f["effect"] for f in found)
        msg = f"missing physics: {named} ({found[0]['explanation']}); chi2/dof " \
              f"{chi2_0 / dof_0:.3g} -> {chi2_cur / dof_cur:.3g}"
        verdict = "explained" if not alarm else "partly explained"
        if alarm:
            msg += "; a structured residual remains, " + _describe_location(locate(R_after, lift))
    return Diagnosis(verdict, alpha, chi2_0, dof_0, chi2_cur, dof_cur, sig_rep, sig_est, loc,
                     ranking, found, base, current, ev.count, msg,
                     {"before": tests0, "after": tests_cur, "skipped": skipped})


def _refit(ev: _Evaluator, space: Space, names: list[str], current: dict[str, float],
           c: Candidate, start: Mapping[str, float], scale: float, max_nfev: int):
    """Least squares over base (search coordinates) + effect parameters."""
    eff = list(c.parameters)
    base_names = [n for n in names if n in space.names]
    extra = [n for n in names if n not in space.names]  # effects found earlier (plain)
    x0, lo, hi, steps = [], [], [], []
    for n in base_names:
        b = space[n].bounds
        x0.append(space[n].to_search(current[n]))
        lo.append(b[0])
        hi.append(b[1])
        steps.append(1e-4 * (b[1] - b[0]))
    prev = {q.name: q for cc in LIBRARY for q in cc.parameters}
    for n in extra:
        q = prev[n]
        x0.append(current[n])
        lo.append(min(q.lower, q.upper))
        hi.append(max(q.lower, q.upper))
        steps.append(abs(q.step))
    for q in eff:
        v = float(np.clip(start.get(q.name, q.null), min(q.lower, q.upper),
                          max(q.lower, q.upper)))
        x0.append(v)
        lo.append(min(q.lower, q.upper))
        hi.append(max(q.lower, q.upper))
        steps.append(abs(q.step))
    x0, lo, hi, steps = map(np.asarray, (x0, lo, hi, steps))
    x0 = np.clip(x0, lo + 1e-12 * (hi - lo), hi - 1e-12 * (hi - lo))
    allnames = base_names + extra + [q.name for q in eff]

    def params(x):
        d = dict(current)
        for n, v in zip(allnames, x):
            d[n] = space[n].from_search(v) if n in base_names else float(v)
        return d

    cache: dict[bytes, np.ndarray] = {}

    def fun(x):
        key = np.asarray(x).tobytes()
        if key not in cache:
            r = ev.batch([params(x)])[0]
            cache[key] = np.full(len(ev.obs._y_obs), 1e6) if r is None else r * scale
        return cache[key]

    def jac(x):
        r0 = fun(x)
        pts = []
        hs = []
        for k in range(len(x)):
            h = steps[k] if x[k] + steps[k] <= hi[k] else -steps[k]
            xk = np.array(x, float)
            xk[k] += h
            pts.append(params(xk))
            hs.append(h)
        res = ev.batch(pts)
        J = np.empty((r0.size, len(x)))
        for k, (rk, h) in enumerate(zip(res, hs)):
            J[:, k] = 0.0 if rk is None else (rk * scale - r0) / h
        return J

    try:
        sol = optimize.least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf",
                                     x_scale="jac", max_nfev=max_nfev)
    except Exception:  # noqa: BLE001
        return None
    r = fun(sol.x)
    J = jac(sol.x)
    try:
        cov = np.linalg.inv(J.T @ J)
        sig = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        sig = np.full(len(sol.x), np.nan)
    p = params(sol.x)
    k0 = len(base_names) + len(extra)
    return {"chi2": float(r @ r), "r": r, "J": J, "params": p,
            "effect_values": {q.name: p[q.name] for q in eff},
            "sigma": {q.name: float(sig[k0 + i]) for i, q in enumerate(eff)}}
